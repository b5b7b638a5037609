//! Record kind `action_chunks` (FORMAT.md): H consecutive actions starting
//! at one frame of one episode, normalized and scattered into the unified
//! slots, with the masks saying which slots are real and which steps are
//! padding past the episode end.

use std::mem::take;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{
    Float64Builder, Int64Builder, ListBuilder, StringBuilder, StructBuilder,
};
use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use shards::RecordKind;

use crate::column::{column, fixed_items, StructList};
use crate::dataset::{FileRef, KindAttrs};
use crate::slots::SlotTable;
use crate::{ColumnError, RecordError};

pub(crate) fn fixed(item: DataType, n: usize) -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new("item", item, false)), n as i32)
}

fn video_fields() -> Fields {
    Fields::from(vec![
        Field::new("camera", DataType::Utf8, false),
        Field::new("path", DataType::Utf8, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new("timestamp", DataType::Float64, false),
    ])
}

/// The `video` column: per camera the file, frame index and time of the
/// chunk's first frame. Shared by every record kind that carries frames.
pub fn video_field() -> Field {
    Field::new(
        "video",
        DataType::List(Arc::new(Field::new(
            "item",
            DataType::Struct(video_fields()),
            true,
        ))),
        false,
    )
}

/// The chunk record schema for horizon `h` and slot table v1 (S = 49).
pub fn chunk_schema(h: usize) -> SchemaRef {
    chunk_schema_with(h, SlotTable::V1)
}

/// The chunk record schema for horizon `h` and a slot table (S = its size).
pub fn chunk_schema_with(h: usize, table: SlotTable) -> SchemaRef {
    let s = table.len();
    Arc::new(Schema::new(vec![
        Field::new("dataset", DataType::Utf8, false),
        Field::new("episode_index", DataType::Int64, false),
        Field::new("embodiment", DataType::Utf8, false),
        Field::new("start_frame", DataType::Int64, false),
        Field::new("timestamp", DataType::Float64, false),
        Field::new("fps", DataType::Float32, false),
        Field::new("actions", fixed(DataType::Float32, h * s), false),
        Field::new("action_valid", fixed(DataType::Boolean, h), false),
        Field::new("action_mask", fixed(DataType::Boolean, s), false),
        Field::new("state", fixed(DataType::Float32, s), false),
        Field::new("state_mask", fixed(DataType::Boolean, s), false),
        Field::new("instruction", DataType::Utf8, false),
        Field::new("subtask", DataType::Utf8, true),
        Field::new("skill", DataType::Utf8, true),
        video_field(),
    ]))
}

/// `attrs` of an `action_chunks` manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChunkAttrs {
    pub horizon: usize,
    pub slots: usize,
    /// `"v1"` / `"v2"`; datasets from before table v2 may lack it (then v1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slot_table: Option<String>,
    #[serde(default)]
    pub stride: usize,
    #[serde(default)]
    pub slot_names: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stats: Option<FileRef>,
    /// The per-episode quality record (`quality.json`), when the ingest
    /// config asked for it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quality: Option<FileRef>,
    /// One description per source (FORMAT.md lists the keys).
    #[serde(default)]
    pub sources: Vec<Value>,
    #[serde(default)]
    pub episodes: u64,
    #[serde(default)]
    pub frames: u64,
    /// Episodes the ingest config's `[filter]` left out, each
    /// `{source, episode, frames, reason}` (absent when none were).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub dropped_episodes: Vec<Value>,
    #[serde(default)]
    pub failed_units: Value,
}

impl ChunkAttrs {
    /// The slot table of the dataset: the one with `slots` slots, which must
    /// be the one `slot_table` names.
    pub fn table(&self, manifest: &Path) -> Result<SlotTable, RecordError> {
        let tag = self.slot_table.as_deref();
        SlotTable::from_len(self.slots)
            .filter(|t| tag.is_none_or(|tag| tag == t.tag()))
            .ok_or_else(|| {
                RecordError::invalid(
                    manifest,
                    format!(
                        "attrs.slots is {} (slot_table {tag:?}), this build knows slot tables \
                         v1 (49 slots) and v2 (85 slots)",
                        self.slots
                    ),
                )
            })
    }
}

