//! Robot recordings: MCAP files, ROS 2 bag directories (MCAP or SQLite
//! storage) and ROS 1 bags, read natively.
//!
//! The containers differ but what a consumer needs is the same: the
//! connections (topic, type, definition, encoding) and the messages of the
//! chosen connections in log-time order, as raw bytes. Decoding is separate
//! and schema-driven: a [`msgdef::Schema`] parsed from the definition text
//! the recording carries (or, for old bags without one, from a typestore)
//! turns bytes into a typed [`Value`] tree, so custom message types work
//! without generated code.
//!
//! Every length, offset and count read from a file is checked against the
//! bytes actually there before it is used: a corrupt recording gives a
//! [`RosError`] naming the file, the topic and the message index, never a
//! panic or an allocation sized by an unchecked field.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

pub mod cdr;
pub mod decoder;
mod fast;
pub mod mcap;
pub mod msgdef;
pub mod projection;
#[cfg(feature = "python")]
pub mod python;
pub mod ros1ser;
pub mod rosbag1;
pub mod rosbag2;
pub mod value;

pub use decoder::{Decoder, DefinitionSource};
pub use mcap::McapBag;
pub use projection::{Fields, Projection};
pub use rosbag2::Rosbag2;
pub use value::Value;

/// Opens a recording by what `path` is: a ROS 2 bag directory (with
/// `metadata.yaml`), an `.mcap` file, a `.db3` file, or a ROS 1 `.bag`.
pub fn open_bag(path: &Path) -> Result<Box<dyn BagFile>, RosError> {
    if path.is_dir() {
        if path.join("metadata.yaml").is_file() {
            return Ok(Box::new(Rosbag2::open(path)?));
        }
        return Err(RosError::unsupported(
            path,
            "a directory without metadata.yaml is not a ROS 2 bag",
        ));
    }
    if !path.exists() {
        return Err(RosError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or directory"),
        ));
    }
    match path.extension().and_then(|e| e.to_str()) {
        Some("mcap") => Ok(Box::new(McapBag::open(path)?)),
        Some("db3") => Ok(Box::new(Rosbag2::open(path)?)),
        Some("bag") => Ok(Box::new(rosbag1::Ros1Bag::open(path)?)),
        _ => Err(RosError::unsupported(
            path,
            "not a recording: expected a ROS 2 bag directory, .mcap, .db3 or .bag",
        )),
    }
}

/// How a connection's message bytes are serialized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// ROS 2 CDR (XCDR1, 4-byte encapsulation header).
    Cdr,
    /// ROS 1 serialization (little endian, no padding).
    Ros1,
    /// Anything else, as the recording names it (an MCAP channel's
    /// `message_encoding` such as `json` or `protobuf`, or CDR whose schema
    /// is not a `.msg` text, e.g. `cdr (schema ros2idl)`). Listed, so a
    /// recording with such topics still opens; decoding one is
    /// [`RosError::Unsupported`].
    Other(&'static str),
}

impl Encoding {
    /// The `Other` variant for `name`. Names are interned (a recording
    /// names a handful); past 256 distinct names they collapse to
    /// `"unknown"` so a hostile file cannot grow the table without bound.
    pub fn other(name: &str) -> Encoding {
        use std::sync::{Mutex, OnceLock};
        static NAMES: OnceLock<Mutex<std::collections::BTreeSet<&'static str>>> = OnceLock::new();
        let mut names = NAMES
            .get_or_init(Default::default)
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(n) = names.get(name) {
            return Encoding::Other(n);
        }
        if names.len() >= 256 {
            return Encoding::Other("unknown");
        }
        let leaked: &'static str = Box::leak(name.to_string().into_boxed_str());
        names.insert(leaked);
        Encoding::Other(leaked)
    }
}

/// One topic as recorded (a ROS 1 connection, an MCAP channel, a ROS 2 topic).
#[derive(Debug, Clone, PartialEq)]
pub struct Connection {
    /// Stable within one opened bag; used to select and to tag messages.
    pub id: u32,
    pub topic: String,
    /// As the recording spells it: `sensor_msgs/JointState` (ROS 1) or
    /// `sensor_msgs/msg/JointState` (ROS 2).
    pub msgtype: String,
    /// Message definition text (ROS 1 `message_definition`, MCAP `ros2msg`
    /// schema), with its `MSG:` dependency sections; `None` when the
    /// recording carries none (older `.db3` bags).
    pub definition: Option<String>,
    pub encoding: Encoding,
    /// Message count where the container's index states it.
    pub count: Option<u64>,
}

