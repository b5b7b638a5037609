//! Decoded messages as a typed tree.
//!
//! One representation for both serializations, so the topic mapping and the
//! tests that compare against `rosbags` see the same thing whether a message
//! came from a ROS 1 bag or a ROS 2 CDR stream. Primitive arrays stay packed
//! (`F64s`, `U8s`, ...) because joint vectors and image bytes are the bulk of
//! robot data and a `Vec<Value>` per element would dominate decode time.

use std::fmt::Write as _;

#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Bool(bool),
    I8(i8),
    U8(u8),
    I16(i16),
    U16(u16),
    I32(i32),
    U32(u32),
    I64(i64),
    U64(u64),
    F32(f32),
    F64(f64),
    String(String),
    /// ROS 1 `time` / `duration` and ROS 2 `builtin_interfaces` stamps are
    /// decoded as structs (`sec`/`nsec` or `sec`/`nanosec`), not here.
    Bools(Vec<bool>),
    I8s(Vec<i8>),
    U8s(Vec<u8>),
    I16s(Vec<i16>),
    U16s(Vec<u16>),
    I32s(Vec<i32>),
    U32s(Vec<u32>),
    I64s(Vec<i64>),
    U64s(Vec<u64>),
    F32s(Vec<f32>),
    F64s(Vec<f64>),
    /// Arrays of strings or of nested messages.
    Array(Vec<Value>),
    /// A message: field names in definition order.
    Struct(Vec<(String, Value)>),
}

impl Value {
    /// A field of a struct by name.
    pub fn field(&self, name: &str) -> Option<&Value> {
        match self {
            Value::Struct(fields) => fields.iter().find(|(n, _)| n == name).map(|(_, v)| v),
            _ => None,
        }
    }

    /// A nested field by dotted path (`pose.position.x`, `header.stamp`);
    /// a numeric component indexes an array (`points.0.positions`).
    pub fn path(&self, path: &str) -> Option<&Value> {
        let mut cur = self;
        for part in path.split('.').filter(|p| !p.is_empty()) {
            cur = match cur {
                Value::Struct(_) => cur.field(part)?,
                Value::Array(items) => items.get(part.parse::<usize>().ok()?)?,
                _ => return None,
            };
        }
        Some(cur)
    }

    /// A numeric scalar as f64 (booleans as 0/1).
    pub fn as_f64(&self) -> Option<f64> {
        Some(match *self {
            Value::Bool(b) => b as u8 as f64,
            Value::I8(v) => v as f64,
            Value::U8(v) => v as f64,
            Value::I16(v) => v as f64,
            Value::U16(v) => v as f64,
            Value::I32(v) => v as f64,
            Value::U32(v) => v as f64,
            Value::I64(v) => v as f64,
            Value::U64(v) => v as f64,
            Value::F32(v) => v as f64,
            Value::F64(v) => v,
            _ => return None,
        })
    }

