//! Uniform per-dimension binning (RT-2 / OpenVLA): the simplest action
//! tokenizer and the usual lower bar for compression.
//!
//! Chunks are already normalized to [-1, 1] by q01/q99, so the bins are
//! fixed rather than fitted: `bins` equal-width bins over [-1, 1], values
//! clipped into range, a token per (timestep, active dim) in time-major
//! order, decoded to the bin centre. The reconstruction error of an
//! in-range value is therefore at most half a bin width (1/bins); values
//! beyond the quantiles are clipped first. `fit` only records the
//! embodiment's active slots.

use std::path::Path;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{check_format, read_file, write_file, xxh3_hex, Layout};
use crate::{ActionTokenizer, ChunkBatch, TokenizeError};

pub(crate) const FILE: &str = "binning.json";
const FORMAT: &str = "binning-tokenizer";
const VERSION: u32 = 1;
/// Token ids are u32, but a vocabulary beyond this is not binning any more.
const MAX_BINS: usize = 1 << 16;

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct BinningFile {
    format: String,
    version: u32,
    bins: usize,
    layout: Layout,
}

/// A uniform binning tokenizer; see the module docs.
#[derive(Clone, Debug)]
pub struct Binning {
    bins: usize,
    layout: Layout,
    bytes: Vec<u8>,
    id: String,
}

impl Binning {
    /// Records the active slots of `train` (one embodiment); `bins` is the
    /// vocabulary (256 in RT-2 / OpenVLA).
    pub fn fit(bins: usize, train: &ChunkBatch) -> Result<Binning, TokenizeError> {
        if !(2..=MAX_BINS).contains(&bins) {
            return Err(TokenizeError::Config {
                field: "bins",
                reason: format!("must be in 2..={MAX_BINS}, got {bins}"),
            });
        }
        let layout = Layout::from_train(train)?;
        Ok(Binning::assemble(bins, layout))
    }

    fn assemble(bins: usize, layout: Layout) -> Binning {
        let file = BinningFile {
            format: FORMAT.into(),
            version: VERSION,
            bins,
            layout,
        };
        let mut bytes = serde_json::to_vec_pretty(&file).expect("plain struct serializes");
        bytes.push(b'\n');
        let id = format!("binning-b{bins}-{}", xxh3_hex(&[&bytes]));
        Binning {
            bins,
            layout: file.layout,
            bytes,
            id,
        }
    }

    /// Writes `binning.json` into `dir` (created if needed).
    pub fn save(&self, dir: &Path) -> Result<(), TokenizeError> {
        write_file(dir, FILE, &self.bytes)
    }

    pub fn load(dir: &Path) -> Result<Binning, TokenizeError> {
        let path = dir.join(FILE);
        let bad = |reason: String| TokenizeError::BadCheckpoint {
            path: path.clone(),
            reason,
        };
        let bytes = read_file(dir, FILE)?;
        let file: BinningFile = serde_json::from_slice(&bytes)
            .map_err(|e| bad(format!("not a binning tokenizer file: {e}")))?;
        check_format(&path, (&file.format, file.version), (FORMAT, VERSION))?;
        if !(2..=MAX_BINS).contains(&file.bins) {
            return Err(bad(format!("bins {} outside 2..={MAX_BINS}", file.bins)));
        }
        file.layout.validate(&path)?;
        Ok(Binning::assemble(file.bins, file.layout))
    }

    pub fn bins(&self) -> usize {
        self.bins
    }

    /// Unified-slot indices this tokenizer encodes, ascending.
    pub fn active_slots(&self) -> &[usize] {
        &self.layout.active_slots
    }

    fn bin(&self, x: f64) -> u32 {
        let b = ((x.clamp(-1.0, 1.0) + 1.0) * 0.5 * self.bins as f64).floor() as usize;
        b.min(self.bins - 1) as u32
    }

    fn centre(&self, token: u32) -> f64 {
        -1.0 + (token as f64 + 0.5) * 2.0 / self.bins as f64
    }
}

impl ActionTokenizer for Binning {
    fn id(&self) -> String {
        self.id.clone()
    }

    fn code_len(&self) -> Option<usize> {
        Some(self.layout.values())
    }

    fn vocab_size(&self) -> usize {
        self.bins
    }

