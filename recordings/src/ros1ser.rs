//! ROS 1 message serialization, decoded by walking a parsed [`Schema`].
//!
//! ROS 1 bytes carry no type information and no alignment: fields follow
//! each other little endian, strings and variable arrays have a `uint32`
//! length prefix, fixed arrays none. A wrong schema or a corrupt message
//! therefore shows up only as a length that does not fit, so every read is
//! checked against the bytes left, every length prefix is checked before
//! anything is allocated for it, and leftover bytes are an error too.
//!
//! Field names and shapes follow what the `rosbags` library yields for the
//! same bytes (the oracle the tests compare against): `time` and `duration`
//! become structs with fields `sec` and `nanosec`; `byte` is signed and
//! `char` unsigned (the ROS 1 meaning); `uint8[]`/`char[]` stay packed bytes.
//! The numeric types of the stamp fields follow the ROS 1 wire format
//! (`time` is `uint32` + `uint32`, `duration` `int32` + `int32`), which
//! agrees with `rosbags` for every stamp before 2038 and every normalized
//! duration.
//!
//! `sensor_msgs/JointState` (the bulk of arm recordings) has a hand-written
//! decoder used when the schema is exactly the standard one; it yields the
//! same values and, on bad input, the same error as the schema walk.

use std::collections::HashMap;

use super::msgdef::{ArrayKind, BaseType, FieldDef, MsgDef, Primitive, Schema};
use super::Value;

/// Deeper nesting than this is rejected (the parser already refuses
/// recursive types; this guards hand-built schemas).
const MAX_DEPTH: usize = 64;
/// Elements of a type that occupies no bytes (an empty message) cannot be
/// bounded by the message size, so their count is capped.
const MAX_EMPTY_ELEMENTS: usize = 1 << 20;

/// Decodes one ROS 1 serialized message of type `schema.root`.
pub fn decode(schema: &Schema, data: &[u8]) -> Result<Value, String> {
    let mut d = Reader {
        schema,
        data,
        pos: 0,
        path: Vec::new(),
        min_sizes: HashMap::new(),
    };
    let root = d.msgdef(&schema.root)?;
    let value = d.message(root, 0)?;
    d.finish()?;
    Ok(value)
}

/// A decoder for one connection: the generic schema walk, or the
/// `sensor_msgs/JointState` fast path when the schema is the standard one.
#[derive(Debug, Clone)]
pub struct Ros1Decoder {
    schema: Schema,
    joint_state: bool,
}

impl Ros1Decoder {
    pub fn new(schema: Schema) -> Ros1Decoder {
        let joint_state = is_standard_joint_state(&schema);
        Ros1Decoder {
            schema,
            joint_state,
        }
    }

    pub fn schema(&self) -> &Schema {
        &self.schema
    }

    /// Whether the hand-written fast path decodes this schema.
    pub fn is_fast(&self) -> bool {
        self.joint_state
    }

    pub fn decode(&self, data: &[u8]) -> Result<Value, String> {
        if self.joint_state {
            if let Some(v) = decode_joint_state(data) {
                return Ok(v);
            }
        }
        // The generic walk also produces the precise error for input the
        // fast path rejected.
        decode(&self.schema, data)
    }
}

#[derive(Clone, Copy)]
enum PathPart<'a> {
    Field(&'a str),
    Index(usize),
}

struct Reader<'a> {
    schema: &'a Schema,
    data: &'a [u8],
    pos: usize,
    path: Vec<PathPart<'a>>,
    min_sizes: HashMap<&'a str, usize>,
}

fn prim_size(p: Primitive) -> usize {
    match p {
        Primitive::Bool | Primitive::Byte | Primitive::Char | Primitive::I8 | Primitive::U8 => 1,
        Primitive::I16 | Primitive::U16 => 2,
        Primitive::I32 | Primitive::U32 | Primitive::F32 => 4,
        Primitive::I64 | Primitive::U64 | Primitive::F64 => 8,
        // The length prefix.
        Primitive::String | Primitive::WString => 4,
        Primitive::Time | Primitive::Duration => 8,
    }
}

