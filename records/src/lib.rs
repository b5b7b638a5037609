//! The on-disk record contracts, and nothing else.
//!
//! Data flows one way (ingest -> shards -> tokenize -> shards -> mixer), and
//! every arrow is a shard dataset whose rows follow a record kind's schema
//! and whose manifest carries that kind's attrs (FORMAT.md). Those
//! contracts live here, between the `shards` container below and the
//! stages above, so a stage depends on what it reads and writes, not on the
//! stage that made it: the tokenizer needs the chunk schema and the
//! statistics, not the HDF5, SQLite and MCAP readers ingest is built from.
//!
//! Per record kind: its schema, a batch builder for writers, typed column
//! readers, and typed attrs whose [`KindAttrs::open`] checks kind, version
//! and schema fingerprint. Besides them: the slot table ([`slots`]), the
//! statistics file and its normalizer ([`stats`]), and the one typed column
//! getter ([`column`]).

pub mod chunks;
pub mod codes;
pub mod column;
mod dataset;
pub mod decoded;
mod error;
pub mod images;
pub mod mixed;
pub mod packed;
pub mod perm;
pub mod quality;
pub mod slots;
pub mod stats;
pub mod vqa;

pub use chunks::{
    chunk_schema, chunk_schema_with, ChunkAttrs, ChunkBatchBuilder, ChunkColumns, ChunkRow,
    VideoColumn, VideoFrame,
};
pub use codes::{code_schema, read_code_rows, CodeAttrs, CodeColumns, CodeRows};
pub use dataset::{DatasetRef, FileRef, KindAttrs, Opened};
pub use decoded::{decoded_schema, DecodedAttrs};
pub use error::{ColumnError, RecordError};
pub use images::{
    frame_key, images_batch, images_schema, split_frame_key, ImageRecord, ImagesAttrs,
};
pub use mixed::{mixed_batch, mixed_schema, MixAttrs, MixedRow, Observation, SampleBody};
pub use packed::{packed_batch, packed_schema, PackAttrs, PackedRow};
pub use quality::{EpisodeQuality, QualityFile, QUALITY_FILE};
pub use slots::SlotTable;
pub use stats::{Field, Normalizer, StatsFile, STATS_FILE};
pub use vqa::{vqa_schema, ImageRow, VqaAttrs, VqaBatchBuilder, VqaColumns, VqaRow};

/// Where the job folders of a dataset live, relative to the dataset.
pub const JOBS_DIR: &str = "_jobs";