    fn encode(&self, chunks: &ChunkBatch) -> Result<Vec<Vec<u32>>, TokenizeError> {
        self.layout.check(chunks)?;
        Ok((0..chunks.n)
            .into_par_iter()
            .map_init(Vec::new, |x, b| {
                self.layout.gather(chunks, b, x);
                x.iter().map(|&v| self.bin(v)).collect()
            })
            .collect())
    }

    fn decode(&self, codes: &[Vec<u32>], _seed: u64) -> Result<Vec<f32>, TokenizeError> {
        let want = self.layout.values();
        for (index, c) in codes.iter().enumerate() {
            if c.len() != want {
                return Err(TokenizeError::InvalidCode {
                    index,
                    reason: format!("{} tokens, expected {want}", c.len()),
                });
            }
            if let Some(&t) = c.iter().find(|&&t| t as usize >= self.bins) {
                return Err(TokenizeError::InvalidCode {
                    index,
                    reason: format!("token {t} outside the {} bins", self.bins),
                });
            }
        }
        let per = self.layout.horizon * self.layout.slots;
        let mut out = vec![0f32; codes.len() * per];
        out.par_chunks_mut(per).zip(codes.par_iter()).for_each_init(
            Vec::new,
            |values, (out, c)| {
                values.clear();
                values.extend(c.iter().map(|&t| self.centre(t)));
                self.layout.scatter(values, out);
            },
        );
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{OwnedChunks, SyntheticChunks};

    fn chunks(n: usize, seed: u64) -> OwnedChunks {
        let (h, s) = (30, 10);
        let g = SyntheticChunks::generate(n, h, s, seed, false);
        let mask: Vec<bool> = (0..s).map(|j| j % 3 != 2).collect();
        let mut actions = g.batch().actions.to_vec();
        // Some values beyond the quantile range, to exercise clipping.
        actions[0] = 1.7;
        actions[1] = -3.0;
        OwnedChunks {
            actions,
            slot_mask: (0..n).flat_map(|_| mask.clone()).collect(),
            valid: vec![true; n * h],
            embodiment: vec![0; n],
            n,
            horizon: h,
            slots: s,
        }
    }

    #[test]
    fn error_is_at_most_half_a_bin() {
        let data = chunks(64, 1);
        let bin = Binning::fit(256, &data.batch()).unwrap();
        assert_eq!(bin.code_len(), Some(30 * 7));
        let codes = bin.encode(&data.batch()).unwrap();
        assert!(codes.iter().flatten().all(|&t| t < 256));
        assert_eq!((codes[0][0], codes[0][1]), (255, 0), "clipped");
        let recon = bin.decode(&codes, 0).unwrap();
        let half = 1.0 / 256.0;
        let mut worst = 0f64;
        for (i, (&r, &x)) in recon.iter().zip(&data.actions).enumerate() {
            if (i % 10) % 3 == 2 {
                assert_eq!(r, 0.0, "inactive slot");
                continue;
            }
            let err = (r as f64 - (x as f64).clamp(-1.0, 1.0)).abs();
            assert!(err <= half + 1e-7, "value {i}: {x} -> {r}");
            worst = worst.max(err);
        }
        assert!(worst > 0.5 * half, "bound is tight: {worst}");
    }

    #[test]
    fn save_load_and_bad_codes() {
        let data = chunks(8, 2);
        let bin = Binning::fit(256, &data.batch()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        bin.save(dir.path()).unwrap();
        let again = Binning::fit(256, &data.batch()).unwrap();
        again.save(&dir.path().join("b")).unwrap();
        assert_eq!(
            std::fs::read(dir.path().join(FILE)).unwrap(),
            std::fs::read(dir.path().join("b").join(FILE)).unwrap()
        );
        let loaded = Binning::load(dir.path()).unwrap();
        assert_eq!(loaded.id(), bin.id());
        let mut codes = loaded.encode(&data.batch()).unwrap();
        assert_eq!(codes, bin.encode(&data.batch()).unwrap());
        codes[3][5] = 256;
        let err = bin.decode(&codes, 0).unwrap_err().to_string();
        assert!(err.contains("sequence 3") && err.contains("256"), "{err}");
        codes[3].pop();
        assert!(bin.decode(&codes, 0).is_err());
        assert!(Binning::fit(1, &data.batch()).is_err());
        std::fs::write(dir.path().join(FILE), b"{\"format\":1}").unwrap();
        assert!(Binning::load(dir.path()).is_err());
    }
}