macro_rules! packed {
    ($self:ident, $count:expr, $t:ty, $variant:ident) => {{
        const N: usize = std::mem::size_of::<$t>();
        let bytes = $self.take_n($count, N)?;
        Value::$variant(
            bytes
                .chunks_exact(N)
                .map(|c| <[u8; N]>::try_from(c).map_or(<$t>::default(), <$t>::from_le_bytes))
                .collect(),
        )
    }};
}

impl<'a> Reader<'a> {
    fn path_text(&self) -> String {
        let mut s = String::new();
        for (i, part) in self.path.iter().enumerate() {
            if i > 0 {
                s.push('.');
            }
            match part {
                PathPart::Field(f) => s.push_str(f),
                PathPart::Index(n) => s.push_str(&n.to_string()),
            }
        }
        s
    }

    fn short(&self, need: Option<usize>) -> String {
        let need = match need.and_then(|n| self.pos.checked_add(n)) {
            Some(n) => n.to_string(),
            None => "more than 2^64".to_string(),
        };
        format!(
            "message is {} bytes, schema needs at least {need} at field `{}`",
            self.data.len(),
            self.path_text()
        )
    }

    fn err(&self, reason: impl std::fmt::Display) -> String {
        format!("field `{}`: {reason}", self.path_text())
    }

    fn remaining(&self) -> usize {
        self.data.len().saturating_sub(self.pos)
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let data = self.data;
        let end = self.pos.checked_add(n);
        match end.and_then(|end| data.get(self.pos..end)) {
            Some(s) => {
                self.pos += n;
                Ok(s)
            }
            None => Err(self.short(Some(n))),
        }
    }

