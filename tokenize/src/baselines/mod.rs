//! Baseline action tokenizers the FACT results are compared against.
//!
//! * [`Fast`]: FAST (Pertsch et al. 2025), DCT + byte-level BPE, following
//!   the published `UniversalActionProcessor` step for step so that a fitted
//!   tokenizer produces the same integer coefficients and the same token ids
//!   as the reference on the same data (checked by `tests/fast_conformance.rs`
//!   against a numpy/scipy/`tokenizers` implementation). [`FastConfig::fast_plus`]
//!   is the FAST+ recipe (scale 10, vocab 2048).
//! * [`Binning`]: per-dimension uniform binning (RT-2 / OpenVLA), one token
//!   per timestep and action dimension.
//! * [`Pq`]: the classical transform code, PCA then product quantization,
//!   in FACT's own shape (L tokens from K-entry codebooks).
//! * [`GaussianReference`]: not a tokenizer; the Gaussian rate-distortion
//!   function of the training spectrum, the yardstick at each bit budget.
//!
//! # Active slots
//!
//! Chunks are stored in the unified 49-slot layout, but both baselines were
//! published as operating on a robot's own action dimensions: binning
//! emits a token per dimension and FAST's BPE would learn merges over the
//! always-zero padding slots, which inflates neither its quality nor its
//! token count honestly. A chunk dataset is one embodiment, so `fit` takes
//! the `slot_mask` of the first training chunk as the active-slot list,
//! requires every training chunk to share it, and `encode` rejects a chunk
//! whose mask differs (a tokenizer fitted on one embodiment says nothing
//! about another). Decoding writes zeros into the inactive slots.
//!
//! # Padded tail steps
//!
//! Steps with `valid = false` hold the last real action repeated (that is
//! how `ingest` pads the end of an episode). They are encoded as given, like
//! any other step: zeroing them would put a step discontinuity into the
//! chunk, which costs DCT coefficients (FAST) for no benefit, and the
//! reference tokenizes whole fixed-length chunks too. Their values must be
//! finite for that reason; `encode` names the chunk, step and slot of a
//! non-finite one.
//!
//! # Saved form
//!
//! `save` writes a directory (see `FORMAT.md`, "Baseline tokenizers"):
//! `fast.json` + `tokenizer.json` (the Hugging Face `tokenizers` format,
//! loadable by the Python library), `binning.json`, or `pq.json` +
//! `pq.safetensors`. The bytes depend only
//! on the fit data and config, never on the thread count, and `load`
//! verifies the checksum that ties the files together.

pub(crate) mod binning;
mod eigen;
pub(crate) mod fast;
pub(crate) mod pq;
mod rd;

pub use binning::Binning;
pub use fast::{Fast, FastConfig, FastDecode};
pub use pq::{Deal, Pq, PqConfig};
pub use rd::GaussianReference;

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{ChunkBatch, TokenizeError};

/// The action dims a baseline works on: which of the unified slots an
/// embodiment fills, and the chunk shape they came from.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct Layout {
    pub horizon: usize,
    pub slots: usize,
    /// Ascending indices of the active slots.
    pub active_slots: Vec<usize>,
}

impl Layout {
    /// The layout of a training batch: its shape and the slot mask all its
    /// chunks share.
    pub fn from_train(train: &ChunkBatch) -> Result<Layout, TokenizeError> {
        check_fit_shape(train)?;
        let active_slots: Vec<usize> = (0..train.slots).filter(|&j| train.slot_mask[j]).collect();
        if active_slots.is_empty() {
            return Err(TokenizeError::InvalidInput(
                "training chunk 0 has no active slot (slot_mask all false)".into(),
            ));
        }
        let layout = Layout {
            horizon: train.horizon,
            slots: train.slots,
            active_slots,
        };
        layout.check(train)?;
        Ok(layout)
    }

    /// The layout of a training batch of several embodiments: the union of
    /// its chunks' slot masks.
    pub fn union_of(train: &ChunkBatch) -> Result<Layout, TokenizeError> {
        check_fit_shape(train)?;
        let s = train.slots;
        let active_slots: Vec<usize> = (0..s)
            .filter(|&j| (0..train.n).any(|b| train.slot_mask[b * s + j]))
            .collect();
        if active_slots.is_empty() {
            return Err(TokenizeError::InvalidInput(
                "no training chunk fills any slot (slot_mask all false)".into(),
            ));
        }
        Ok(Layout {
            horizon: train.horizon,
            slots: s,
            active_slots,
        })
    }

    pub fn active(&self) -> usize {
        self.active_slots.len()
    }

    /// Values per chunk on the active slots.
    pub fn values(&self) -> usize {
        self.horizon * self.active()
    }

    /// Shape, slot mask and finiteness of every active value (padded tail
    /// steps included, since they are encoded too): every chunk must have
    /// exactly the fitted mask.
    pub fn check(&self, chunks: &ChunkBatch) -> Result<(), TokenizeError> {
        self.check_masks(chunks, true)
    }

    /// As [`Layout::check`], for a layout over several embodiments
    /// ([`Layout::union_of`]): a chunk may fill any subset of the slots, and
    /// only the slots it fills must be finite.
    pub fn check_within(&self, chunks: &ChunkBatch) -> Result<(), TokenizeError> {
        self.check_masks(chunks, false)
    }

