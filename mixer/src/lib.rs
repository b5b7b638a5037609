//! The curriculum mixer: interleaves general VQA, embodied VQA and action-code
//! shards into the deterministic, resumable, rank-sharded stream a trainer
//! reads for each training stage. It sits at the end of the data flow
//! (ingest -> shards -> tokenize -> shards -> mixer) and reads only shard
//! datasets, so it never depends on how the shards were made.
//!
//! The stream implementation lands with the mixing stage; this crate exists
//! now so the workspace has its final shape and the CLI a stable home for
//! `pipeline mix`.