    /// `count` elements of `size` bytes each.
    fn take_n(&mut self, count: usize, size: usize) -> Result<&'a [u8], String> {
        match count.checked_mul(size) {
            Some(n) => self.take(n),
            None => Err(self.short(None)),
        }
    }

    fn bytes<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let s = self.take(N)?;
        <[u8; N]>::try_from(s).map_err(|_| self.short(Some(N)))
    }

    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.bytes()?))
    }

    fn finish(&self) -> Result<(), String> {
        match self.remaining() {
            0 => Ok(()),
            n => Err(format!(
                "{n} trailing bytes after the message ({} of {} bytes used by the schema)",
                self.pos,
                self.data.len()
            )),
        }
    }

    fn msgdef(&self, name: &str) -> Result<&'a MsgDef, String> {
        self.schema
            .types
            .get(name)
            .ok_or_else(|| format!("type {name} is not in the schema"))
    }

    fn message(&mut self, def: &'a MsgDef, depth: usize) -> Result<Value, String> {
        if depth > MAX_DEPTH {
            return Err(self.err(format!("messages nested deeper than {MAX_DEPTH}")));
        }
        let mut fields = Vec::with_capacity(def.fields.len());
        for f in &def.fields {
            self.path.push(PathPart::Field(&f.name));
            let v = self.field(f, depth)?;
            self.path.pop();
            fields.push((f.name.clone(), v));
        }
        Ok(Value::Struct(fields))
    }

    fn field(&mut self, f: &'a FieldDef, depth: usize) -> Result<Value, String> {
        let count = match f.array {
            ArrayKind::Single => return self.single(f, depth),
            ArrayKind::Fixed(n) => n,
            ArrayKind::Unbounded => self.u32()? as usize,
            ArrayKind::Bounded(bound) => {
                let n = self.u32()? as usize;
                if n > bound {
                    return Err(self.err(format!("array of {n} exceeds its bound of {bound}")));
                }
                n
            }
        };
        self.array(f, count, depth)
    }

    fn single(&mut self, f: &'a FieldDef, depth: usize) -> Result<Value, String> {
        match &f.base {
            BaseType::Primitive(p) => self.primitive(*p, f.string_bound),
            BaseType::Message(name) => {
                let def = self.msgdef(name)?;
                self.message(def, depth + 1)
            }
        }
    }

    fn primitive(&mut self, p: Primitive, string_bound: Option<usize>) -> Result<Value, String> {
        Ok(match p {
            Primitive::Bool => Value::Bool(self.bytes::<1>()? != [0]),
            Primitive::Byte | Primitive::I8 => Value::I8(i8::from_le_bytes(self.bytes()?)),
            Primitive::Char | Primitive::U8 => Value::U8(u8::from_le_bytes(self.bytes()?)),
            Primitive::I16 => Value::I16(i16::from_le_bytes(self.bytes()?)),
            Primitive::U16 => Value::U16(u16::from_le_bytes(self.bytes()?)),
            Primitive::I32 => Value::I32(i32::from_le_bytes(self.bytes()?)),
            Primitive::U32 => Value::U32(u32::from_le_bytes(self.bytes()?)),
            Primitive::I64 => Value::I64(i64::from_le_bytes(self.bytes()?)),
            Primitive::U64 => Value::U64(u64::from_le_bytes(self.bytes()?)),
            Primitive::F32 => Value::F32(f32::from_le_bytes(self.bytes()?)),
            Primitive::F64 => Value::F64(f64::from_le_bytes(self.bytes()?)),
            Primitive::String => self.string(string_bound)?,
            Primitive::WString => return Err(self.err("wstring is not a ROS 1 type")),
            Primitive::Time => Value::Struct(vec![
                ("sec".into(), Value::U32(u32::from_le_bytes(self.bytes()?))),
                (
                    "nanosec".into(),
                    Value::U32(u32::from_le_bytes(self.bytes()?)),
                ),
            ]),
            Primitive::Duration => Value::Struct(vec![
                ("sec".into(), Value::I32(i32::from_le_bytes(self.bytes()?))),
                (
                    "nanosec".into(),
                    Value::I32(i32::from_le_bytes(self.bytes()?)),
                ),
            ]),
        })
    }

    /// ROS 1 strings are bytes; text that is not UTF-8 is kept with
    /// replacement characters rather than failing the message.
    fn string(&mut self, bound: Option<usize>) -> Result<Value, String> {
        let n = self.u32()? as usize;
        if let Some(b) = bound {
            if n > b {
                return Err(self.err(format!("string of {n} bytes exceeds its bound of {b}")));
            }
        }
        let bytes = self.take(n)?;
        Ok(Value::String(String::from_utf8_lossy(bytes).into_owned()))
    }

    fn array(&mut self, f: &'a FieldDef, count: usize, depth: usize) -> Result<Value, String> {
        match &f.base {
            BaseType::Primitive(p) => Ok(match p {
                Primitive::Bool => {
                    Value::Bools(self.take(count)?.iter().map(|&b| b != 0).collect())
                }
                Primitive::Byte | Primitive::I8 => packed!(self, count, i8, I8s),
                Primitive::Char | Primitive::U8 => Value::U8s(self.take(count)?.to_vec()),
                Primitive::I16 => packed!(self, count, i16, I16s),
                Primitive::U16 => packed!(self, count, u16, U16s),
                Primitive::I32 => packed!(self, count, i32, I32s),
                Primitive::U32 => packed!(self, count, u32, U32s),
                Primitive::I64 => packed!(self, count, i64, I64s),
                Primitive::U64 => packed!(self, count, u64, U64s),
                Primitive::F32 => packed!(self, count, f32, F32s),
                Primitive::F64 => packed!(self, count, f64, F64s),
                Primitive::WString => return Err(self.err("wstring is not a ROS 1 type")),
                Primitive::String | Primitive::Time | Primitive::Duration => {
                    self.check_room(count, prim_size(*p))?;
                    let mut items = Vec::with_capacity(count);
                    for i in 0..count {
                        self.path.push(PathPart::Index(i));
                        items.push(self.primitive(*p, f.string_bound)?);
                        self.path.pop();
                    }
                    Value::Array(items)
                }
            }),
            BaseType::Message(name) => {
                let def = self.msgdef(name)?;
                let min = self.min_size(name, 0)?;
                if min == 0 && count > MAX_EMPTY_ELEMENTS {
                    return Err(self.err(format!(
                        "array of {count} empty messages (at most {MAX_EMPTY_ELEMENTS})"
                    )));
                }
                self.check_room(count, min)?;
                let mut items = Vec::with_capacity(count);
                for i in 0..count {
                    self.path.push(PathPart::Index(i));
                    items.push(self.message(def, depth + 1)?);
                    self.path.pop();
                }
                Ok(Value::Array(items))
            }
        }
    }

    /// Fails unless `count` elements of at least `min` bytes each fit in
    /// what is left, so a corrupt count never sizes an allocation.
    fn check_room(&self, count: usize, min: usize) -> Result<(), String> {
        match count.checked_mul(min) {
            Some(n) if n <= self.remaining() => Ok(()),
            Some(n) => Err(self.short(Some(n))),
            None => Err(self.short(None)),
        }
    }

    /// The fewest bytes a message of type `name` can occupy.
    fn min_size(&mut self, name: &'a str, depth: usize) -> Result<usize, String> {
        if let Some(&n) = self.min_sizes.get(name) {
            return Ok(n);
        }
        if depth > MAX_DEPTH {
            return Err(self.err(format!("messages nested deeper than {MAX_DEPTH}")));
        }
        let def = self.msgdef(name)?;
        let mut total: usize = 0;
        for f in &def.fields {
            let elem = match &f.base {
                BaseType::Primitive(p) => prim_size(*p),
                BaseType::Message(m) => self.min_size(m, depth + 1)?,
            };
            let n = match f.array {
                ArrayKind::Single => elem,
                ArrayKind::Fixed(k) => elem.saturating_mul(k),
                ArrayKind::Unbounded | ArrayKind::Bounded(_) => 4,
            };
            total = total.saturating_add(n);
        }
        self.min_sizes.insert(name, total);
        Ok(total)
    }
}

