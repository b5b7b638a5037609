//! Hand-written CDR decoders for the bulk types of robot recordings
//! (joint states, poses, float arrays, trajectories, compressed images).
//!
//! These topics carry most of a recording's messages, so they skip the
//! schema walk (type lookups per nested message, per-field dispatch). A
//! fast path is chosen only when the recording's definition parses to
//! exactly the standard schema, and it produces exactly the `Value` the
//! generic decoder would, so choosing it never changes a result.

use super::cdr::Reader;
use super::msgdef::{self, Schema};
use super::Value;

const HEADER: &str =
    "================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

/// The standard ROS 2 definitions (constants and defaults do not change
/// the wire format; defaults are not part of the schema).
fn standard(kind: FastPath) -> (&'static str, String) {
    match kind {
        FastPath::JointState => (
            "sensor_msgs/msg/JointState",
            format!(
                "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n{HEADER}"
            ),
        ),
        FastPath::PoseStamped => (
            "geometry_msgs/msg/PoseStamped",
            format!(
                "std_msgs/Header header\nPose pose\n{HEADER}================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"
            ),
        ),
        FastPath::Float64MultiArray => (
            "std_msgs/msg/Float64MultiArray",
            "MultiArrayLayout layout\nfloat64[] data
================================================================================
MSG: std_msgs/MultiArrayLayout
MultiArrayDimension[] dim
uint32 data_offset
================================================================================
MSG: std_msgs/MultiArrayDimension
string label
uint32 size
uint32 stride
"
            .to_string(),
        ),
        FastPath::JointTrajectory => (
            "trajectory_msgs/msg/JointTrajectory",
            format!(
                "std_msgs/Header header\nstring[] joint_names\nJointTrajectoryPoint[] points\n{HEADER}================================================================================
MSG: trajectory_msgs/JointTrajectoryPoint
float64[] positions
float64[] velocities
float64[] accelerations
float64[] effort
builtin_interfaces/Duration time_from_start
================================================================================
MSG: builtin_interfaces/Duration
int32 sec
uint32 nanosec
"
            ),
        ),
        FastPath::CompressedImage => (
            "sensor_msgs/msg/CompressedImage",
            format!("std_msgs/Header header\nstring format\nuint8[] data\n{HEADER}"),
        ),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FastPath {
    JointState,
    PoseStamped,
    Float64MultiArray,
    JointTrajectory,
    CompressedImage,
}

const ALL: [FastPath; 5] = [
    FastPath::JointState,
    FastPath::PoseStamped,
    FastPath::Float64MultiArray,
    FastPath::JointTrajectory,
    FastPath::CompressedImage,
];

impl FastPath {
    /// The fast path whose standard schema equals `schema`, if any.
    pub fn for_schema(schema: &Schema) -> Option<FastPath> {
        ALL.into_iter().find(|&k| {
            let (root, text) = standard(k);
            root == schema.root && msgdef::parse(root, &text).is_ok_and(|s| &s == schema)
        })
    }

    /// The standard schema of this type.
    #[cfg(test)]
    pub fn schema(self) -> Result<Schema, String> {
        let (root, text) = standard(self);
        msgdef::parse(root, &text)
    }

    pub fn decode(self, data: &[u8]) -> Result<Value, String> {
        let mut r = Reader::new(data)?;
        let v = match self {
            FastPath::JointState => Value::Struct(vec![
                ("header".into(), header(&mut r)?),
                ("name".into(), strings(&mut r, "name")?),
                ("position".into(), f64s(&mut r, "position")?),
                ("velocity".into(), f64s(&mut r, "velocity")?),
                ("effort".into(), f64s(&mut r, "effort")?),
            ]),
            FastPath::PoseStamped => {
                let h = header(&mut r)?;
                let mut f = [0f64; 7];
                for (i, x) in f.iter_mut().enumerate() {
                    *x = f64::from_bits(r.u64(["x", "y", "z", "x", "y", "z", "w"][i])?);
                }
                let xyz = |a: &[f64]| {
                    Value::Struct(vec![
                        ("x".into(), Value::F64(a[0])),
                        ("y".into(), Value::F64(a[1])),
                        ("z".into(), Value::F64(a[2])),
                    ])
                };
                let Value::Struct(mut q) = xyz(&f[3..6]) else {
                    unreachable!("xyz builds a struct")
                };
                q.push(("w".into(), Value::F64(f[6])));
                Value::Struct(vec![
                    ("header".into(), h),
                    (
                        "pose".into(),
                        Value::Struct(vec![
                            ("position".into(), xyz(&f[..3])),
                            ("orientation".into(), Value::Struct(q)),
                        ]),
                    ),
                ])
            }
            FastPath::Float64MultiArray => {
                let n = r.count("dim", 13, None)?;
                let mut dims = Vec::with_capacity(n);
                for _ in 0..n {
                    dims.push(Value::Struct(vec![
                        ("label".into(), Value::String(r.string("label", None)?)),
                        ("size".into(), Value::U32(r.u32("size")?)),
                        ("stride".into(), Value::U32(r.u32("stride")?)),
                    ]));
                }
                let layout = Value::Struct(vec![
                    ("dim".into(), Value::Array(dims)),
                    ("data_offset".into(), Value::U32(r.u32("data_offset")?)),
                ]);
                Value::Struct(vec![
                    ("layout".into(), layout),
                    ("data".into(), f64s(&mut r, "data")?),
                ])
            }
            FastPath::JointTrajectory => {
                let h = header(&mut r)?;
                let names = strings(&mut r, "joint_names")?;
                let n = r.count("points", 24, None)?;
                let mut points = Vec::with_capacity(n);
                for _ in 0..n {
                    points.push(Value::Struct(vec![
                        ("positions".into(), f64s(&mut r, "positions")?),
                        ("velocities".into(), f64s(&mut r, "velocities")?),
                        ("accelerations".into(), f64s(&mut r, "accelerations")?),
                        ("effort".into(), f64s(&mut r, "effort")?),
                        ("time_from_start".into(), stamp(&mut r, "time_from_start")?),
                    ]));
                }
                Value::Struct(vec![
                    ("header".into(), h),
                    ("joint_names".into(), names),
                    ("points".into(), Value::Array(points)),
                ])
            }
            FastPath::CompressedImage => {
                let h = header(&mut r)?;
                let format = r.string("format", None)?;
                let n = r.count("data", 1, None)?;
                Value::Struct(vec![
                    ("header".into(), h),
                    ("format".into(), Value::String(format)),
                    ("data".into(), Value::U8s(r.bytes(n, "data")?)),
                ])
            }
        };
        r.finish()?;
        Ok(v)
    }
}

fn stamp(r: &mut Reader<'_>, what: &str) -> Result<Value, String> {
    Ok(Value::Struct(vec![
        ("sec".into(), Value::I32(r.u32(what)? as i32)),
        ("nanosec".into(), Value::U32(r.u32(what)?)),
    ]))
}

fn header(r: &mut Reader<'_>) -> Result<Value, String> {
    Ok(Value::Struct(vec![
        ("stamp".into(), stamp(r, "stamp")?),
        (
            "frame_id".into(),
            Value::String(r.string("frame_id", None)?),
        ),
    ]))
}

fn strings(r: &mut Reader<'_>, what: &str) -> Result<Value, String> {
    let n = r.count(what, 5, None)?;
    let mut v = Vec::with_capacity(n);
    for _ in 0..n {
        v.push(Value::String(r.string(what, None)?));
    }
    Ok(Value::Array(v))
}

fn f64s(r: &mut Reader<'_>, what: &str) -> Result<Value, String> {
    let n = r.count(what, 8, None)?;
    Ok(Value::F64s(r.f64s(n, what)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cdr;

    /// A small CDR writer for generating messages of the standard types.
    struct W(Vec<u8>);
    impl W {
        fn new() -> W {
            W(vec![0, 1, 0, 0])
        }
        fn align(&mut self, n: usize) {
            while !(self.0.len() - 4).is_multiple_of(n) {
                self.0.push(0);
            }
        }
        fn u32(&mut self, v: u32) {
            self.align(4);
            self.0.extend(v.to_le_bytes());
        }
        fn f64(&mut self, v: f64) {
            self.align(8);
            self.0.extend(v.to_le_bytes());
        }
        fn s(&mut self, s: &str) {
            self.u32(s.len() as u32 + 1);
            self.0.extend(s.as_bytes());
            self.0.push(0);
        }
        fn header(&mut self, sec: i32) {
            self.u32(sec as u32);
            self.u32(250);
            self.s("base_link");
        }
        fn f64s(&mut self, v: &[f64]) {
            self.u32(v.len() as u32);
            for &x in v {
                self.f64(x);
            }
        }
    }

    fn check(kind: FastPath, msgs: &[Vec<u8>]) {
        let schema = kind.schema().unwrap();
        assert_eq!(FastPath::for_schema(&schema), Some(kind));
        for m in msgs {
            let fast = kind.decode(m);
            let generic = cdr::decode(&schema, m);
            assert_eq!(fast, generic, "{kind:?}");
            assert!(fast.is_ok(), "{kind:?}: {fast:?}");
            // Every cut of the message fails alike on both paths.
            for cut in 0..m.len().saturating_sub(3) {
                assert_eq!(
                    kind.decode(&m[..cut]).is_err(),
                    cdr::decode(&schema, &m[..cut]).is_err(),
                    "{kind:?} cut {cut}"
                );
            }
        }
    }

    #[test]
    fn fast_paths_equal_the_generic_decoder() {
        let mut js = Vec::new();
        for n in [0usize, 1, 6] {
            let mut w = W::new();
            w.header(n as i32);
            w.u32(n as u32);
            for i in 0..n {
                w.s(&format!("joint{i}"));
            }
            let v: Vec<f64> = (0..n).map(|i| i as f64 * 0.1 - 0.3).collect();
            w.f64s(&v);
            w.f64s(&v[..n / 2]);
            w.f64s(&[]);
            js.push(w.0);
        }
        check(FastPath::JointState, &js);

        let mut w = W::new();
        w.header(7);
        for x in [1.0, 2.0, 3.0, 0.0, 0.0, 0.6, 0.8] {
            w.f64(x);
        }
        check(FastPath::PoseStamped, &[w.0]);

        let mut w = W::new();
        w.u32(2);
        w.s("rows");
        w.u32(2);
        w.u32(6);
        w.s("cols");
        w.u32(3);
        w.u32(3);
        w.u32(0);
        w.f64s(&[1.5, -2.5, 3.0, 4.0, 5.0, 6.0]);
        check(FastPath::Float64MultiArray, &[w.0]);

        let mut w = W::new();
        w.header(3);
        w.u32(2);
        w.s("a");
        w.s("b");
        w.u32(2);
        for k in 0..2 {
            w.f64s(&[k as f64, 1.0]);
            w.f64s(&[]);
            w.f64s(&[0.5]);
            w.f64s(&[]);
            w.u32(k);
            w.u32(5);
        }
        check(FastPath::JointTrajectory, &[w.0]);

        let mut w = W::new();
        w.header(1);
        w.s("jpeg");
        w.u32(5);
        w.0.extend([0xff, 0xd8, 0xff, 0xe0, 0x00]);
        check(FastPath::CompressedImage, &[w.0]);
    }

    #[test]
    fn custom_type_with_a_standard_name_is_not_fast() {
        let s = msgdef::parse(
            "sensor_msgs/msg/JointState",
            &format!("std_msgs/Header header\nstring[] name\nfloat32[] position\n{HEADER}"),
        )
        .unwrap();
        assert_eq!(FastPath::for_schema(&s), None);
    }
}