    fn check_masks(&self, chunks: &ChunkBatch, exact: bool) -> Result<(), TokenizeError> {
        chunks.check(self.horizon, self.slots)?;
        let (h, s) = (self.horizon, self.slots);
        for b in 0..chunks.n {
            let mask = &chunks.slot_mask[b * s..(b + 1) * s];
            let mut active = self.active_slots.iter().peekable();
            for (j, &m) in mask.iter().enumerate() {
                let fitted = active.next_if_eq(&&j).is_some();
                if exact && m != fitted {
                    return Err(TokenizeError::InvalidInput(format!(
                        "chunk {b}: slot_mask differs from the fitted embodiment at slot {j} \
                         (fitted active slots {:?}); a baseline tokenizer covers one embodiment",
                        self.active_slots
                    )));
                }
                if m && !fitted {
                    return Err(TokenizeError::InvalidInput(format!(
                        "chunk {b} fills slot {j}, which no training chunk filled (fitted slots {:?})",
                        self.active_slots
                    )));
                }
            }
            for t in 0..h {
                for &j in self.active_slots.iter().filter(|&&j| mask[j]) {
                    let v = chunks.actions[(b * h + t) * s + j];
                    if !v.is_finite() {
                        return Err(TokenizeError::InvalidInput(format!(
                            "non-finite action {v} at chunk {b}, step {t}, slot {j}"
                        )));
                    }
                }
            }
        }
        Ok(())
    }

    /// Chunk `b`'s active values as f64, [H, S_active] row-major; an active
    /// slot the chunk does not fill (only under [`Layout::union_of`]) is 0.
    pub fn gather(&self, chunks: &ChunkBatch, b: usize, out: &mut Vec<f64>) {
        let (h, s) = (self.horizon, self.slots);
        let mask = &chunks.slot_mask[b * s..(b + 1) * s];
        out.clear();
        for t in 0..h {
            let row = &chunks.actions[(b * h + t) * s..(b * h + t + 1) * s];
            out.extend(
                self.active_slots
                    .iter()
                    .map(|&j| if mask[j] { row[j] as f64 } else { 0.0 }),
            );
        }
    }

    /// Writes [H, S_active] values into a full [H, S] chunk (zeros elsewhere).
    pub fn scatter(&self, values: &[f64], out: &mut [f32]) {
        let (a, s) = (self.active(), self.slots);
        out.iter_mut().for_each(|v| *v = 0.0);
        for (t, row) in values.chunks_exact(a).enumerate() {
            for (&j, &v) in self.active_slots.iter().zip(row) {
                out[t * s + j] = v as f32;
            }
        }
    }

    /// Consistency of a loaded layout.
    pub fn validate(&self, path: &Path) -> Result<(), TokenizeError> {
        let bad = |reason: String| TokenizeError::BadCheckpoint {
            path: path.to_path_buf(),
            reason,
        };
        if self.horizon == 0 || self.slots == 0 {
            return Err(bad(format!(
                "chunk shape [{}, {}] is empty",
                self.horizon, self.slots
            )));
        }
        if self.active_slots.is_empty() {
            return Err(bad("no active slot".into()));
        }
        if !self.active_slots.windows(2).all(|w| w[0] < w[1])
            || self.active_slots[self.active() - 1] >= self.slots
        {
            return Err(bad(format!(
                "active_slots {:?} not ascending below {}",
                self.active_slots, self.slots
            )));
        }
        Ok(())
    }
}

/// A batch a tokenizer can be fitted on: chunks, of a non-empty shape, with
/// finite values.
fn check_fit_shape(train: &ChunkBatch) -> Result<(), TokenizeError> {
    if train.n == 0 {
        return Err(TokenizeError::InvalidInput(
            "cannot fit a tokenizer on an empty batch".into(),
        ));
    }
    if train.horizon == 0 || train.slots == 0 {
        return Err(TokenizeError::InvalidInput(format!(
            "cannot fit a tokenizer on chunks of shape [{}, {}]",
            train.horizon, train.slots
        )));
    }
    train.check(train.horizon, train.slots)
}

/// A saved tokenizer file's `format` and `version` against the ones this
/// build reads; the error names the file.
pub(crate) fn check_format(
    path: &Path,
    got: (&str, u32),
    want: (&str, u32),
) -> Result<(), TokenizeError> {
    if got == want {
        return Ok(());
    }
    Err(TokenizeError::BadCheckpoint {
        path: path.to_path_buf(),
        reason: format!(
            "format {:?} version {}, expected {:?} version {}",
            got.0, got.1, want.0, want.1
        ),
    })
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TokenizeError + '_ {
    move |source| TokenizeError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `bytes` to `dir/name` through a fsynced temporary file and a
/// rename, so a reader never sees half a file.
pub(crate) fn write_file(dir: &Path, name: &str, bytes: &[u8]) -> Result<(), TokenizeError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let path = dir.join(name);
    let tmp = dir.join(format!(".{name}.tmp"));
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(bytes).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
    }
    std::fs::rename(&tmp, &path).map_err(io_err(&path))
}

pub(crate) fn read_file(dir: &Path, name: &str) -> Result<Vec<u8>, TokenizeError> {
    let path = dir.join(name);
    std::fs::read(&path).map_err(io_err(&path))
}

/// The xxh3-64 of `bytes` as 16 hex digits.
pub(crate) fn xxh3_hex(parts: &[&[u8]]) -> String {
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    for p in parts {
        h.update(&(p.len() as u64).to_le_bytes());
        h.update(p);
    }
    format!("{:016x}", h.digest())
}
