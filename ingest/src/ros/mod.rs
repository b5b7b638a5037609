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

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub mod msgdef;
pub mod value;

pub use value::Value;

/// How a connection's message bytes are serialized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// ROS 2 CDR (XCDR1, 4-byte encapsulation header).
    Cdr,
    /// ROS 1 serialization (little endian, no padding).
    Ros1,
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
}
