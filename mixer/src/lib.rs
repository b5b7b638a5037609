//! The curriculum mixer: interleaves general VQA, embodied VQA and action-code
//! shards into the deterministic, resumable, rank-sharded stream a trainer
//! reads for each training stage. It sits at the end of the data flow
//! (ingest -> shards -> tokenize -> shards -> mixer) and reads only shard
//! datasets through their record contracts (`records`), so it never depends
//! on how the shards were made.
//!
//! The stream is a pure function of (config, position): exact per-batch
//! quotas ([`quota`]), a keyed O(1) permutation per source epoch ([`perm`])
//! and a fixed slot layout per batch make any step of any rank computable
//! without replay, which is what resuming a long training run and sharding
//! it over ranks and data-loader workers need. Writing the stream is a job
//! ([`write_stream`]) so it resumes and parallelizes like every other stage.

pub mod chat;
mod config;
mod error;
mod frames;
mod job;
mod pack;
pub mod quota;
mod source;
mod stream;
mod vocab;

pub use config::{
    ChatTemplate, FitRule, LabelRule, MixConfig, PackConfig, Rule, SourceDef, StageConfig,
    StageSource, TokenConfig, VlmConfig, WeightBy,
};
pub use error::MixError;
pub use frames::FrameSizes;
pub use job::{samples_batch, write_stream, MixJob, WriteOptions, MIX_JOB_DIR};
pub use pack::{write_packed, PackJob, IGNORE_INDEX, PACK_JOB_DIR};
pub use records::perm;
pub use source::{
    load_counted, load_source, render_actions, source_rule, store_counts, token_rule, ActionInfo,
    ImageTokens, LoadedSource, StoredCounts, VlmCounter, COUNTS_DIR, ROW_CACHE_BYTES,
};
pub use stream::{
    open_counter, Cursor, Mixer, Sample, Slot, SourcePlan, CURSOR_FORMAT, CURSOR_VERSION,
};
pub use vocab::{action_token, export_action_vocab, with_action_tokens, ActionVocab};
