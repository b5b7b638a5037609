//! Record kind `images` (FORMAT.md): video frames a dataset references,
//! decoded and re-encoded as JPEG, keyed by the reference itself, so a
//! trainer resolves `<video>#frame=<N>` to bytes without a video decoder.

use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{
    BinaryBuilder, Float64Builder, Int32Builder, Int64Builder, StringBuilder,
};
use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use shards::RecordKind;

use crate::dataset::{DatasetRef, KindAttrs};
use crate::RecordError;

/// The reference of frame `frame` of the video at `path`: an `images`
/// row's `key`, and what vqa images and stream observations point at.
pub fn frame_key(path: &str, frame: i64) -> String {
    format!("{path}#frame={frame}")
}

/// The video path and frame number of a [`frame_key`]; `None` for a
/// reference without a `#frame=<integer>` suffix (an image file).
pub fn split_frame_key(key: &str) -> Option<(&str, i64)> {
    let (path, frame) = key.rsplit_once("#frame=")?;
    Some((path, frame.parse().ok()?))
}

/// The `images` schema.
pub fn images_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("key", DataType::Utf8, false),
        Field::new("file", DataType::Utf8, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new("timestamp", DataType::Float64, false),
        Field::new("width", DataType::Int32, false),
        Field::new("height", DataType::Int32, false),
        Field::new("jpeg", DataType::Binary, false),
        Field::new("xxh3", DataType::Utf8, false),
    ]))
}

/// `attrs` of an `images` manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImagesAttrs {
    /// 1: this layout (what the Python `ImageStore` checks).
    pub images_format: u32,
    /// The dataset whose references were decoded, and its kind.
    pub source: DatasetRef,
    pub source_kind: String,
    /// Where the referenced video files were read from.
    pub video_root: String,
    /// `{max_side, jpeg_quality, decoder}` (`decoder`: the ffmpeg version line).
    pub decode: Value,
    pub images: u64,
    /// References that gave no image (`file: frame N: reason`, the first 100).
    pub bad_records: Vec<String>,
    pub skipped: u64,
    /// References that are not frames of a video file (RLDS records, HDF5
    /// datasets, image files): counted, not decoded.
    pub not_video: u64,
    #[serde(default)]
    pub failed_units: Value,
}

impl KindAttrs for ImagesAttrs {
    const KIND: RecordKind = RecordKind::Images;
    fn schema(&self, _manifest: &Path) -> Result<SchemaRef, RecordError> {
        Ok(images_schema())
    }
    fn schema_args(&self) -> String {
        "v1".into()
    }
}

/// One decoded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageRecord {
    pub key: String,
    pub file: String,
    pub frame_index: i64,
    pub timestamp: f64,
    pub width: i32,
    pub height: i32,
    pub jpeg: Vec<u8>,
}

/// Image records as one batch of [`images_schema`].
pub fn images_batch(rows: &[ImageRecord]) -> RecordBatch {
    let mut key = StringBuilder::new();
    let mut file = StringBuilder::new();
    let mut frame = Int64Builder::new();
    let mut ts = Float64Builder::new();
    let (mut w, mut h) = (Int32Builder::new(), Int32Builder::new());
    let mut jpeg = BinaryBuilder::new();
    let mut xxh3 = StringBuilder::new();
    for r in rows {
        key.append_value(&r.key);
        file.append_value(&r.file);
        frame.append_value(r.frame_index);
        ts.append_value(r.timestamp);
        w.append_value(r.width);
        h.append_value(r.height);
        jpeg.append_value(&r.jpeg);
        xxh3.append_value(format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&r.jpeg)));
    }
    let cols: Vec<ArrayRef> = vec![
        Arc::new(key.finish()),
        Arc::new(file.finish()),
        Arc::new(frame.finish()),
        Arc::new(ts.finish()),
        Arc::new(w.finish()),
        Arc::new(h.finish()),
        Arc::new(jpeg.finish()),
        Arc::new(xxh3.finish()),
    ];
    RecordBatch::try_new(images_schema(), cols).expect("columns match the schema")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_keys_round_trip_and_image_paths_are_not_frames() {
        assert_eq!(frame_key("videos/a.mp4", 12), "videos/a.mp4#frame=12");
        assert_eq!(
            split_frame_key("videos/a.mp4#frame=12"),
            Some(("videos/a.mp4", 12))
        );
        // A recording's `<bag>#/<topic>#frame=N`; only the last suffix is
        // the frame, whatever the path holds.
        assert_eq!(
            split_frame_key("r.bag#/cam#frame=3"),
            Some(("r.bag#/cam", 3))
        );
        assert_eq!(
            split_frame_key("d#frame=1/v.mp4#frame=3"),
            Some(("d#frame=1/v.mp4", 3))
        );
        assert_eq!(split_frame_key("images/0001.jpg"), None);
        assert_eq!(split_frame_key("odd#frame=x.png"), None);
    }
}
