//! The model behind `pipeline tokenize` and `pipeline decode`: a tokenizer
//! with a fixed code length whose folder the two jobs open, hash for
//! provenance and describe in the `action_codes` attrs.
//!
//! Why not any [`ActionTokenizer`]: the `action_codes` record stores L
//! u16 ids per chunk, so only fixed-length codes with at most 2^16 ids fit
//! (FACT, its VQ ablation and PCA+PQ); FAST's variable-length codes and
//! binning's H x S tokens are scored by `eval-tokenizer` instead.

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use crate::baselines::pq::{META_FILE, TENSOR_FILE};
use crate::baselines::Pq;
use crate::chunk_data::data_err;
use crate::{ActionTokenizer, ChunkBatch, DecodeOptions, Fact, TokenizeError};

/// A fixed-length tokenizer loaded from its folder.
pub enum CodeModel {
    /// FACT or VQ-MSE (one checkpoint format).
    Fact(Fact),
    Pq(Pq),
}

impl CodeModel {
    /// Opens `dir` by the files it holds (`config.json`: a FACT/VQ
    /// checkpoint; `pq.json`: PCA+PQ).
    pub fn open(dir: &Path) -> Result<CodeModel, TokenizeError> {
        if dir.join(META_FILE).is_file() {
            return Ok(CodeModel::Pq(Pq::load(dir)?));
        }
        if !dir.join("config.json").exists()
            && dir.join(crate::train_stage::CHECKPOINTS_DIR).is_dir()
        {
            return Err(data_err(
                dir,
                "no final model here (is training still running?); pass one of its checkpoints/step-* directories to use an intermediate checkpoint",
            ));
        }
        let fact = Fact::load(dir)?;
        if fact.config().bottleneck == crate::Bottleneck::None {
            return Err(data_err(
                dir,
                "this model has no quantizer (`bottleneck = \"none\"`, a diagnostic): it makes no codes",
            ));
        }
        Ok(CodeModel::Fact(fact))
    }

    pub fn tokenizer(&self) -> &dyn ActionTokenizer {
        match self {
            CodeModel::Fact(f) => f,
            CodeModel::Pq(p) => p,
        }
    }

    pub fn id(&self) -> String {
        self.tokenizer().id()
    }

    /// The config recorded in the job config and `attrs.tokenizer_config`.
    pub fn config_json(&self) -> Value {
        match self {
            CodeModel::Fact(f) => json!(f.config()),
            CodeModel::Pq(p) => json!(p.config()),
        }
    }

    pub fn code_len(&self) -> usize {
        match self {
            CodeModel::Fact(f) => f.config().code_len,
            CodeModel::Pq(p) => p.config().tokens,
        }
    }

    /// Bits an id needs.
    pub fn code_bits(&self) -> usize {
        match self {
            CodeModel::Fact(f) => f.config().code_bits,
            CodeModel::Pq(p) => (usize::BITS - (p.config().codebook - 1).leading_zeros()) as usize,
        }
    }

    pub fn vocab(&self) -> u64 {
        self.tokenizer().vocab_size() as u64
    }

    /// Chunk shape [H, S] the model works on.
    pub fn shape(&self) -> (usize, usize) {
        match self {
            CodeModel::Fact(f) => (f.config().horizon, f.config().slots),
            CodeModel::Pq(p) => p.shape(),
        }
    }

    /// The files that determine the codes, as (path, name in provenance).
    pub fn files(&self, dir: &Path) -> Vec<(PathBuf, String)> {
        let names: &[&str] = match self {
            CodeModel::Fact(_) => &["config.json", "model.safetensors"],
            CodeModel::Pq(_) => &[META_FILE, TENSOR_FILE],
        };
        names
            .iter()
            .map(|n| (dir.join(n), format!("model/{n}")))
            .collect()
    }

    pub fn encode(&self, chunks: &ChunkBatch) -> Result<Vec<Vec<u32>>, TokenizeError> {
        self.tokenizer().encode(chunks)
    }

    /// Decodes code rows `first..`; FACT's noise for row `r` is stream `r`
    /// of `opts` (PCA+PQ decodes deterministically and ignores it).
    pub fn decode_at(
        &self,
        codes: &[Vec<u32>],
        opts: Option<&DecodeOptions>,
        first: u64,
    ) -> Result<Vec<f32>, TokenizeError> {
        match (self, opts) {
            (CodeModel::Fact(f), Some(o)) => f.decode_at(codes, o, first),
            (CodeModel::Fact(f), None) => f.decode_at(codes, &f.default_decode_options(0), first),
            (CodeModel::Pq(p), _) => p.decode(codes, 0),
        }
    }
}
