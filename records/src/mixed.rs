//! Record kind `mixed_samples` (FORMAT.md, `attrs.mix_format` = 1): a
//! training stage's stream in stream order, one sample per row.

use std::path::Path;
use std::sync::Arc;

use arrow_array::{
    ArrayRef, Float64Array, Int64Array, ListArray, RecordBatch, StringArray, StructArray,
    UInt32Array, UInt64Array,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use shards::RecordKind;

use crate::dataset::KindAttrs;
use crate::RecordError;

/// Version of the `mixed_samples` record layout (manifest `attrs.mix_format`).
pub const MIX_FORMAT_VERSION: u32 = 1;

fn turn_fields() -> Fields {
    Fields::from(vec![
        Field::new("role", DataType::Utf8, false),
        Field::new("text", DataType::Utf8, false),
    ])
}

fn obs_fields() -> Fields {
    Fields::from(vec![
        Field::new("kind", DataType::Utf8, false),
        Field::new("camera", DataType::Utf8, true),
        Field::new("path", DataType::Utf8, false),
        Field::new("frame_index", DataType::Int64, true),
        Field::new("timestamp", DataType::Float64, true),
    ])
}

fn list_of(dt: DataType, nullable: bool) -> DataType {
    DataType::List(Arc::new(Field::new("item", dt, nullable)))
}

fn position_fields() -> Vec<Field> {
    vec![
        Field::new("index", DataType::UInt64, false),
        Field::new("step", DataType::UInt64, false),
        Field::new("slot", DataType::UInt32, false),
        Field::new("source", DataType::Utf8, false),
        Field::new("source_row", DataType::UInt64, false),
        Field::new("epoch", DataType::UInt64, false),
    ]
}

/// The `mixed_samples` schema; `plan_only` keeps just the ordering columns.
pub fn mixed_schema(plan_only: bool) -> SchemaRef {
    let mut f = position_fields();
    if !plan_only {
        f.extend([
            Field::new("category", DataType::Utf8, false),
            Field::new("sample_id", DataType::Utf8, false),
            Field::new(
                "conversation",
                list_of(DataType::Struct(turn_fields()), true),
                false,
            ),
            Field::new(
                "observations",
                list_of(DataType::Struct(obs_fields()), true),
                false,
            ),
            Field::new("action_ids", list_of(DataType::UInt32, false), false),
            Field::new("tokens", DataType::UInt64, false),
        ]);
    }
    Arc::new(Schema::new(f))
}

/// `attrs` of a `mixed_samples` manifest (FORMAT.md lists every field).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MixAttrs {
    pub mix_format: u32,
    pub stage: u32,
    pub seed: u64,
    pub global_batch: u64,
    pub steps: u64,
    pub start_step: u64,
    pub plan_only: bool,
    pub stream_hash: String,
    pub weight_by: Value,
    pub sources: Vec<Value>,
    pub quotas: Vec<Value>,
    pub token_mapping: Value,
    pub token_rule: Value,
    pub cursor: Value,
    #[serde(default)]
    pub failed_units: Value,
}

impl KindAttrs for MixAttrs {
    const KIND: RecordKind = RecordKind::MixedSamples;
    fn schema(&self, manifest: &Path) -> Result<SchemaRef, RecordError> {
        if self.mix_format != MIX_FORMAT_VERSION {
            return Err(RecordError::invalid(
                manifest,
                format!(
                    "attrs.mix_format is {}, this build reads {MIX_FORMAT_VERSION}",
                    self.mix_format
                ),
            ));
        }
        Ok(mixed_schema(self.plan_only))
    }
    fn schema_args(&self) -> String {
        format!("plan_only = {}", self.plan_only)
    }
}

/// What a stream sample points at for its visual input.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Observation {
    /// `image` (a file) or `video_frame` (a frame of a video file).
    pub kind: &'static str,
    pub camera: Option<String>,
    /// Relative to the source's data root (vqa) or the chunk dataset's
    /// source root (action codes).
    pub path: String,
    pub frame_index: Option<i64>,
    pub timestamp: Option<f64>,
}

/// The content columns of one sample.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SampleBody {
    /// `general`, `embodied` or `action`.
    pub category: String,
    /// Record id inside the source (vqa id, or `dataset:episode:frame`).
    pub id: String,
    /// `(role, text)` turns.
    pub conversation: Vec<(String, String)>,
    pub observations: Vec<Observation>,
    /// VLM token ids of the action (empty for VQA).
    pub action_ids: Vec<u32>,
    /// Tokens: exact with `[tokens.vlm]`, else estimated (FORMAT: ceil(chars / chars_per_token) + image_tokens
    /// per observation + action tokens).
    pub tokens: u64,
}

