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
    /// `byte`: an unsigned octet in ROS 2, but in ROS 1 a deprecated alias
    /// of `int8` (the ROS 1 decoder yields `I8`, as `rosbags` does).
    Byte,
    /// `char`: unsigned 8-bit in ROS 2; in ROS 1 a deprecated alias of
    /// `uint8`.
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
    /// ROS 1 `time`: `u32` seconds + `u32` nanoseconds, decoded as
    /// `{sec, nanosec}` (the `rosbags` naming).
    Time,
    /// ROS 1 `duration`: `i32` seconds + `i32` nanoseconds, decoded as
    /// `{sec, nanosec}`.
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

/// Built-in definitions of the ROS 2 stamp types, used when a definition
/// refers to them without carrying a `MSG:` section for them.
const BUILTIN_STAMPS: [&str; 2] = [
    "builtin_interfaces/msg/Time",
    "builtin_interfaces/msg/Duration",
];

/// Parses a concatenated message definition (ROS 1 `message_definition`,
/// MCAP `ros2msg`) whose first section defines `root_type`.
///
/// Every message type reachable from the root must be defined in the text
/// (or be a `builtin_interfaces` stamp); recursive types are rejected, so a
/// decoder walking the schema always terminates. The returned schema holds
/// only the types reachable from the root.
pub fn parse(root_type: &str, text: &str) -> Result<Schema, String> {
    let root = normalize_type_name(root_type.trim());
    check_type_name(&root).map_err(|e| format!("root type `{root_type}`: {e}"))?;
    let mut sections: BTreeMap<String, MsgDef> = BTreeMap::new();
    let mut current = MsgDef {
        name: root.clone(),
        ..MsgDef::default()
    };
    // The root section has no `MSG:` line; every later one must start with one.
    let mut awaiting_name = false;
    for (idx, raw_line) in text.lines().enumerate() {
        let lineno = idx + 1;
        let line = raw_line.trim();
        if is_separator(line) {
            finish_section(&mut sections, std::mem::take(&mut current));
            awaiting_name = true;
            continue;
        }
        if awaiting_name {
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let Some(name) = line.strip_prefix("MSG:") else {
                return Err(format!(
                    "line {lineno}: expected `MSG: pkg/Type` after a separator, found `{line}`"
                ));
            };
            let name = normalize_type_name(name.trim());
            check_type_name(&name).map_err(|e| format!("line {lineno}: {e}"))?;
            current.name = name;
            awaiting_name = false;
            continue;
        }
        parse_line(raw_line, &mut current)
            .map_err(|e| format!("line {lineno} (in {}): {e}", current.name))?;
    }
    if awaiting_name {
        // A trailing separator with nothing after it adds no type.
        current = MsgDef::default();
    }
    if !current.name.is_empty() {
        finish_section(&mut sections, current);
    }
    resolve(root, sections)
}

fn is_separator(line: &str) -> bool {
    line.len() >= 3 && line.bytes().all(|b| b == b'=')
}

fn finish_section(sections: &mut BTreeMap<String, MsgDef>, def: MsgDef) {
    // A dependency listed twice is the same type; the first wins.
    sections.entry(def.name.clone()).or_insert(def);
}

fn check_ident(s: &str, what: &str) -> Result<(), String> {
    let ok = s
        .chars()
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
        && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    if ok {
        Ok(())
    } else {
        Err(format!("invalid {what} `{s}`"))
    }
}

fn check_type_name(name: &str) -> Result<(), String> {
    let parts: Vec<&str> = name.split('/').collect();
    if parts.len() != 3 || parts[1] != "msg" && parts[1] != "srv" && parts[1] != "action" {
        return Err(format!("invalid type name `{name}` (expected pkg/Type)"));
    }
    check_ident(parts[0], "package name")?;
    check_ident(parts[2], "type name")
}

/// Everything before an unquoted `#`.
fn strip_comment(s: &str) -> &str {
    let mut quote: Option<char> = None;
    let mut escaped = false;
    for (i, c) in s.char_indices() {
        if escaped {
            escaped = false;
            continue;
        }
        match (quote, c) {
            (Some(_), '\\') => escaped = true,
            (Some(q), c) if c == q => quote = None,
            (None, '"' | '\'') => quote = Some(c),
            (None, '#') => return &s[..i],
            _ => {}
        }
    }
    s
}

fn parse_usize(s: &str, what: &str) -> Result<usize, String> {
    s.trim()
        .parse::<usize>()
        .map_err(|_| format!("invalid {what} `{s}`"))
}

