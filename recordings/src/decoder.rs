//! One decoder per connection: definition parsed once, bytes decoded per
//! message, errors tagged with file, topic and message index.
//!
//! The definition normally comes from the recording itself; a
//! [`DefinitionSource`] (the `rosbags` typestores, feature `python`) fills
//! in for older `.db3` bags that carry none. When the definition is exactly
//! the standard one for a handful of bulk robot types, a hand-written fast
//! path replaces the schema walk; anything else (a custom message that
//! happens to share a name) takes the generic path.

use std::path::{Path, PathBuf};

use super::fast::FastPath;
use super::msgdef::{self, Schema};
use super::projection::Projection;
use super::ros1ser::{self, Ros1Decoder};
use super::{cdr, Connection, Encoding, RawMessage, RosError, Value};

/// Supplies message definitions (`.msg` text with `MSG:` sections) for
/// types a recording names but does not define.
pub trait DefinitionSource {
    fn definition(&self, msgtype: &str) -> Option<String>;
}

pub struct Decoder {
    path: PathBuf,
    topic: String,
    encoding: Encoding,
    schema: Schema,
    fast: Option<FastPath>,
    /// ROS 1 connections: the ROS 1 decoder (with its own fast paths).
    ros1: Option<Ros1Decoder>,
}

impl Decoder {
    pub fn new(
        conn: &Connection,
        bag_path: &Path,
        definitions: Option<&dyn DefinitionSource>,
    ) -> Result<Decoder, RosError> {
        if let Encoding::Other(name) = conn.encoding {
            return Err(RosError::unsupported(
                bag_path,
                format!(
                    "topic {}: message encoding {name} is not supported (only cdr and ros1)",
                    conn.topic
                ),
            ));
        }
        let def_err = |reason: String| RosError::Definition {
            path: bag_path.to_path_buf(),
            topic: conn.topic.clone(),
            msgtype: conn.msgtype.clone(),
            reason,
        };
        let text = match &conn.definition {
            Some(t) if !t.trim().is_empty() => t.clone(),
            // An empty recorded definition is an empty message only when
            // nothing else knows the type.
            recorded => match definitions.and_then(|d| d.definition(&conn.msgtype)) {
                Some(t) => t,
                None if recorded.is_some() => String::new(),
                None => {
                    return Err(def_err(
                        "the recording carries no definition and no typestore knows the type"
                            .into(),
                    ))
                }
            },
        };
        let schema = msgdef::parse(&conn.msgtype, &text).map_err(def_err)?;
        let (fast, ros1) = match conn.encoding {
            Encoding::Cdr => (FastPath::for_schema(&schema), None),
            _ => (None, Some(Ros1Decoder::new(schema.clone()))),
        };
        Ok(Decoder {
            path: bag_path.to_path_buf(),
            topic: conn.topic.clone(),
            encoding: conn.encoding,
            schema,
            fast,
            ros1,
        })
    }

    pub fn schema(&self) -> &Schema {
        &self.schema
    }

    /// Whether a hand-written fast path decodes this connection.
    pub fn is_fast(&self) -> bool {
        self.fast.is_some() || self.ros1.as_ref().is_some_and(Ros1Decoder::is_fast)
    }

    /// A typed extractor of `paths` for this connection's messages (CDR
    /// only; `None` for ROS 1 or paths it does not cover).
    pub fn projection(&self, paths: &[&str]) -> Option<Projection> {
        match self.encoding {
            Encoding::Cdr => Projection::compile(&self.schema, paths),
            _ => None,
        }
    }

    pub fn decode(&self, msg: &RawMessage) -> Result<Value, RosError> {
        self.decode_bytes(&msg.data)
            .map_err(|reason| RosError::Message {
                path: self.path.clone(),
                topic: self.topic.clone(),
                index: msg.index,
                reason,
            })
    }

    /// The generic schema walk, even where a fast path exists (for tests
    /// and benchmarks that compare the two).
    pub fn decode_generic(&self, data: &[u8]) -> Result<Value, String> {
        match self.encoding {
            Encoding::Cdr => cdr::decode(&self.schema, data),
            Encoding::Ros1 => ros1ser::decode(&self.schema, data),
            Encoding::Other(name) => Err(format!("message encoding {name} is not supported")),
        }
    }

    fn decode_bytes(&self, data: &[u8]) -> Result<Value, String> {
        match (&self.fast, &self.ros1) {
            (Some(f), _) => f.decode(data),
            (None, Some(r)) => r.decode(data),
            (None, None) => self.decode_generic(data),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn conn(definition: Option<&str>, encoding: Encoding) -> Connection {
        Connection {
            id: 4,
            topic: "/joint_states".into(),
            msgtype: "sensor_msgs/msg/JointState".into(),
            definition: definition.map(str::to_string),
            encoding,
            count: None,
        }
    }

    const JS: &str = "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";

    struct Store;
    impl DefinitionSource for Store {
        fn definition(&self, msgtype: &str) -> Option<String> {
            (msgtype == "sensor_msgs/msg/JointState").then(|| JS.to_string())
        }
    }

    #[test]
    fn definition_errors_name_file_topic_and_type() {
        let p = Path::new("bag.mcap");
        let e = Decoder::new(&conn(Some("float64[ broken"), Encoding::Cdr), p, None)
            .err()
            .unwrap();
        match &e {
            RosError::Definition {
                path,
                topic,
                msgtype,
                ..
            } => {
                assert_eq!(path, p);
                assert_eq!(topic, "/joint_states");
                assert_eq!(msgtype, "sensor_msgs/msg/JointState");
            }
            other => panic!("{other:?}"),
        }
        let e = Decoder::new(&conn(None, Encoding::Cdr), p, None)
            .err()
            .unwrap();
        assert!(e.to_string().contains("no definition"), "{e}");
        let d = Decoder::new(&conn(None, Encoding::Cdr), p, Some(&Store)).unwrap();
        assert!(d.is_fast());
        let e = Decoder::new(&conn(Some(JS), Encoding::other("json")), p, None)
            .err()
            .unwrap();
        assert!(matches!(e, RosError::Unsupported { .. }), "{e:?}");
        assert!(
            e.to_string().contains("/joint_states") && e.to_string().contains("json"),
            "{e}"
        );
    }

    #[test]
    fn short_messages_name_topic_and_index_on_both_paths() {
        let p = Path::new("bag.mcap");
        let d = Decoder::new(&conn(Some(JS), Encoding::Cdr), p, None).unwrap();
        assert!(d.is_fast());
        // Header only, then the message ends where `name` should start.
        let mut data = vec![0, 1, 0, 0];
        data.extend(5u32.to_le_bytes());
        data.extend(7u32.to_le_bytes());
        data.extend(1u32.to_le_bytes());
        data.push(0);
        let msg = RawMessage {
            conn: 4,
            log_time: 1,
            index: 17,
            data,
        };
        let e = d.decode(&msg).unwrap_err();
        match &e {
            RosError::Message {
                path, topic, index, ..
            } => {
                assert_eq!(path, p);
                assert_eq!(topic, "/joint_states");
                assert_eq!(*index, 17);
            }
            other => panic!("{other:?}"),
        }
        assert!(d.decode_generic(&msg.data).is_err());
    }
}