impl KindAttrs for ChunkAttrs {
    const KIND: RecordKind = RecordKind::ActionChunks;
    fn schema(&self, manifest: &Path) -> Result<SchemaRef, RecordError> {
        Ok(chunk_schema_with(self.horizon, self.table(manifest)?))
    }
    fn schema_args(&self) -> String {
        format!("horizon {}", self.horizon)
    }
}

/// A camera frame a record points at.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoFrame<'a> {
    pub camera: &'a str,
    /// Relative to the source root.
    pub path: &'a str,
    pub frame_index: i64,
    pub timestamp: f64,
}

/// One chunk record, borrowed from whoever assembled it.
#[derive(Debug, Clone)]
pub struct ChunkRow<'a> {
    pub dataset: &'a str,
    pub episode_index: i64,
    pub embodiment: &'a str,
    pub start_frame: i64,
    pub timestamp: f64,
    pub fps: f32,
    /// H x S, row-major.
    pub actions: &'a [f32],
    /// H
    pub action_valid: &'a [bool],
    /// S
    pub action_mask: &'a [bool],
    /// S
    pub state: &'a [f32],
    /// S
    pub state_mask: &'a [bool],
    pub instruction: &'a str,
    pub subtask: Option<&'a str>,
    pub skill: Option<&'a str>,
    pub video: &'a [VideoFrame<'a>],
}

/// Builds record batches of chunks.
pub struct ChunkBatchBuilder {
    h: usize,
    s: usize,
    schema: SchemaRef,
    dataset: Vec<String>,
    episode: Vec<i64>,
    embodiment: Vec<String>,
    start: Vec<i64>,
    ts: Vec<f64>,
    fps: Vec<f32>,
    actions: Vec<f32>,
    valid: Vec<bool>,
    amask: Vec<bool>,
    state: Vec<f32>,
    smask: Vec<bool>,
    instruction: Vec<String>,
    subtask: Vec<Option<String>>,
    skill: Vec<Option<String>>,
    video: ListBuilder<StructBuilder>,
}

impl ChunkBatchBuilder {
    /// A builder for slot table v1.
    pub fn new(h: usize) -> Self {
        Self::with_table(h, SlotTable::V1)
    }

    pub fn with_table(h: usize, table: SlotTable) -> Self {
        ChunkBatchBuilder {
            h,
            s: table.len(),
            schema: chunk_schema_with(h, table),
            dataset: Vec::new(),
            episode: Vec::new(),
            embodiment: Vec::new(),
            start: Vec::new(),
            ts: Vec::new(),
            fps: Vec::new(),
            actions: Vec::new(),
            valid: Vec::new(),
            amask: Vec::new(),
            state: Vec::new(),
            smask: Vec::new(),
            instruction: Vec::new(),
            subtask: Vec::new(),
            skill: Vec::new(),
            video: Self::video_builder(),
        }
    }

    fn video_builder() -> ListBuilder<StructBuilder> {
        let fields = video_fields();
        let sb = StructBuilder::new(
            fields.clone(),
            vec![
                Box::new(StringBuilder::new()),
                Box::new(StringBuilder::new()),
                Box::new(Int64Builder::new()),
                Box::new(Float64Builder::new()),
            ],
        );
        ListBuilder::new(sb).with_field(Arc::new(Field::new(
            "item",
            DataType::Struct(fields),
            true,
        )))
    }

    pub fn len(&self) -> usize {
        self.start.len()
    }
    pub fn is_empty(&self) -> bool {
        self.start.is_empty()
    }