/// One `mixed_samples` row: its position in the stream and its sample.
#[derive(Debug, Clone, Copy)]
pub struct MixedRow<'a> {
    pub index: u64,
    pub step: u64,
    pub slot: u32,
    pub source: &'a str,
    pub source_row: u64,
    pub epoch: u64,
    pub body: &'a SampleBody,
}

fn strings<'a>(v: impl Iterator<Item = &'a str>) -> ArrayRef {
    Arc::new(StringArray::from_iter_values(v))
}

fn list(values: ArrayRef, lengths: impl Iterator<Item = usize>, item: Field) -> ArrayRef {
    Arc::new(ListArray::new(
        Arc::new(item),
        OffsetBuffer::from_lengths(lengths),
        values,
        None,
    ))
}

/// One record batch of rows in stream order (`plan_only`: the position
/// columns only).
pub fn mixed_batch(rows: &[MixedRow], plan_only: bool) -> RecordBatch {
    let schema = mixed_schema(plan_only);
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|s| s.index))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|s| s.step))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|s| s.slot))),
        strings(rows.iter().map(|s| s.source)),
        Arc::new(UInt64Array::from_iter_values(
            rows.iter().map(|s| s.source_row),
        )),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|s| s.epoch))),
    ];
    if !plan_only {
        cols.push(strings(rows.iter().map(|s| s.body.category.as_str())));
        cols.push(strings(rows.iter().map(|s| s.body.id.as_str())));
        let turns = rows.iter().flat_map(|s| s.body.conversation.iter());
        let roles = strings(turns.clone().map(|t| t.0.as_str()));
        let texts = strings(turns.map(|t| t.1.as_str()));
        let st = StructArray::new(turn_fields(), vec![roles, texts], None);
        cols.push(list(
            Arc::new(st),
            rows.iter().map(|s| s.body.conversation.len()),
            Field::new("item", DataType::Struct(turn_fields()), true),
        ));
        let obs: Vec<_> = rows
            .iter()
            .flat_map(|s| s.body.observations.iter())
            .collect();
        let st = StructArray::new(
            obs_fields(),
            vec![
                strings(obs.iter().map(|o| o.kind)),
                Arc::new(StringArray::from(
                    obs.iter().map(|o| o.camera.as_deref()).collect::<Vec<_>>(),
                )),
                strings(obs.iter().map(|o| o.path.as_str())),
                Arc::new(Int64Array::from(
                    obs.iter().map(|o| o.frame_index).collect::<Vec<_>>(),
                )),
                Arc::new(Float64Array::from(
                    obs.iter().map(|o| o.timestamp).collect::<Vec<_>>(),
                )),
            ],
            None,
        );
        cols.push(list(
            Arc::new(st),
            rows.iter().map(|s| s.body.observations.len()),
            Field::new("item", DataType::Struct(obs_fields()), true),
        ));
        let ids = UInt32Array::from_iter_values(
            rows.iter().flat_map(|s| s.body.action_ids.iter().copied()),
        );
        cols.push(list(
            Arc::new(ids),
            rows.iter().map(|s| s.body.action_ids.len()),
            Field::new("item", DataType::UInt32, false),
        ));
        cols.push(Arc::new(UInt64Array::from_iter_values(
            rows.iter().map(|s| s.body.tokens),
        )));
    }
    RecordBatch::try_new(schema, cols).expect("columns match the mixed_samples schema")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_text_is_the_documented_one() {
        let doc = "index:u64;step:u64;slot:u32;source:utf8;source_row:u64;epoch:u64;category:utf8;sample_id:utf8;conversation:list<item:struct<role:utf8,text:utf8>?>;observations:list<item:struct<kind:utf8,camera:utf8?,path:utf8,frame_index:i64?,timestamp:f64?>?>;action_ids:list<item:u32>;tokens:u64";
        assert_eq!(
            shards::schema_fingerprint(&mixed_schema(false)),
            format!("xxh3:{}", shards::xxh3_hex(doc.as_bytes()))
        );
        let plan = "index:u64;step:u64;slot:u32;source:utf8;source_row:u64;epoch:u64";
        assert_eq!(
            shards::schema_fingerprint(&mixed_schema(true)),
            format!("xxh3:{}", shards::xxh3_hex(plan.as_bytes()))
        );
    }
}