fn parse_line(raw_line: &str, def: &mut MsgDef) -> Result<(), String> {
    let owner = def.name.clone();
    let line = raw_line.trim_start();
    if line.is_empty() || line.starts_with('#') {
        return Ok(());
    }
    let type_end = line.find(char::is_whitespace).unwrap_or(line.len());
    let (type_tok, rest) = line.split_at(type_end);
    let rest = rest.trim_start();
    let name_end = rest
        .find(|c: char| c.is_whitespace() || c == '=' || c == '#')
        .unwrap_or(rest.len());
    let (name, after_name) = rest.split_at(name_end);
    if name.is_empty() {
        return Err(format!(
            "`{}`: a field needs a type and a name",
            line.trim()
        ));
    }
    let after_name = after_name.trim_start();
    let (base, string_bound, array) = parse_type(&owner, type_tok)?;
    if let Some(value) = after_name.strip_prefix('=') {
        // A constant. A string constant's value is the rest of the line,
        // `#` included (ROS 1 rule); other values end at a comment.
        check_ident(name, "constant name")?;
        if array != ArrayKind::Single || matches!(base, BaseType::Message(_)) {
            return Err(format!(
                "constant `{name}` must have a primitive scalar type"
            ));
        }
        let value = if base == BaseType::Primitive(Primitive::String) {
            value.trim()
        } else {
            strip_comment(value).trim()
        };
        if value.is_empty() {
            return Err(format!("constant `{name}` has no value"));
        }
        def.constants.push((name.to_string(), value.to_string()));
        return Ok(());
    }
    // Anything after the name other than a comment is a ROS 2 default
    // value; it does not affect the wire format.
    check_ident(name, "field name")?;
    def.fields.push(FieldDef {
        name: name.to_string(),
        base,
        string_bound,
        array,
    });
    Ok(())
}

fn parse_type(owner: &str, tok: &str) -> Result<(BaseType, Option<usize>, ArrayKind), String> {
    let (elem, array) = match tok.strip_suffix(']') {
        Some(head) => {
            let open = head
                .rfind('[')
                .ok_or_else(|| format!("invalid type `{tok}`"))?;
            let inner = &head[open + 1..];
            let kind = if inner.is_empty() {
                ArrayKind::Unbounded
            } else if let Some(n) = inner.strip_prefix("<=") {
                ArrayKind::Bounded(parse_usize(n, "array bound")?)
            } else {
                ArrayKind::Fixed(parse_usize(inner, "array length")?)
            };
            (&head[..open], kind)
        }
        None => (tok, ArrayKind::Single),
    };
    let (elem, string_bound) = match elem.split_once("<=") {
        Some((s @ ("string" | "wstring"), n)) => (s, Some(parse_usize(n, "string bound")?)),
        Some(_) => return Err(format!("invalid type `{tok}`")),
        None => (elem, None),
    };
    let prim = match elem {
        "bool" => Some(Primitive::Bool),
        "byte" => Some(Primitive::Byte),
        "char" => Some(Primitive::Char),
        "int8" => Some(Primitive::I8),
        "uint8" => Some(Primitive::U8),
        "int16" => Some(Primitive::I16),
        "uint16" => Some(Primitive::U16),
        "int32" => Some(Primitive::I32),
        "uint32" => Some(Primitive::U32),
        "int64" => Some(Primitive::I64),
        "uint64" => Some(Primitive::U64),
        "float32" => Some(Primitive::F32),
        "float64" => Some(Primitive::F64),
        "string" => Some(Primitive::String),
        "wstring" => Some(Primitive::WString),
        "time" => Some(Primitive::Time),
        "duration" => Some(Primitive::Duration),
        _ => None,
    };
    let base = match prim {
        Some(p) => BaseType::Primitive(p),
        None => BaseType::Message(resolve_name(owner, elem)?),
    };
    Ok((base, string_bound, array))
}

/// A field's message type name, resolved relative to the type using it.
fn resolve_name(owner: &str, name: &str) -> Result<String, String> {
    let full = if name == "Header" {
        "std_msgs/msg/Header".to_string()
    } else if name.contains('/') {
        normalize_type_name(name)
    } else {
        let pkg = owner.split('/').next().unwrap_or_default();
        format!("{pkg}/msg/{name}")
    };
    check_type_name(&full)?;
    Ok(full)
}

fn builtin_stamp(name: &str) -> MsgDef {
    let field = |n: &str, p| FieldDef {
        name: n.to_string(),
        base: BaseType::Primitive(p),
        string_bound: None,
        array: ArrayKind::Single,
    };
    MsgDef {
        name: name.to_string(),
        fields: vec![
            field("sec", Primitive::I32),
            field("nanosec", Primitive::U32),
        ],
        constants: Vec::new(),
    }
}