/// One message's bytes, not yet decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct RawMessage {
    /// [`Connection::id`] of the message's connection.
    pub conn: u32,
    /// Log (receive) time, nanoseconds since the Unix epoch.
    pub log_time: u64,
    /// Zero-based index of the message within its connection, in the order
    /// `messages` yields them; what error messages cite.
    pub index: u64,
    pub data: Vec<u8>,
}

/// A boxed stream of messages in log-time order.
pub type Messages<'a> = Box<dyn Iterator<Item = Result<RawMessage, RosError>> + Send + 'a>;

/// An opened recording.
pub trait BagFile: Send + Sync {
    /// The file or bag directory it was opened from.
    fn path(&self) -> &Path;
    /// Container name for provenance: `ros1`, `mcap`, `rosbag2-mcap`, `rosbag2-sqlite3`.
    fn format(&self) -> &'static str;
    fn connections(&self) -> &[Connection];
    /// Recording-level key/value metadata (MCAP metadata records, the
    /// ROS 2 `metadata.yaml` custom data), flattened `name.key`.
    fn metadata(&self) -> &BTreeMap<String, String>;
    /// The files the bag consists of (for provenance checksums).
    fn files(&self) -> Vec<PathBuf>;
    /// Messages of the connections in `conns` (all if empty), ordered by
    /// log time; ties keep the container's order.
    fn messages(&self, conns: &[u32]) -> Result<Messages<'_>, RosError>;
    /// The same messages, those of the connections in `bare` without their
    /// bytes (`data` empty): a camera frame's reference needs only its time
    /// and index, and camera payloads are most of a recording. Containers
    /// that can leave the bytes where they are override this.
    fn messages_bare(&self, conns: &[u32], bare: &[u32]) -> Result<Messages<'_>, RosError> {
        Ok(strip_bare(self.messages(conns)?, bare))
    }
}

/// `messages` with the bytes of `bare` connections' messages dropped.
pub(crate) fn strip_bare<'a>(messages: Messages<'a>, bare: &[u32]) -> Messages<'a> {
    if bare.is_empty() {
        return messages;
    }
    let bare: BTreeSet<u32> = bare.iter().copied().collect();
    Box::new(messages.map(move |m| {
        m.map(|mut m| {
            if bare.contains(&m.conn) {
                m.data = Vec::new();
            }
            m
        })
    }))
}

/// Errors reading or decoding a recording. Each names the file and, where
/// one applies, the topic and message index.
#[derive(Debug, thiserror::Error)]
pub enum RosError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The container itself is malformed (bad magic, a record that runs past
    /// the end of the file, a CRC mismatch, a bad compressed size, ...).
    #[error("{path}: at byte {offset}: {reason}")]
    Container {
        path: PathBuf,
        offset: u64,
        reason: String,
    },
    /// A message definition that does not parse, or refers to unknown types.
    #[error("{path}: topic {topic}: message definition of {msgtype}: {reason}")]
    Definition {
        path: PathBuf,
        topic: String,
        msgtype: String,
        reason: String,
    },
    /// A message whose bytes do not match its schema.
    #[error("{path}: topic {topic}: message {index}: {reason}")]
    Message {
        path: PathBuf,
        topic: String,
        index: u64,
        reason: String,
    },
    /// Something the reader does not support (an unknown serialization
    /// format or compression), named as the file spells it.
    #[error("{path}: {reason}")]
    Unsupported { path: PathBuf, reason: String },
}

impl RosError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        RosError::Io {
            path: path.into(),
            source,
        }
    }
    pub fn container(path: impl Into<PathBuf>, offset: u64, reason: impl Into<String>) -> Self {
        RosError::Container {
            path: path.into(),
            offset,
            reason: reason.into(),
        }
    }
    pub fn unsupported(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        RosError::Unsupported {
            path: path.into(),
            reason: reason.into(),
        }
    }

    /// The error as (file, record within it: topic and message, or byte
    /// offset; reason), the three parts a job's unit failure reports.
    pub fn parts(&self) -> (&Path, Option<String>, String) {
        match self {
            RosError::Io { path, source } => (path, None, source.to_string()),
            RosError::Container {
                path,
                offset,
                reason,
            } => (path, Some(format!("byte {offset}")), reason.clone()),
            RosError::Definition {
                path,
                topic,
                msgtype,
                reason,
            } => (
                path,
                Some(format!("topic {topic}")),
                format!("message definition of {msgtype}: {reason}"),
            ),
            RosError::Message {
                path,
                topic,
                index,
                reason,
            } => (
                path,
                Some(format!("topic {topic}, message {index}")),
                reason.clone(),
            ),
            RosError::Unsupported { path, reason } => (path, None, reason.clone()),
        }
    }
}
