//! Action tokenizers for VLA training data.
//!
//! The VLA model consumes actions as discrete tokens, so every action chunk
//! (H timesteps x S unified slots, already normalised) has to be turned into
//! a short token sequence and back. [`ActionTokenizer`] is the one interface
//! the rest of the pipeline sees; FACT is one implementation, with FAST,
//! binning and the VQ-MSE ablation beside it.
//!
//! # FACT: flow-matching action tokenizer
//!
//! * **Encoder**: an MM-DiT over two streams, one token per timestep and L
//!   learned query tokens, with joint attention but separate per-stream
//!   weights. Reading the latent off dedicated query tokens (rather than
//!   pooling timesteps) is what gives a fixed L <= H regardless of content,
//!   and lets each token specialise on a part of the chunk.
//! * **Quantizer**: lookup-free bitwise (LFQ), `c = sign(e)`, token id = bit
//!   pattern. There is no codebook to collapse, and every id below 2^Dbits is
//!   a valid code (see [`quant`] for the bit order and the entropy loss).
//! * **Decoder**: a rectified-flow MM-DiT conditioned on the code. A
//!   deterministic regression decoder would average the modes of
//!   multi-modal chunks that share a code; a flow decoder samples one of them
//!   and, with z = 0, still gives a deterministic point estimate.
//!   Flow time enters by AdaLN-Zero so that each block starts as the identity.
//!
//! The implementation is written against candle's CPU backend, whose fused
//! ops do not record backward; see [`kernels`] for the fused replacements
//! (with hand-written backward passes) that make CPU training practical. The
//! private `model` module documents the token-major layout and the
//! architectural choices that remove work without removing capacity.
//!
//! # CPU threading
//!
//! candle runs matmuls on rayon and large elementwise ops on its own spinning
//! barrier pool; on a small or shared machine (2 vCPUs with other jobs
//! running) the two pools oversubscribe the cores and a training step got
//! ~3x slower than single-threaded. Binaries that train on such machines
//! should set `RAYON_NUM_THREADS=1` (which also sizes candle's pool) before
//! any candle call; the library does not touch the process environment.
//! The fused kernels are plain Rust compiled with this crate's profile: the
//! scripts and the suite use the release profile, and a plain `cargo build`
//! gets `[profile.dev.package.tokenize] opt-level = 3` from the workspace
//! manifest. The `pipeline` CLI sets `RAYON_NUM_THREADS=1`
//! for `tokenize` (units run in parallel instead) and, unless it is already
//! set or `--threads` is given, for `train-tokenizer`.
//!
//! # As a pipeline stage
//!
//! * [`chunk_data`]: an `action_chunks` dataset in memory for training and evaluation (verified open,
//!   H and S from the manifest, split by episode, a resumable sampler).
//! * [`train_stage`]: `pipeline train-tokenizer`: config file, training loop
//!   with validation in normalized and raw units, atomic step checkpoints,
//!   exact resume, `train_report.json`.
//! * [`codes`]: `pipeline tokenize`: the `tokenize.codes` job writing the
//!   `action_codes` record kind (`records::codes`).
//! * [`decode_raw`] / [`denormalize_chunks`]: codes back to robot units with
//!   the dataset's `stats.json` (unfilled slots are NaN).
//!
//! # Usage
//!
//! ```no_run
//! use tokenize::{ActionTokenizer, Fact, FactConfig, FactTrainer, SyntheticChunks, TrainConfig};
//!
//! let cfg = FactConfig::default();
//! let tc = TrainConfig::default();
//! let mut trainer = FactTrainer::new(cfg.clone(), tc.clone(), tc.seed)?;
//! // The caller samples batches; synthetic chunks stand in for robot data here.
//! let data = SyntheticChunks::generate(tc.batch_size, cfg.horizon, cfg.slots, 0, true);
//! while trainer.steps_done() < tc.steps as u64 {
//!     let loss = trainer.step(&data.batch())?;
//!     if trainer.maybe_checkpoint("ckpt")? {
//!         let val = trainer.validate(&data.batch())?;
//!         eprintln!("step {} loss {:.4} recon {:.4}", loss.step, loss.total, val.mse_mean);
//!     }
//! }
//! trainer.save_checkpoint("ckpt")?;
//! // Later, or in another process (resume with `FactTrainer::resume("ckpt")`):
//! let fact = Fact::load("ckpt")?;
//! let codes = fact.encode(&data.batch())?;
//! let recon = fact.decode(&codes, 0)?;
//! # let _ = recon;
//! # Ok::<(), tokenize::TokenizeError>(())
//! ```
//!
//! Determinism is a design requirement throughout: encoding uses no noise,
//! decoding noise comes from a host RNG seeded per call (per sample, so batch
//! splitting does not change results), weights are initialised from a seeded
//! host RNG, and the trainer's RNG state is part of every checkpoint so that
//! an interrupted run resumes bit-identically.