/// The standard `sensor_msgs/JointState` (with the ROS 1 `std_msgs/Header`).
fn is_standard_joint_state(schema: &Schema) -> bool {
    fn shape(def: Option<&MsgDef>) -> Vec<(&str, &BaseType, Option<usize>, ArrayKind)> {
        def.map(|d| {
            d.fields
                .iter()
                .map(|f| (f.name.as_str(), &f.base, f.string_bound, f.array))
                .collect()
        })
        .unwrap_or_default()
    }
    use ArrayKind::{Single, Unbounded};
    use BaseType::Primitive as P;
    let header = BaseType::Message("std_msgs/msg/Header".into());
    schema.root == "sensor_msgs/msg/JointState"
        && shape(schema.types.get("sensor_msgs/msg/JointState"))
            == [
                ("header", &header, None, Single),
                ("name", &P(Primitive::String), None, Unbounded),
                ("position", &P(Primitive::F64), None, Unbounded),
                ("velocity", &P(Primitive::F64), None, Unbounded),
                ("effort", &P(Primitive::F64), None, Unbounded),
            ]
        && shape(schema.types.get("std_msgs/msg/Header"))
            == [
                ("seq", &P(Primitive::U32), None, Single),
                ("stamp", &P(Primitive::Time), None, Single),
                ("frame_id", &P(Primitive::String), None, Single),
            ]
}