    /// Append one chunk. Panics when a vector does not have the builder's
    /// H / S (a caller bug, not bad data).
    pub fn push(&mut self, r: &ChunkRow) {
        let (h, s) = (self.h, self.s);
        assert!(
            r.actions.len() == h * s
                && r.action_valid.len() == h
                && r.action_mask.len() == s
                && r.state.len() == s
                && r.state_mask.len() == s,
            "chunk row vectors match the builder's H = {h}, S = {s}"
        );
        self.dataset.push(r.dataset.to_string());
        self.episode.push(r.episode_index);
        self.embodiment.push(r.embodiment.to_string());
        self.start.push(r.start_frame);
        self.ts.push(r.timestamp);
        self.fps.push(r.fps);
        self.actions.extend_from_slice(r.actions);
        self.valid.extend_from_slice(r.action_valid);
        self.amask.extend_from_slice(r.action_mask);
        self.state.extend_from_slice(r.state);
        self.smask.extend_from_slice(r.state_mask);
        self.instruction.push(r.instruction.to_string());
        self.subtask.push(r.subtask.map(str::to_string));
        self.skill.push(r.skill.map(str::to_string));
        for v in r.video {
            let sb = self.video.values();
            sb.field_builder::<StringBuilder>(0)
                .expect("camera")
                .append_value(v.camera);
            sb.field_builder::<StringBuilder>(1)
                .expect("path")
                .append_value(v.path);
            sb.field_builder::<Int64Builder>(2)
                .expect("frame_index")
                .append_value(v.frame_index);
            sb.field_builder::<Float64Builder>(3)
                .expect("timestamp")
                .append_value(v.timestamp);
            sb.append(true);
        }
        self.video.append(true);
    }

    fn fixed_f32(values: Vec<f32>, n: usize) -> ArrayRef {
        let field = Arc::new(Field::new("item", DataType::Float32, false));
        Arc::new(
            FixedSizeListArray::try_new(
                field,
                n as i32,
                Arc::new(Float32Array::from(values)),
                None,
            )
            .expect("lengths are multiples of n"),
        )
    }

    fn fixed_bool(values: Vec<bool>, n: usize) -> ArrayRef {
        let field = Arc::new(Field::new("item", DataType::Boolean, false));
        Arc::new(
            FixedSizeListArray::try_new(
                field,
                n as i32,
                Arc::new(BooleanArray::from(values)),
                None,
            )
            .expect("lengths are multiples of n"),
        )
    }

    /// Take everything pushed so far as one batch.
    pub fn finish(&mut self) -> RecordBatch {
        let h = self.h;
        let s = self.s;
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(take(&mut self.dataset))),
            Arc::new(Int64Array::from(take(&mut self.episode))),
            Arc::new(StringArray::from(take(&mut self.embodiment))),
            Arc::new(Int64Array::from(take(&mut self.start))),
            Arc::new(Float64Array::from(take(&mut self.ts))),
            Arc::new(Float32Array::from(take(&mut self.fps))),
            Self::fixed_f32(take(&mut self.actions), h * s),
            Self::fixed_bool(take(&mut self.valid), h),
            Self::fixed_bool(take(&mut self.amask), s),
            Self::fixed_f32(take(&mut self.state), s),
            Self::fixed_bool(take(&mut self.smask), s),
            Arc::new(StringArray::from(take(&mut self.instruction))),
            Arc::new(StringArray::from(take(&mut self.subtask))),
            Arc::new(StringArray::from(take(&mut self.skill))),
            Arc::new(self.video.finish()),
        ];
        RecordBatch::try_new(self.schema.clone(), cols).expect("columns match the chunk schema")
    }
}

/// The `video` column of a batch, read per row.
pub struct VideoColumn<'a> {
    list: StructList<'a>,
    camera: &'a StringArray,
    path: &'a StringArray,
    frame_index: &'a Int64Array,
    timestamp: &'a Float64Array,
}

impl<'a> VideoColumn<'a> {
    pub fn new(batch: &'a RecordBatch) -> Result<Self, ColumnError> {
        let list = StructList::new(batch, "video")?;
        Ok(VideoColumn {
            camera: list.field("camera")?,
            path: list.field("path")?,
            frame_index: list.field("frame_index")?,
            timestamp: list.field("timestamp")?,
            list,
        })
    }

    /// The frames of row `row`, in camera order.
    pub fn row(&self, row: usize) -> impl Iterator<Item = VideoFrame<'a>> + '_ {
        self.list.range(row).map(|k| VideoFrame {
            camera: self.camera.value(k),
            path: self.path.value(k),
            frame_index: self.frame_index.value(k),
            timestamp: self.timestamp.value(k),
        })
    }
}

