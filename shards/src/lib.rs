//! Shard datasets: the one on-disk container every stage reads and writes.
//!
//! A dataset is a directory holding `manifest.json` and bounded Parquet shard
//! files. Parquet because the trainer side (pyarrow, polars, PyTorch data
//! loaders) reads it without any code of ours; bounded shards because a job
//! over terabytes must be able to write, checksum, resume and hand out work in
//! pieces that fit a worker. The manifest is written last and atomically: a
//! dataset either has a manifest that describes complete, checksummed files or
//! it does not exist yet, so a crash can never leave a half-valid dataset.
//!
//! The layout is specified in FORMAT.md (format `vla-shards`, version 1).

pub mod crash;
mod error;
pub mod fsio;
pub mod lru;
mod manifest;
mod reader;
mod schema;
mod writer;

pub use error::ShardError;
pub use manifest::{
    check_shard_name, InputFile, Manifest, Provenance, RecordKind, ShardEntry, FORMAT_NAME,
    FORMAT_VERSION, MANIFEST_FILE,
};
pub use reader::{OpenOptions, ShardDataset, VerifyReport};
pub use schema::{canonical_schema, schema_fingerprint};
pub use writer::{ShardLimits, ShardWriter, WrittenShard};

/// xxh3-64 of a byte slice, in the fixed-width lowercase hex form used in
/// every manifest and marker.
pub fn xxh3_hex(bytes: &[u8]) -> String {
    format!("{:016x}", xxhash_rust::xxh3::xxh3_64(bytes))
}