/// A standard JointState without the schema walk; `None` on any input the
/// generic decoder would reject (it then reports the error).
fn decode_joint_state(data: &[u8]) -> Option<Value> {
    struct Cur<'a>(&'a [u8]);
    impl<'a> Cur<'a> {
        fn take(&mut self, n: usize) -> Option<&'a [u8]> {
            let (head, tail) = (self.0.get(..n)?, self.0.get(n..)?);
            self.0 = tail;
            Some(head)
        }
        fn u32(&mut self) -> Option<u32> {
            Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
        }
        fn string(&mut self) -> Option<String> {
            let n = self.u32()? as usize;
            Some(String::from_utf8_lossy(self.take(n)?).into_owned())
        }
        fn f64s(&mut self) -> Option<Vec<f64>> {
            let n = self.u32()? as usize;
            let bytes = self.take(n.checked_mul(8)?)?;
            Some(
                bytes
                    .chunks_exact(8)
                    .map(|c| <[u8; 8]>::try_from(c).map_or(0.0, f64::from_le_bytes))
                    .collect(),
            )
        }
    }
    let mut c = Cur(data);
    let seq = c.u32()?;
    let sec = c.u32()?;
    let nanosec = c.u32()?;
    let frame_id = c.string()?;
    let n = c.u32()? as usize;
    if n.checked_mul(4)? > c.0.len() {
        return None;
    }
    let mut names = Vec::with_capacity(n);
    for _ in 0..n {
        names.push(Value::String(c.string()?));
    }
    let position = c.f64s()?;
    let velocity = c.f64s()?;
    let effort = c.f64s()?;
    if !c.0.is_empty() {
        return None;
    }
    Some(Value::Struct(vec![
        (
            "header".into(),
            Value::Struct(vec![
                ("seq".into(), Value::U32(seq)),
                (
                    "stamp".into(),
                    Value::Struct(vec![
                        ("sec".into(), Value::U32(sec)),
                        ("nanosec".into(), Value::U32(nanosec)),
                    ]),
                ),
                ("frame_id".into(), Value::String(frame_id)),
            ]),
        ),
        ("name".into(), Value::Array(names)),
        ("position".into(), Value::F64s(position)),
        ("velocity".into(), Value::F64s(velocity)),
        ("effort".into(), Value::F64s(effort)),
    ]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgdef;

    const JOINT_STATE: &str = "Header header\nstring[] name\nfloat64[] position\n\
        float64[] velocity\nfloat64[] effort\n\
        ================================================================================\n\
        MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n";

    fn put_str(out: &mut Vec<u8>, s: &str) {
        out.extend_from_slice(&(s.len() as u32).to_le_bytes());
        out.extend_from_slice(s.as_bytes());
    }

    fn joint_state_bytes(names: &[&str], pos: &[f64]) -> Vec<u8> {
        let mut b = Vec::new();
        b.extend_from_slice(&7u32.to_le_bytes());
        b.extend_from_slice(&1_600_000_000u32.to_le_bytes());
        b.extend_from_slice(&250u32.to_le_bytes());
        put_str(&mut b, "base");
        b.extend_from_slice(&(names.len() as u32).to_le_bytes());
        for n in names {
            put_str(&mut b, n);
        }
        for arr in [pos, &[], pos] {
            b.extend_from_slice(&(arr.len() as u32).to_le_bytes());
            for x in arr {
                b.extend_from_slice(&x.to_le_bytes());
            }
        }
        b
    }

    #[test]
    fn joint_state_generic_and_fast_agree() {
        let schema = msgdef::parse("sensor_msgs/JointState", JOINT_STATE).unwrap();
        let dec = Ros1Decoder::new(schema.clone());
        assert!(dec.is_fast());
        let data = joint_state_bytes(&["j1", "j2"], &[0.5, -1.25]);
        let generic = decode(&schema, &data).unwrap();
        assert_eq!(
            generic.to_canonical_json(),
            r#"{"header":{"seq":7,"stamp":{"sec":1600000000,"nanosec":250},"frame_id":"base"},"name":["j1","j2"],"position":[0.5,-1.25],"velocity":[],"effort":[0.5,-1.25]}"#
        );
        assert_eq!(dec.decode(&data).unwrap(), generic);
        // Every truncation and a trailing byte: same error either way.
        let mut long = data.clone();
        long.push(0);
        for bad in (0..data.len()).map(|n| &data[..n]).chain([long.as_slice()]) {
            let e1 = decode(&schema, bad).unwrap_err();
            assert_eq!(dec.decode(bad).unwrap_err(), e1);
        }
        // A JointState with a different definition takes the generic path.
        let other = msgdef::parse(
            "sensor_msgs/JointState",
            &JOINT_STATE.replace("float64[] effort", "float32[] effort"),
        )
        .unwrap();
        assert!(!Ros1Decoder::new(other).is_fast());
    }

    #[test]
    fn every_primitive_time_duration_and_array_kind() {
        let text = "bool b\nbyte y\nchar c\nint8 i8\nuint8 u8\nint16 i16\nuint16 u16\n\
            int32 i32\nuint32 u32\nint64 i64\nuint64 u64\nfloat32 f32\nfloat64 f64\n\
            string s\ntime t\nduration d\nuint8[] bytes\nchar[2] chars\nbyte[] sbytes\n\
            bool[2] flags\nint16[] shorts\nfloat32[2] floats\nstring[] strs\ntime[] times\n\
            Sub[] subs\nSub[1] one\n====\nMSG: pkg/Sub\nint32 a\nstring n\n";
        let schema = msgdef::parse("pkg/All", text).unwrap();
        let mut b = vec![1u8, 0xff, 200, 0x80, 0xfe];
        b.extend_from_slice(&(-2i16).to_le_bytes());
        b.extend_from_slice(&65535u16.to_le_bytes());
        b.extend_from_slice(&(-3i32).to_le_bytes());
        b.extend_from_slice(&4_000_000_000u32.to_le_bytes());
        b.extend_from_slice(&(-5i64).to_le_bytes());
        b.extend_from_slice(&u64::MAX.to_le_bytes());
        b.extend_from_slice(&1.5f32.to_le_bytes());
        b.extend_from_slice(&(-0.25f64).to_le_bytes());
        put_str(&mut b, "héllo");
        b.extend_from_slice(&3_000_000_000u32.to_le_bytes());
        b.extend_from_slice(&9u32.to_le_bytes());
        b.extend_from_slice(&(-1i32).to_le_bytes());
        b.extend_from_slice(&(-2i32).to_le_bytes());
        b.extend_from_slice(&[2, 0, 0, 0, 10, 11]);
        b.extend_from_slice(&[65, 66]);
        b.extend_from_slice(&[1, 0, 0, 0, 0xff]);
        b.extend_from_slice(&[0, 2]);
        b.extend_from_slice(&[1, 0, 0, 0]);
        b.extend_from_slice(&(-7i16).to_le_bytes());
        b.extend_from_slice(&0.5f32.to_le_bytes());
        b.extend_from_slice(&2.0f32.to_le_bytes());
        b.extend_from_slice(&[2, 0, 0, 0]);
        put_str(&mut b, "a");
        put_str(&mut b, "");
        b.extend_from_slice(&[1, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]);
        b.extend_from_slice(&[1, 0, 0, 0]);
        b.extend_from_slice(&42i32.to_le_bytes());
        put_str(&mut b, "x");
        b.extend_from_slice(&43i32.to_le_bytes());
        put_str(&mut b, "y");
        let v = decode(&schema, &b).unwrap();
        assert_eq!(
            v.to_canonical_json(),
            concat!(
                r#"{"b":true,"y":-1,"c":200,"i8":-128,"u8":254,"i16":-2,"u16":65535,"#,
                r#""i32":-3,"u32":4000000000,"i64":-5,"u64":18446744073709551615,"#,
                r#""f32":1.5,"f64":-0.25,"s":"héllo","t":{"sec":3000000000,"nanosec":9},"#,
                r#""d":{"sec":-1,"nanosec":-2},"bytes":[10,11],"chars":[65,66],"#,
                r#""sbytes":[-1],"flags":[false,true],"shorts":[-7],"floats":[0.5,2.0],"#,
                r#""strs":["a",""],"times":[{"sec":1,"nanosec":2}],"#,
                r#""subs":[{"a":42,"n":"x"}],"one":[{"a":43,"n":"y"}]}"#
            )
        );
        assert!(matches!(v.field("bytes"), Some(Value::U8s(_))));
        assert!(matches!(v.field("sbytes"), Some(Value::I8s(_))));
    }

    #[test]
    fn short_long_and_lying_messages_are_errors() {
        let schema = msgdef::parse(
            "pkg/T",
            "int32 a\nSub[] subs\n====\nMSG: pkg/Sub\nfloat64 x\n",
        )
        .unwrap();
        let mut b = 5i32.to_le_bytes().to_vec();
        b.extend_from_slice(&2u32.to_le_bytes());
        b.extend_from_slice(&1.0f64.to_le_bytes());
        b.extend_from_slice(&2.0f64.to_le_bytes());
        assert!(decode(&schema, &b).is_ok());
        let e = decode(&schema, &b[..2]).unwrap_err();
        assert_eq!(
            e,
            "message is 2 bytes, schema needs at least 4 at field `a`"
        );
        // The count says 2 elements of 8 bytes; only 12 bytes follow.
        let e = decode(&schema, &b[..20]).unwrap_err();
        assert_eq!(
            e,
            "message is 20 bytes, schema needs at least 24 at field `subs`"
        );
        let mut long = b.clone();
        long.extend_from_slice(&[0, 0, 0]);
        let e = decode(&schema, &long).unwrap_err();
        assert!(e.starts_with("3 trailing bytes"), "{e}");
        // A huge count is refused before anything is allocated.
        let mut lying = 5i32.to_le_bytes().to_vec();
        lying.extend_from_slice(&u32::MAX.to_le_bytes());
        let e = decode(&schema, &lying).unwrap_err();
        assert!(e.contains("at field `subs`"), "{e}");
        let s = msgdef::parse("pkg/S", "string[] n\n").unwrap();
        let mut lying = 1u32.to_le_bytes().to_vec();
        lying.extend_from_slice(&u32::MAX.to_le_bytes());
        let e = decode(&s, &lying).unwrap_err();
        assert!(e.contains("at field `n.0`"), "{e}");
        let s = msgdef::parse("pkg/S", "float64[] v\n").unwrap();
        let e = decode(&s, &u32::MAX.to_le_bytes()).unwrap_err();
        assert!(e.contains("needs at least 34359738364"), "{e}");
        // Empty messages cannot bound a count by size.
        let s = msgdef::parse("pkg/S", "E[] e\n====\nMSG: pkg/E\n").unwrap();
        assert_eq!(
            decode(&s, &3u32.to_le_bytes()).unwrap().to_canonical_json(),
            r#"{"e":[{},{},{}]}"#
        );
        assert!(decode(&s, &u32::MAX.to_le_bytes()).is_err());
    }

    #[test]
    fn arbitrary_bytes_never_panic() {
        let schema = msgdef::parse("sensor_msgs/JointState", JOINT_STATE).unwrap();
        let dec = Ros1Decoder::new(schema.clone());
        let data = joint_state_bytes(&["a", "bb", "ccc"], &[1.0, 2.0, 3.0]);
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        for round in 0..4000 {
            let mut d = data.clone();
            for _ in 0..(1 + round % 4) {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let i = (state as usize) % d.len();
                d[i] = (state >> 32) as u8;
            }
            let cut = (state >> 40) as usize % (d.len() + 1);
            let generic = decode(&schema, &d[..cut]);
            assert_eq!(dec.decode(&d[..cut]), generic);
        }
    }
}