/// Typed views of the columns of one chunk batch. `actions` etc. are the
/// flat items of the fixed-size lists (row r's actions are
/// `actions[r * H * S..(r + 1) * H * S]`).
pub struct ChunkColumns<'a> {
    pub dataset: &'a StringArray,
    pub episode_index: &'a Int64Array,
    pub embodiment: &'a StringArray,
    pub start_frame: &'a Int64Array,
    pub actions: &'a [f32],
    pub action_valid: &'a BooleanArray,
    pub action_mask: &'a BooleanArray,
    pub state: &'a [f32],
    pub state_mask: &'a BooleanArray,
    pub instruction: &'a StringArray,
    pub subtask: &'a StringArray,
    pub video: VideoColumn<'a>,
}

impl<'a> ChunkColumns<'a> {
    /// The columns of a chunk batch with horizon `h` and `s` slots.
    pub fn new(batch: &'a RecordBatch, h: usize, s: usize) -> Result<Self, ColumnError> {
        let (actions, _) = fixed_items::<Float32Array>(batch, "actions", Some(h * s))?;
        Ok(ChunkColumns {
            dataset: column(batch, "dataset")?,
            episode_index: column(batch, "episode_index")?,
            embodiment: column(batch, "embodiment")?,
            start_frame: column(batch, "start_frame")?,
            actions: actions.values(),
            action_valid: fixed_items(batch, "action_valid", Some(h))?.0,
            action_mask: fixed_items(batch, "action_mask", Some(s))?.0,
            state: fixed_items::<Float32Array>(batch, "state", Some(s))?
                .0
                .values(),
            state_mask: fixed_items(batch, "state_mask", Some(s))?.0,
            instruction: column(batch, "instruction")?,
            subtask: column(batch, "subtask")?,
            video: VideoColumn::new(batch)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_text_is_the_documented_one() {
        // FORMAT.md, record kind action_chunks, H = 2, slot table v1.
        let doc = "dataset:utf8;episode_index:i64;embodiment:utf8;start_frame:i64;timestamp:f64;fps:f32;actions:fixed_list[98]<item:f32>;action_valid:fixed_list[2]<item:bool>;action_mask:fixed_list[49]<item:bool>;state:fixed_list[49]<item:f32>;state_mask:fixed_list[49]<item:bool>;instruction:utf8;subtask:utf8?;skill:utf8?;video:list<item:struct<camera:utf8,path:utf8,frame_index:i64,timestamp:f64>?>";
        assert_eq!(
            shards::schema_fingerprint(&chunk_schema(2)),
            format!("xxh3:{}", shards::xxh3_hex(doc.as_bytes()))
        );
    }

    #[test]
    fn built_rows_read_back_through_the_columns() {
        let (h, s) = (2, SlotTable::V1.len());
        let actions: Vec<f32> = (0..h * s).map(|i| i as f32).collect();
        let mask: Vec<bool> = (0..s).map(|i| i < 3).collect();
        let video = [VideoFrame {
            camera: "cam",
            path: "v.mp4",
            frame_index: 7,
            timestamp: 0.25,
        }];
        let mut b = ChunkBatchBuilder::new(h);
        let row = ChunkRow {
            dataset: "d",
            episode_index: 4,
            embodiment: "e",
            start_frame: 7,
            timestamp: 0.25,
            fps: 30.0,
            actions: &actions,
            action_valid: &[true, false],
            action_mask: &mask,
            state: &vec![0.0; s],
            state_mask: &vec![false; s],
            instruction: "pick",
            subtask: Some("reach"),
            skill: None,
            video: &video,
        };
        b.push(&row);
        let batch = b.finish();
        let c = ChunkColumns::new(&batch, h, s).unwrap();
        assert_eq!(c.actions, &actions[..]);
        assert_eq!((c.episode_index.value(0), c.start_frame.value(0)), (4, 7));
        assert!(c.action_valid.value(0) && !c.action_valid.value(1));
        assert_eq!(c.video.row(0).collect::<Vec<_>>(), video);
        assert!(matches!(
            ChunkColumns::new(&batch, h + 1, s),
            Err(ColumnError::Width { .. })
        ));
    }
}