    /// A numeric array (or scalar, as one element) as f64s.
    pub fn to_f64_vec(&self) -> Option<Vec<f64>> {
        fn conv<T: Copy + Into<f64>>(v: &[T]) -> Vec<f64> {
            v.iter().map(|&x| x.into()).collect()
        }
        Some(match self {
            Value::Bools(v) => v.iter().map(|&b| b as u8 as f64).collect(),
            Value::I8s(v) => conv(v),
            Value::U8s(v) => conv(v),
            Value::I16s(v) => conv(v),
            Value::U16s(v) => conv(v),
            Value::I32s(v) => conv(v),
            Value::U32s(v) => conv(v),
            Value::I64s(v) => v.iter().map(|&x| x as f64).collect(),
            Value::U64s(v) => v.iter().map(|&x| x as f64).collect(),
            Value::F32s(v) => conv(v),
            Value::F64s(v) => v.clone(),
            Value::Array(items) => items
                .iter()
                .map(Value::as_f64)
                .collect::<Option<Vec<f64>>>()?,
            other => vec![other.as_f64()?],
        })
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::String(s) => Some(s),
            _ => None,
        }
    }

    /// Strings of a string array.
    pub fn to_strings(&self) -> Option<Vec<&str>> {
        match self {
            Value::Array(items) => items.iter().map(Value::as_str).collect(),
            _ => None,
        }
    }

    /// A `time`/`builtin_interfaces/Time` struct (`sec` + `nsec`/`nanosec`)
    /// as nanoseconds.
    pub fn as_stamp_ns(&self) -> Option<i128> {
        let sec = self.field("sec").or_else(|| self.field("secs"))?.as_f64()? as i128;
        let nsec = self
            .field("nanosec")
            .or_else(|| self.field("nsec"))
            .or_else(|| self.field("nsecs"))?
            .as_f64()? as i128;
        Some(sec * 1_000_000_000 + nsec)
    }

    /// Canonical JSON text: the form both the native decoders and the
    /// `rosbags` oracle are rendered to for comparison. Floats use Rust's
    /// shortest round-trip form (f32 widened to f64 is printed as the f32's
    /// own shortest form), NaN/Inf as strings, byte arrays as lists.
    pub fn to_canonical_json(&self) -> String {
        let mut out = String::new();
        self.write_json(&mut out);
        out
    }

    fn write_json(&self, out: &mut String) {
        fn f64s(out: &mut String, v: f64) {
            if v.is_finite() {
                let _ = write!(out, "{v:?}");
            } else {
                let _ = write!(out, "\"{v}\"");
            }
        }
        fn f32s(out: &mut String, v: f32) {
            if v.is_finite() {
                let _ = write!(out, "{v:?}");
            } else {
                let _ = write!(out, "\"{v}\"");
            }
        }
        fn list<T>(out: &mut String, items: &[T], mut f: impl FnMut(&mut String, &T)) {
            out.push('[');
            for (i, x) in items.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                f(out, x);
            }
            out.push(']');
        }
        match self {
            Value::Bool(b) => out.push_str(if *b { "true" } else { "false" }),
            Value::I8(v) => write!(out, "{v}").unwrap_or(()),
            Value::U8(v) => write!(out, "{v}").unwrap_or(()),
            Value::I16(v) => write!(out, "{v}").unwrap_or(()),
            Value::U16(v) => write!(out, "{v}").unwrap_or(()),
            Value::I32(v) => write!(out, "{v}").unwrap_or(()),
            Value::U32(v) => write!(out, "{v}").unwrap_or(()),
            Value::I64(v) => write!(out, "{v}").unwrap_or(()),
            Value::U64(v) => write!(out, "{v}").unwrap_or(()),
            Value::F32(v) => f32s(out, *v),
            Value::F64(v) => f64s(out, *v),
            Value::String(s) => out.push_str(&serde_json::to_string(s).unwrap_or_default()),
            Value::Bools(v) => list(out, v, |o, b| o.push_str(if *b { "true" } else { "false" })),
            Value::I8s(v) => list(out, v, |o, x| write!(o, "{x}").unwrap_or(())),
            Value::U8s(v) => list(out, v, |o, x| write!(o, "{x}").unwrap_or(())),
            Value::I16s(v) => list(out, v, |o, x| write!(o, "{x}").unwrap_or(())),
            Value::U16s(v) => list(out, v, |o, x| write!(o, "{x}").unwrap_or(())),
            Value::I32s(v) => list(out, v, |o, x| write!(o, "{x}").unwrap_or(())),
            Value::U32s(v) => list(out, v, |o, x| write!(o, "{x}").unwrap_or(())),
            Value::I64s(v) => list(out, v, |o, x| write!(o, "{x}").unwrap_or(())),
            Value::U64s(v) => list(out, v, |o, x| write!(o, "{x}").unwrap_or(())),
            Value::F32s(v) => list(out, v, |o, x| f32s(o, *x)),
            Value::F64s(v) => list(out, v, |o, x| f64s(o, *x)),
            Value::Array(items) => list(out, items, |o, x| x.write_json(o)),
            Value::Struct(fields) => {
                out.push('{');
                for (i, (name, v)) in fields.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    out.push_str(&serde_json::to_string(name).unwrap_or_default());
                    out.push(':');
                    v.write_json(out);
                }
                out.push('}');
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose() -> Value {
        Value::Struct(vec![
            (
                "header".into(),
                Value::Struct(vec![(
                    "stamp".into(),
                    Value::Struct(vec![
                        ("sec".into(), Value::I32(3)),
                        ("nanosec".into(), Value::U32(250)),
                    ]),
                )]),
            ),
            (
                "name".into(),
                Value::Array(vec![Value::String("j1".into())]),
            ),
            ("position".into(), Value::F64s(vec![0.5, -1.0])),
        ])
    }

    #[test]
    fn paths_stamps_and_vectors() {
        let v = pose();
        assert_eq!(
            v.path("header.stamp").and_then(Value::as_stamp_ns),
            Some(3_000_000_250)
        );
        assert_eq!(
            v.path("position").and_then(Value::to_f64_vec),
            Some(vec![0.5, -1.0])
        );
        assert_eq!(v.path("name.0").and_then(Value::as_str), Some("j1"));
        assert_eq!(v.path("name").and_then(Value::to_strings), Some(vec!["j1"]));
        assert!(v.path("header.frame_id").is_none());
    }

    #[test]
    fn canonical_json() {
        let v = Value::Struct(vec![
            ("a".into(), Value::F32s(vec![0.1, f32::NAN])),
            ("b".into(), Value::String("x\"y".into())),
            ("c".into(), Value::U8s(vec![1, 2])),
        ]);
        assert_eq!(
            v.to_canonical_json(),
            r#"{"a":[0.1,"NaN"],"b":"x\"y","c":[1,2]}"#
        );
    }
}
