//! Record kind `packed_sequences` (FORMAT.md, `attrs.pack_format` = 1): a
//! stage's samples as token ids, packed into sequences of at most
//! `max_len` tokens, ready for a varlen-attention trainer.
//!
//! One row is one packed sequence of one rank at one step, so a rank reads
//! its rows by `rank` and resumes at a step like the stream it came from.
//! `seq_lens` marks the sample boundaries (position ids restart at each);
//! `labels` are aligned with `input_ids` (the model shifts), with
//! `ignore_index` where no loss falls.

use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, Int32Array, ListArray, RecordBatch, UInt32Array, UInt64Array};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use shards::RecordKind;

use crate::dataset::KindAttrs;
use crate::RecordError;

/// Version of the `packed_sequences` layout (manifest `attrs.pack_format`).
pub const PACK_FORMAT_VERSION: u32 = 1;

fn list_of(dt: DataType) -> DataType {
    DataType::List(Arc::new(Field::new("item", dt, false)))
}

/// The `packed_sequences` schema.
pub fn packed_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("step", DataType::UInt64, false),
        Field::new("rank", DataType::UInt32, false),
        Field::new("pack", DataType::UInt32, false),
        Field::new("tokens", DataType::UInt32, false),
        Field::new("input_ids", list_of(DataType::UInt32), false),
        Field::new("labels", list_of(DataType::Int32), false),
        Field::new("position_ids", list_of(DataType::UInt32), false),
        Field::new("seq_lens", list_of(DataType::UInt32), false),
        Field::new("sample_index", list_of(DataType::UInt64), false),
    ]))
}

/// `attrs` of a `packed_sequences` manifest (FORMAT.md lists every field).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PackAttrs {
    pub pack_format: u32,
    pub stage: u32,
    pub stream_hash: String,
    pub global_batch: u64,
    /// `{mode: "samples", samples_per_step}` (the stream's steps) or
    /// `{mode: "tokens", tokens_per_step}` (token-budget steps).
    pub batching: Value,
    /// Output steps.
    pub steps: u64,
    pub world_size: u64,
    pub max_len: u64,
    pub labels: String,
    /// The `\n` after each assistant `<|im_end|>` carries loss too (Qwen's
    /// fine-tuning convention; `pack.label_newline`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub label_newline: bool,
    pub ignore_index: i32,
    pub tokenizer_xxh3: String,
    /// Ids run 0..vocab_size (base vocabulary, then the action tokens): the
    /// embedding rows the trained model needs.
    #[serde(default)]
    pub vocab_size: u64,
    pub packs: u64,
    pub samples: u64,
    pub tokens: u64,
    /// 1 - tokens / (packs * max_len): the share a padded batch wastes.
    pub padding_fraction: f64,
    #[serde(default)]
    pub failed_units: Value,
}

impl KindAttrs for PackAttrs {
    const KIND: RecordKind = RecordKind::PackedSequences;
    fn schema(&self, manifest: &Path) -> Result<SchemaRef, RecordError> {
        if self.pack_format != PACK_FORMAT_VERSION {
            return Err(RecordError::invalid(
                manifest,
                format!(
                    "attrs.pack_format is {}, this build reads {PACK_FORMAT_VERSION}",
                    self.pack_format
                ),
            ));
        }
        Ok(packed_schema())
    }
    fn schema_args(&self) -> String {
        "its only layout".into()
    }
}

/// One packed sequence.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PackedRow {
    pub step: u64,
    pub rank: u32,
    pub pack: u32,
    pub input_ids: Vec<u32>,
    pub labels: Vec<i32>,
    pub position_ids: Vec<u32>,
    pub seq_lens: Vec<u32>,
    pub sample_index: Vec<u64>,
}

fn list<T: Clone>(
    rows: &[PackedRow],
    get: impl Fn(&PackedRow) -> &[T],
    build: impl Fn(Vec<T>) -> ArrayRef,
    dt: DataType,
) -> ArrayRef {
    let values: Vec<T> = rows.iter().flat_map(|r| get(r).to_vec()).collect();
    Arc::new(ListArray::new(
        Arc::new(Field::new("item", dt, false)),
        OffsetBuffer::from_lengths(rows.iter().map(|r| get(r).len())),
        build(values),
        None,
    ))
}

/// One record batch of packed sequences.
pub fn packed_batch(rows: &[PackedRow]) -> RecordBatch {
    let u32s = |v: Vec<u32>| -> ArrayRef { Arc::new(UInt32Array::from(v)) };
    let cols: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.step))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.rank))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.pack))),
        Arc::new(UInt32Array::from_iter_values(
            rows.iter().map(|r| r.input_ids.len() as u32),
        )),
        list(rows, |r| &r.input_ids, u32s, DataType::UInt32),
        list(
            rows,
            |r| &r.labels,
            |v| Arc::new(Int32Array::from(v)),
            DataType::Int32,
        ),
        list(rows, |r| &r.position_ids, u32s, DataType::UInt32),
        list(rows, |r| &r.seq_lens, u32s, DataType::UInt32),
        list(
            rows,
            |r| &r.sample_index,
            |v| Arc::new(UInt64Array::from(v)),
            DataType::UInt64,
        ),
    ];
    RecordBatch::try_new(packed_schema(), cols).expect("columns match the packed_sequences schema")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn format_md_states_the_schema_this_build_writes() {
        let doc =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../FORMAT.md")).unwrap();
        let canon = shards::canonical_schema(&packed_schema());
        assert!(
            doc.contains(&format!("`{canon}`")),
            "FORMAT.md lacks {canon}"
        );
    }

    #[test]
    fn batches_keep_each_rows_lists_apart() {
        let rows = vec![
            PackedRow {
                step: 3,
                rank: 1,
                pack: 0,
                input_ids: vec![5, 6, 7],
                labels: vec![-100, 6, 7],
                position_ids: vec![0, 0, 1],
                seq_lens: vec![1, 2],
                sample_index: vec![40, 41],
            },
            PackedRow {
                step: 3,
                rank: 1,
                pack: 1,
                input_ids: vec![9],
                labels: vec![9],
                position_ids: vec![0],
                seq_lens: vec![1],
                sample_index: vec![42],
            },
        ];
        let b = packed_batch(&rows);
        assert_eq!(b.num_rows(), 2);
        let ids = b.column(4).as_any().downcast_ref::<ListArray>().unwrap();
        assert_eq!(ids.value_offsets(), &[0, 3, 4]);
        let tokens = b.column(3).as_any().downcast_ref::<UInt32Array>().unwrap();
        assert_eq!(tokens.values(), &[3, 1]);
    }
}