pub mod baselines;
mod checkpoint;
pub mod chunk_data;
pub mod code_model;
pub mod codes;
mod config;
pub mod decode_job;
pub mod evaluate;
mod fact;
pub mod fit;
pub mod kernels;
mod model;
pub mod quant;
pub mod report;
mod rng;
mod robot_units;
mod row_units;
mod synth;
mod train;
pub mod train_stage;
pub mod vq_mse;

use std::path::PathBuf;

pub use config::{
    Bottleneck, FactConfig, LossConfig, ModelKind, QueryInit, Schedule, Solver, TimeSampling,
    TrainConfig, UnfilledSlots,
};
pub use fact::{DecodeNoise, DecodeOptions, Fact};
pub use kernels::Kernels;
pub use rng::{Rng, RngState};
pub use synth::SyntheticChunks;
pub use train::{FactTrainer, LossParts, NamedValues, ValidationReport};
pub use vq_mse::VqMse;

pub use chunk_data::{BatchSampler, ChunkDataset, ChunkSet, OwnedChunks, Split};
pub use codes::{tokenize_codes, CodesConfig, CodesJob};
pub use decode_job::{decode_codes, DecodeJobConfig};
pub use fit::{fit_tokenizer, FitConfig, FitOutcome};
pub use robot_units::{decode_raw, decode_raw_default, denormalize_chunks};
pub use train_stage::{
    train_tokenizer, TrainOutcome, TrainReport, TrainRunConfig, TrainRunOptions, ValMetrics,
};

