//! The JSON files of an export: `meta/info.json` and `meta/stats.json`,
//! keys in LeRobot's order, indented by four spaces as LeRobot writes them.

use serde::ser::{SerializeMap, Serializer};
use serde::Serialize;
use serde_json::{json, Value};

use super::stats::{Stats, QUANTILES};
use super::videos::{Camera, VIDEO_PATH};

/// LeRobot v3.0's data file template.
pub(crate) const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub(crate) const CHUNKS_SIZE: i64 = 1000;
pub(crate) const DATA_FILES_SIZE_IN_MB: u64 = 100;
pub(crate) const VIDEO_FILES_SIZE_IN_MB: u64 = 500;

/// A JSON object whose keys keep the order given.
pub(crate) struct Ordered<T>(pub Vec<(String, T)>);

impl<T: Serialize> Serialize for Ordered<T> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

/// One feature of `info.json`.
#[derive(Serialize)]
pub(crate) struct Feature {
    pub dtype: &'static str,
    pub shape: Vec<u64>,
    pub names: Value,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub info: Option<Ordered<Value>>,
}

impl Feature {
    pub fn vector(names: &[String]) -> Self {
        Feature {
            dtype: "float32",
            shape: vec![names.len() as u64],
            names: json!(names),
            info: None,
        }
    }
    pub fn scalar(dtype: &'static str) -> Self {
        Feature {
            dtype,
            shape: vec![1],
            names: Value::Null,
            info: None,
        }
    }
    pub fn video(c: &Camera, fps: f64) -> Self {
        let p = &c.probe;
        let info = [
            ("video.height", json!(p.height)),
            ("video.width", json!(p.width)),
            ("video.codec", json!(p.codec)),
            ("video.pix_fmt", json!(p.pix_fmt)),
            ("video.is_depth_map", json!(false)),
            ("video.fps", number(fps)),
            ("video.channels", json!(3)),
            ("has_audio", json!(false)),
        ];
        Feature {
            dtype: "video",
            shape: vec![p.height, p.width, 3],
            names: json!(["height", "width", "channels"]),
            info: Some(Ordered(
                info.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
            )),
        }
    }
}

/// An integral rate as an integer (LeRobot's `fps` is an int).
pub(crate) fn number(x: f64) -> Value {
    if x.fract() == 0.0 && x.abs() < 1e15 {
        json!(x as i64)
    } else {
        json!(x)
    }
}

/// `meta/info.json`.
#[derive(Serialize)]
pub(crate) struct Info<'a> {
    pub codebase_version: &'static str,
    pub robot_type: &'a str,
    pub total_episodes: usize,
    pub total_frames: usize,
    pub total_tasks: usize,
    pub chunks_size: i64,
    pub data_files_size_in_mb: u64,
    pub video_files_size_in_mb: u64,
    pub fps: Value,
    pub splits: Ordered<String>,
    pub data_path: &'static str,
    pub video_path: Option<&'static str>,
    pub features: Ordered<Feature>,
}

impl<'a> Info<'a> {
    pub fn new(robot_type: &'a str, totals: (usize, usize, usize), fps: f64) -> Self {
        let (episodes, frames, tasks) = totals;
        Info {
            codebase_version: "v3.0",
            robot_type,
            total_episodes: episodes,
            total_frames: frames,
            total_tasks: tasks,
            chunks_size: CHUNKS_SIZE,
            data_files_size_in_mb: DATA_FILES_SIZE_IN_MB,
            video_files_size_in_mb: VIDEO_FILES_SIZE_IN_MB,
            fps: number(fps),
            splits: Ordered(vec![("train".into(), format!("0:{episodes}"))]),
            data_path: DATA_PATH,
            video_path: None,
            features: Ordered(Vec::new()),
        }
    }

    pub fn with_videos(mut self, any: bool) -> Self {
        self.video_path = any.then_some(VIDEO_PATH);
        self
    }
}

/// One feature's statistics as `stats.json` holds them.
pub(crate) fn stats_json(s: &Stats) -> Ordered<Value> {
    let ints = |v: &[f64]| -> Value {
        if s.integer {
            json!(v.iter().map(|x| *x as i64).collect::<Vec<_>>())
        } else {
            json!(v)
        }
    };
    let mut o = vec![
        ("min".to_string(), ints(&s.min)),
        ("max".to_string(), ints(&s.max)),
        ("mean".to_string(), json!(s.mean)),
        ("std".to_string(), json!(s.std)),
        ("count".to_string(), json!([s.count])),
    ];
    for (i, (name, _)) in QUANTILES.iter().enumerate() {
        o.push((name.to_string(), json!(s.quantiles[i])));
    }
    Ordered(o)
}

/// JSON indented by four spaces, no trailing newline (Python's
/// `json.dump(..., indent=4)`).
pub(crate) fn to_json<T: Serialize>(v: &T) -> Vec<u8> {
    let mut out = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut out, fmt);
    v.serialize(&mut ser).expect("JSON serializes");
    out
}
