//! Message definitions: the `.msg` text a recording carries, parsed into a
//! schema that the CDR and ROS 1 decoders walk.
//!
//! ROS 1 connection headers and MCAP `ros2msg` schemas use the same layout:
//! the root type's fields, then each dependency after a line of `=` and a
//! `MSG: pkg/Type` line. Type names are normalized to `pkg/msg/Type` so a
//! ROS 1 `geometry_msgs/Pose` and a ROS 2 `geometry_msgs/msg/Pose` resolve
//! alike; `Header` means `std_msgs/msg/Header`, `time`/`duration` the ROS 1
//! builtins, and an unqualified name the package of the type that uses it.

use std::collections::BTreeMap;

/// Primitive field types (ROS 1 and ROS 2 names map onto these).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Primitive {
    Bool,
    /// ROS 2 `byte` / ROS 1 `byte` (unsigned 8-bit).
    Byte,
    /// ROS 2 `char` (unsigned 8-bit) / ROS 1 `char` (deprecated alias of uint8).
    Char,
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
    /// `string`, optionally bounded (`string<=N`).
    String,
    /// ROS 2 `wstring` (UTF-16 code units in CDR).
    WString,
    /// ROS 1 `time`: `{sec: u32, nsec: u32}`.
    Time,
    /// ROS 1 `duration`: `{sec: i32, nsec: i32}`.
    Duration,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BaseType {
    Primitive(Primitive),
    /// A nested message, by normalized name (`pkg/msg/Type`).
    Message(String),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArrayKind {
    /// Not an array.
    Single,
    /// `T[N]`: no length prefix.
    Fixed(usize),
    /// `T[]`: length-prefixed.
    Unbounded,
    /// `T[<=N]`: length-prefixed, at most N.
    Bounded(usize),
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldDef {
    pub name: String,
    pub base: BaseType,
    /// The bound of a bounded string (`string<=N`), if any.
    pub string_bound: Option<usize>,
    pub array: ArrayKind,
}

#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct MsgDef {
    /// Normalized name, `pkg/msg/Type`.
    pub name: String,
    /// Fields in order; constants are not part of the wire format and are
    /// kept apart.
    pub fields: Vec<FieldDef>,
    /// `NAME=value` constants, as text.
    pub constants: Vec<(String, String)>,
}

/// A root type and every type it depends on, resolved.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Schema {
    pub root: String,
    pub types: BTreeMap<String, MsgDef>,
}

/// `sensor_msgs/JointState` or `sensor_msgs/msg/JointState` to
/// `sensor_msgs/msg/JointState`.
pub fn normalize_type_name(name: &str) -> String {
    let parts: Vec<&str> = name.split('/').collect();
    match parts.as_slice() {
        [pkg, ty] => format!("{pkg}/msg/{ty}"),
        _ => name.to_string(),
    }
}