/// Keeps the types reachable from `root`, checking each is defined and
/// that none contains itself.
fn resolve(root: String, mut sections: BTreeMap<String, MsgDef>) -> Result<Schema, String> {
    let mut types = BTreeMap::new();
    // Depth-first with an explicit stack: (type, referring type, on-path).
    let mut path: Vec<String> = Vec::new();
    let mut stack: Vec<(String, Option<String>, bool)> = vec![(root.clone(), None, false)];
    while let Some((name, from, leaving)) = stack.pop() {
        if leaving {
            path.pop();
            continue;
        }
        if path.contains(&name) {
            return Err(format!(
                "type {name} contains itself (via {})",
                path.join(" -> ")
            ));
        }
        if types.contains_key(&name) {
            continue;
        }
        let def = match sections.remove(&name) {
            Some(def) => def,
            None if BUILTIN_STAMPS.contains(&name.as_str()) => builtin_stamp(&name),
            None => {
                return Err(match from {
                    Some(from) => format!("type {name} (used by {from}) is not defined"),
                    None => format!("root type {name} is not defined"),
                })
            }
        };
        path.push(name.clone());
        stack.push((name.clone(), None, true));
        // Reversed so dependencies are visited (and reported) in field order.
        for f in def.fields.iter().rev() {
            if let BaseType::Message(dep) = &f.base {
                stack.push((dep.clone(), Some(name.clone()), false));
            }
        }
        types.insert(name, def);
    }
    Ok(Schema { root, types })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `tf2_msgs/TFMessage` as recorded in `example.bag` (comments trimmed).
    const TF_MESSAGE: &str = "geometry_msgs/TransformStamped[] transforms

================================================================================
MSG: geometry_msgs/TransformStamped
# This expresses a transform from coordinate frame header.frame_id
Header header
string child_frame_id # the frame id of the child frame
Transform transform

================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
#Frame this data is associated with
string frame_id

================================================================================
MSG: geometry_msgs/Transform
Vector3 translation
Quaternion rotation

================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
";

    /// `rosgraph_msgs/Log` as recorded in `example.bag`: constants with
    /// trailing comments.
    const LOG: &str = "##\n## Severity level constants\n##\nbyte DEBUG=1 #debug level\nbyte INFO=2  #general level\nbyte WARN=4  #warning level\nbyte ERROR=8 #error level\nbyte FATAL=16 #fatal/critical level\n##\n## Fields\n##\nHeader header\nbyte level\nstring name # name of the node\nstring msg # message \nstring file # file the message came from\nstring function # function the message came from\nuint32 line # line the message came from\nstring[] topics # topic names that the node publishes\n\n================================================================================\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n";

    fn field<'a>(s: &'a Schema, ty: &str, name: &str) -> &'a FieldDef {
        s.types[ty]
            .fields
            .iter()
            .find(|f| f.name == name)
            .unwrap_or_else(|| panic!("{ty} has no field {name}"))
    }

    #[test]
    fn ros1_tf_message_resolves_relative_names() {
        let s = parse("tf2_msgs/TFMessage", TF_MESSAGE).unwrap();
        assert_eq!(s.root, "tf2_msgs/msg/TFMessage");
        let names: Vec<&str> = s.types.keys().map(String::as_str).collect();
        assert_eq!(
            names,
            [
                "geometry_msgs/msg/Quaternion",
                "geometry_msgs/msg/Transform",
                "geometry_msgs/msg/TransformStamped",
                "geometry_msgs/msg/Vector3",
                "std_msgs/msg/Header",
                "tf2_msgs/msg/TFMessage",
            ]
        );
        let t = field(&s, "tf2_msgs/msg/TFMessage", "transforms");
        assert_eq!(
            t.base,
            BaseType::Message("geometry_msgs/msg/TransformStamped".into())
        );
        assert_eq!(t.array, ArrayKind::Unbounded);
        // `Header` and the unqualified `Vector3` inside geometry_msgs.
        assert_eq!(
            field(&s, "geometry_msgs/msg/TransformStamped", "header").base,
            BaseType::Message("std_msgs/msg/Header".into())
        );
        assert_eq!(
            field(&s, "geometry_msgs/msg/Transform", "translation").base,
            BaseType::Message("geometry_msgs/msg/Vector3".into())
        );
        assert_eq!(
            field(&s, "std_msgs/msg/Header", "stamp").base,
            BaseType::Primitive(Primitive::Time)
        );
        let q: Vec<&str> = s.types["geometry_msgs/msg/Quaternion"]
            .fields
            .iter()
            .map(|f| f.name.as_str())
            .collect();
        assert_eq!(q, ["x", "y", "z", "w"]);
    }

    #[test]
    fn ros1_constants_are_kept_apart() {
        let s = parse("rosgraph_msgs/Log", LOG).unwrap();
        let log = &s.types["rosgraph_msgs/msg/Log"];
        assert_eq!(
            log.constants,
            [
                ("DEBUG".to_string(), "1".to_string()),
                ("INFO".into(), "2".into()),
                ("WARN".into(), "4".into()),
                ("ERROR".into(), "8".into()),
                ("FATAL".into(), "16".into()),
            ]
        );
        let names: Vec<&str> = log.fields.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(
            names,
            ["header", "level", "name", "msg", "file", "function", "line", "topics"]
        );
        assert_eq!(log.fields[1].base, BaseType::Primitive(Primitive::Byte));
    }

    #[test]
    fn string_constant_is_rest_of_line_and_defaults_are_ignored() {
        let text = "string GREETING=hello # not a comment\nint32 X = 7 # a comment\n\
                    int32 a 5\nstring s \"a = #b\"\nfloat64[3] v [1.0, 2.0, 3.0]\n\
                    wstring<=8 w\nstring<=5[<=10] names\nchar c\nduration d\n";
        let s = parse("pkg/msg/T", text).unwrap();
        let t = &s.types["pkg/msg/T"];
        assert_eq!(
            t.constants,
            [
                ("GREETING".to_string(), "hello # not a comment".to_string()),
                ("X".into(), "7".into()),
            ]
        );
        let got: Vec<(&str, &BaseType, Option<usize>, ArrayKind)> = t
            .fields
            .iter()
            .map(|f| (f.name.as_str(), &f.base, f.string_bound, f.array))
            .collect();
        use BaseType::Primitive as P;
        assert_eq!(
            got,
            [
                ("a", &P(Primitive::I32), None, ArrayKind::Single),
                ("s", &P(Primitive::String), None, ArrayKind::Single),
                ("v", &P(Primitive::F64), None, ArrayKind::Fixed(3)),
                ("w", &P(Primitive::WString), Some(8), ArrayKind::Single),
                (
                    "names",
                    &P(Primitive::String),
                    Some(5),
                    ArrayKind::Bounded(10)
                ),
                ("c", &P(Primitive::Char), None, ArrayKind::Single),
                ("d", &P(Primitive::Duration), None, ArrayKind::Single),
            ]
        );
    }

    #[test]
    fn ros2_builtin_stamps_resolve_without_a_section() {
        let text = "builtin_interfaces/Time stamp\nbuiltin_interfaces/msg/Duration d\n";
        let s = parse("pkg/T", text).unwrap();
        let time = &s.types["builtin_interfaces/msg/Time"];
        assert_eq!(time.fields[0].name, "sec");
        assert_eq!(time.fields[0].base, BaseType::Primitive(Primitive::I32));
        assert_eq!(time.fields[1].name, "nanosec");
        assert_eq!(time.fields[1].base, BaseType::Primitive(Primitive::U32));
        assert!(s.types.contains_key("builtin_interfaces/msg/Duration"));
        // A section in the text takes precedence over the built-in one.
        let text = "builtin_interfaces/Time stamp\n====\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\nuint8 extra\n";
        let s = parse("pkg/T", text).unwrap();
        assert_eq!(s.types["builtin_interfaces/msg/Time"].fields.len(), 3);
    }

    #[test]
    fn unresolved_and_malformed_definitions_are_errors() {
        let err = parse("pkg/T", "Header header\nPoint p\n").unwrap_err();
        assert!(err.contains("std_msgs/msg/Header"), "{err}");
        let err = parse("geometry_msgs/Pose", "Point position\n").unwrap_err();
        assert!(
            err.contains("geometry_msgs/msg/Point") && err.contains("geometry_msgs/msg/Pose"),
            "{err}"
        );
        for (text, needle) in [
            ("int32\n", "line 1"),
            ("int32[x] a\n", "array length"),
            ("int32[<=] a\n", "array bound"),
            ("float64 1abc\n", "field name"),
            ("int32 a\n====\nint32 b\n", "MSG:"),
            ("int32[] X=1\n", "constant"),
            ("a/b/c/D x\n", "type name"),
        ] {
            let err = parse("pkg/T", text).unwrap_err();
            assert!(err.contains(needle), "{text:?}: {err}");
        }
        let err = parse("pkg/A", "B b\n====\nMSG: pkg/B\nA a\n").unwrap_err();
        assert!(err.contains("contains itself"), "{err}");
    }

    #[test]
    fn only_reachable_types_are_kept_and_duplicates_collapse() {
        let text = "int32 a\n====\nMSG: pkg/Unused\nMissing m\n====\nMSG: pkg/Unused\nint8 x\n";
        let s = parse("pkg/T", text).unwrap();
        assert_eq!(s.types.len(), 1);
        assert_eq!(s.types["pkg/msg/T"].fields.len(), 1);
    }
}
