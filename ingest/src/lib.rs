//! Ingest: robot datasets in, normalized action chunks out.
//!
//! The crate is laid out the way data moves through it:
//!
//! * [`formats`]: bytes to records — TFRecord framing, `tf.train.Example`,
//!   HDF5, Arrow columns of any physical type. No config, no jobs: a format
//!   reader knows files, not pipelines. ROS containers and message decoding
//!   are the `recordings` crate, for the same reason.
//! * [`sources`]: one module per `type =` of a `[[sources]]` entry, each with
//!   its own options and their validation; a [`Source`] lists episodes from
//!   metadata and reads them as validated episodes in raw units.
//! * [`transform`]: what is shared after reading — resampling of recordings,
//!   the statistics accumulators, chunking into unified slots, the
//!   per-episode quality measures.
//! * [`stages`]: the jobs — ingest (statistics, quantiles, chunks), VQA
//!   ingest and the embodied template VQA generator.
//! * [`export`]: a chunk dataset's episodes back out as a LeRobot v3.0
//!   dataset, read again from its sources.
//!
//! Everything after reading is shared, so a chunk means the same thing
//! whichever format it came from. What ingest writes follows the record
//! contracts of the `records` crate.

mod config;
mod error;
pub mod export;
pub mod formats;
mod once;
pub mod sources;
pub mod stages;
pub mod transform;
pub mod validate;

pub use config::{
    ActionSource, AgibotOptions, AlohaOptions, AlohaVariant, BagOptions, ChunkConfig, Clock,
    ColumnMap, FilterConfig, IngestConfig, KeySlots, MissingVideos, QualityConfig, QuatOrder,
    SlotMap, SourceConfig, SourceKind, TopicMap, UnitConfig,
};
/// The contracts of what ingest writes (`records`): the chunk schema and
/// `stats.json`.
pub use records::{chunk_schema, StatsFile};
pub use transform::chunking::{ChunkScratch, UnifiedEpisode};

pub use error::IngestError;
pub use sources::{
    open_source, Episode, EpisodeRef, ReadCounts, Segment, Source, SourceInfo, VideoStream,
};
pub use stages::embodied::{make_embodied_vqa, EmbodiedOptions, EmbodiedReport};
pub use stages::frames::{extract_frames, FramesJob, FramesOptions};
pub use stages::ingest::{compute_stats, ingest, IngestOutcome, IngestPlan};
pub use stages::reasoning::{make_reasoning, ReasoningOptions, ReasoningReport};
pub use stages::vqa::{
    ingest_vqa, OnBadRecord, VqaCategory, VqaConfig, VqaFileConfig, VqaFormat, VqaJob,
    MAX_BAD_RECORDS,
};