/// Errors of every tokenizer in this crate.
#[derive(Debug, thiserror::Error)]
pub enum TokenizeError {
    #[error("shape mismatch for {what}: expected {expected:?}, got {actual:?}")]
    ShapeMismatch {
        what: String,
        expected: Vec<usize>,
        actual: Vec<usize>,
    },
    #[error("invalid config field `{field}`: {reason}")]
    Config { field: &'static str, reason: String },
    #[error("invalid code sequence {index}: {reason}")]
    InvalidCode { index: usize, reason: String },
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// Arrow refused a column or batch this crate assembled (a bug here, not
    /// bad input): what was being built, and Arrow's reason.
    #[error("internal error building {what}: {source}")]
    Arrow {
        what: String,
        #[source]
        source: arrow_schema::ArrowError,
    },
    #[error("candle error: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("io error at {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("bad checkpoint {path}: {reason}")]
    BadCheckpoint { path: PathBuf, reason: String },
    /// A config field named by its full path (`model.code_len`, `train.lr`).
    #[error("invalid config field `{field}`: {reason}")]
    ConfigField { field: String, reason: String },
    /// A dataset that cannot be used as asked (wrong schema, missing attrs).
    #[error("{path}: {reason}")]
    Data { path: PathBuf, reason: String },
    #[error("the training run in {dir} was started with a different configuration; rerun with --force to discard its checkpoints. Changed: {changes}")]
    RunChanged { dir: PathBuf, changes: String },
    #[error(transparent)]
    Shards(#[from] shards::ShardError),
    #[error(transparent)]
    Job(#[from] jobs::JobError),
    /// A record file or dataset that breaks its contract (`records`).
    #[error(transparent)]
    Records(#[from] records::RecordError),
}

impl TokenizeError {
    /// `map_err` for an Arrow call assembling `what`.
    pub(crate) fn arrow(what: impl Into<String>) -> impl FnOnce(arrow_schema::ArrowError) -> Self {
        let what = what.into();
        move |source| TokenizeError::Arrow { what, source }
    }
}

pub use candle_core::Device;

/// `cpu`, `cuda` or `cuda:N` as a device; CUDA needs a build with the
/// `cuda` feature on a machine with CUDA.
pub fn device_by_name(name: &str) -> Result<Device, TokenizeError> {
    let bad =
        || TokenizeError::InvalidInput(format!("device must be cpu, cuda or cuda:N, got {name:?}"));
    let ordinal = match name {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => 0,
        _ => name
            .strip_prefix("cuda:")
            .and_then(|n| n.parse().ok())
            .ok_or_else(bad)?,
    };
    Device::new_cuda(ordinal).map_err(|e| {
        TokenizeError::InvalidInput(format!(
            "device {name}: {e} (CUDA needs `cargo build --release --features cuda` on a machine with CUDA)"
        ))
    })
}

/// Every action tokenizer (FACT, the VQ-MSE ablation, FAST, binning and
/// PCA+PQ) implements this.
pub trait ActionTokenizer {
    /// Stable identifier including a checksum of weights/config, e.g. `"fact-L8-D12-<xxh3hex>"`.
    fn id(&self) -> String;
    /// Tokens per chunk if fixed (FACT: Some(L)); None if variable.
    fn code_len(&self) -> Option<usize>;
    /// Vocabulary size (FACT: 2^Dbits).
    fn vocab_size(&self) -> usize;
    fn encode(&self, chunks: &ChunkBatch) -> Result<Vec<Vec<u32>>, TokenizeError>;
    /// Decode token sequences back to normalized chunks, flat [n, H, S]. `seed` makes sampling deterministic.
    fn decode(&self, codes: &[Vec<u32>], seed: u64) -> Result<Vec<f32>, TokenizeError>;
}

/// A batch of normalised action chunks, flat row-major.
///
/// `actions` is `[n, horizon, slots]`, `slot_mask` is `[n, slots]` (false =
/// padded/unused slot of this embodiment), `valid` is `[n, horizon]` (false =
/// padded tail step). Masked entries carry no loss and are zeroed before
/// encoding, so their values (even NaN) never matter.
#[derive(Clone, Copy, Debug)]
pub struct ChunkBatch<'a> {
    pub actions: &'a [f32],
    pub slot_mask: &'a [bool],
    pub valid: &'a [bool],
    pub n: usize,
    pub horizon: usize,
    pub slots: usize,
}

impl ChunkBatch<'_> {
    /// Checks buffer lengths against `n`/`horizon`/`slots`, the tokenizer's
    /// expected `horizon`/`slots`, and that every unmasked value is finite.
    pub fn check(&self, horizon: usize, slots: usize) -> Result<(), TokenizeError> {
        let mismatch = |what: &str, expected: Vec<usize>, actual: Vec<usize>| {
            Err(TokenizeError::ShapeMismatch {
                what: what.to_string(),
                expected,
                actual,
            })
        };
        if self.horizon != horizon || self.slots != slots {
            return mismatch(
                "chunk [horizon, slots]",
                vec![horizon, slots],
                vec![self.horizon, self.slots],
            );
        }
        let (n, h, s) = (self.n, self.horizon, self.slots);
        if self.actions.len() != n * h * s {
            return mismatch("actions [n*H*S]", vec![n * h * s], vec![self.actions.len()]);
        }
        if self.slot_mask.len() != n * s {
            return mismatch("slot_mask [n*S]", vec![n * s], vec![self.slot_mask.len()]);
        }
        if self.valid.len() != n * h {
            return mismatch("valid [n*H]", vec![n * h], vec![self.valid.len()]);
        }
        for b in 0..n {
            for t in 0..h {
                if !self.valid[b * h + t] {
                    continue;
                }
                for j in 0..s {
                    let v = self.actions[(b * h + t) * s + j];
                    if self.slot_mask[b * s + j] && !v.is_finite() {
                        return Err(TokenizeError::InvalidInput(format!(
                            "non-finite action {v} at chunk {b}, step {t}, slot {j}"
                        )));
                    }
                }
            }
        }
        Ok(())
    }
}
