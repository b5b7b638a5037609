//! Scoring one tokenizer on the validation chunks.
//!
//! Every number is a pure function of the tokenizer, the chunks and the
//! seed, computed sequentially in chunk order, so report.json does not
//! depend on how many tokenizers were scored in parallel. Wall-clock rates
//! are the exception and are returned separately.

use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::chunk_data::OwnedChunks;
use crate::rng::Rng;
use crate::train_stage::DimError;
use crate::{ActionTokenizer, Fact, TokenizeError, VqMse};

/// A tokenizer as the report scores it: the common interface plus the
/// per-chunk decode-failure flags of tokenizers that can fail to decode
/// (FAST turns an undecodable token sequence into an all-zero chunk).
pub trait Scored: Send + Sync {
    fn tokenizer(&self) -> &dyn ActionTokenizer;
    /// Decoded chunks [n, H, S] and, per chunk, whether decoding failed.
    fn decode_detailed(
        &self,
        codes: &[Vec<u32>],
        seed: u64,
    ) -> Result<(Vec<f32>, Vec<bool>), TokenizeError> {
        let d = self.tokenizer().decode(codes, seed)?;
        Ok((d, vec![false; codes.len()]))
    }
    /// Per chunk: decoded to the right shape but with a value the tokenizer
    /// cannot vouch for, without reporting a failure (FAST: a coefficient
    /// outside the range seen in fit, either carried through or, when the
    /// byte-level BPE dropped its bytes, returned as U+FFFD = 65533 + min).
    /// None: the tokenizer has no such case.
    fn out_of_range_decodes(
        &self,
        _codes: &[Vec<u32>],
    ) -> Result<Option<Vec<bool>>, TokenizeError> {
        Ok(None)
    }
}

impl Scored for crate::baselines::Pq {
    fn tokenizer(&self) -> &dyn ActionTokenizer {
        self
    }
}

impl Scored for Fact {
    fn tokenizer(&self) -> &dyn ActionTokenizer {
        self
    }
}

impl Scored for VqMse {
    fn tokenizer(&self) -> &dyn ActionTokenizer {
        self
    }
}

/// Distribution of a per-chunk quantity.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Dist {
    pub mean: f64,
    pub median: f64,
    pub p99: f64,
    pub min: f64,
    pub max: f64,
}

impl Dist {
    fn of(values: &[f64]) -> Dist {
        if values.is_empty() {
            return Dist {
                mean: f64::NAN,
                median: f64::NAN,
                p99: f64::NAN,
                min: f64::NAN,
                max: f64::NAN,
            };
        }
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let q = |p: f64| {
            // Nearest-rank quantile: a value that occurs in the data.
            let r = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len());
            v[r - 1]
        };
        let median = if v.len() % 2 == 1 {
            v[v.len() / 2]
        } else {
            0.5 * (v[v.len() / 2 - 1] + v[v.len() / 2])
        };
        Dist {
            mean: v.iter().sum::<f64>() / v.len() as f64,
            median,
            p99: q(0.99),
            min: v[0],
            max: v[v.len() - 1],
        }
    }
}

/// Reconstruction error over a set of chunks (valid steps, active slots).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ErrorSummary {
    /// Chunks scored.
    pub chunks: usize,
    /// Per-chunk MSE in normalized units: mean and median over chunks.
    pub mse_norm_mean: f64,
    pub mse_norm_median: f64,
    /// The same in raw robot units (denormalized with the dataset's stats).
    pub mse_raw_mean: f64,
    pub mse_raw_median: f64,
    pub max_abs_err_norm: f64,
    pub max_abs_err_raw: f64,
}

/// One random token per chunk replaced by another id (seeded).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Robustness {
    /// Chunks with at least one token (those that could be corrupted).
    pub corrupted: usize,
    /// Of those, how many still decoded (no decode failure).
    pub decoded: usize,
    pub decoded_fraction: f64,
    /// Of the decoded ones, how many are out-of-range decodes (see
    /// `VariantResult::out_of_range_decodes`).
    pub out_of_range_decodes: usize,
    /// Error of the corrupted chunks that decoded.
    pub error: Option<ErrorSummary>,
}

/// Every deterministic number of one tokenizer x setting.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VariantResult {
    pub name: String,
    pub family: super::Family,
    pub setting: serde_json::Value,
    pub tokenizer: String,
    pub vocab_size: usize,
    /// Fixed tokens per chunk, if the tokenizer has one.
    pub code_len: Option<usize>,
    pub tokens_per_chunk: Dist,
    /// Mean tokens per chunk x log2(vocab).
    pub bits_per_chunk: f64,
    /// Over every validation chunk, failed decodes included (as decoded).
    pub error: ErrorSummary,
    /// Chunks whose decode failed (FAST: zero-chunk events).
    pub decode_failures: usize,
    pub decode_failure_rate: f64,
    /// Chunks that decoded without a failure but with a coefficient outside
    /// the fitted range (FAST; the dropped-byte case returns U+FFFD and a
    /// huge error, a carried-through value may be right). Included in `error`.
    pub out_of_range_decodes: usize,
    /// `error` over the chunks that neither failed nor decoded out of range;
    /// None when that is every chunk (then it equals `error`).
    pub error_in_range: Option<ErrorSummary>,
    pub robustness: Robustness,
    /// Per embodiment and filled slot, pooled over chunks and steps.
    pub per_dim: Vec<DimError>,
}

/// Wall-clock rates (not part of the byte-stable report).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VariantTiming {
    pub encode_chunks_per_s: f64,
    pub decode_chunks_per_s: f64,
    pub encode_s: f64,
    pub decode_s: f64,
}

/// Denormalization per embodiment index.
pub struct Units<'a> {
    pub embodiments: &'a [String],
    pub norms: &'a [records::Normalizer],
}

struct ChunkErrors {
    /// Per chunk (None = no valid entry).
    mse_norm: Vec<Option<f64>>,
    mse_raw: Vec<Option<f64>>,
    max_norm: f64,
    max_raw: f64,
    /// (embodiment, slot) -> (raw sq, norm sq, count)
    dims: BTreeMap<(u32, usize), (f64, f64, u64)>,
}

fn chunk_errors(val: &OwnedChunks, recon: &[f32], rows: &[usize], units: &Units) -> ChunkErrors {
    let (h, s) = (val.horizon, val.slots);
    let mut out = ChunkErrors {
        mse_norm: Vec::with_capacity(rows.len()),
        mse_raw: Vec::with_capacity(rows.len()),
        max_norm: 0.0,
        max_raw: 0.0,
        dims: BTreeMap::new(),
    };
    for (k, &b) in rows.iter().enumerate() {
        let e = val.embodiment[b];
        let norm = &units.norms[e as usize];
        let (mut sn, mut sr, mut c) = (0f64, 0f64, 0u64);
        for j in 0..s {
            if !val.slot_mask[b * s + j] {
                continue;
            }
            let mapped = norm.has(j);
            for t in 0..h {
                if !val.valid[b * h + t] {
                    continue;
                }
                let x = val.actions[(b * h + t) * s + j];
                let y = recon[(k * h + t) * s + j];
                let en = (y - x) as f64;
                let er = if mapped {
                    (norm.denormalize(j, y) - norm.denormalize(j, x)) as f64
                } else {
                    en
                };
                sn += en * en;
                sr += er * er;
                c += 1;
                out.max_norm = out.max_norm.max(en.abs());
                out.max_raw = out.max_raw.max(er.abs());
                let d = out.dims.entry((e, j)).or_insert((0.0, 0.0, 0));
                d.0 += er * er;
                d.1 += en * en;
                d.2 += 1;
            }
        }
        if c > 0 {
            out.mse_norm.push(Some(sn / c as f64));
            out.mse_raw.push(Some(sr / c as f64));
        } else {
            out.mse_norm.push(None);
            out.mse_raw.push(None);
        }
    }
    out
}

fn summary(ce: &ChunkErrors) -> ErrorSummary {
    let n: Vec<f64> = ce.mse_norm.iter().flatten().copied().collect();
    let r: Vec<f64> = ce.mse_raw.iter().flatten().copied().collect();
    let dn = Dist::of(&n);
    let dr = Dist::of(&r);
    ErrorSummary {
        chunks: n.len(),
        mse_norm_mean: dn.mean,
        mse_norm_median: dn.median,
        mse_raw_mean: dr.mean,
        mse_raw_median: dr.median,
        max_abs_err_norm: ce.max_norm,
        max_abs_err_raw: ce.max_raw,
    }
}

/// Replaces one token per non-empty sequence: position and new id (never
/// the old one) from the chunk's own RNG stream, so the corruption of chunk
/// `i` does not depend on the other chunks.
pub fn corrupt(codes: &[Vec<u32>], vocab: usize, seed: u64) -> Vec<Vec<u32>> {
    codes
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let mut c = c.clone();
            if c.is_empty() || vocab < 2 {
                return c;
            }
            let mut rng = Rng::stream(seed ^ 0x0063_6f72_7275_7074, i as u64);
            let pos = ((rng.uniform() * c.len() as f64) as usize).min(c.len() - 1);
            let shift = ((rng.uniform() * (vocab - 1) as f64) as usize).min(vocab - 2) + 1;
            c[pos] = ((c[pos] as usize % vocab + shift) % vocab) as u32;
            c
        })
        .collect()
}

/// Scores `tok` on `val`. `name`/`family`/`setting` are recorded as given.
pub fn score(
    name: &str,
    family: super::Family,
    setting: serde_json::Value,
    tok: &dyn Scored,
    val: &OwnedChunks,
    units: &Units,
    seed: u64,
) -> Result<(VariantResult, VariantTiming), TokenizeError> {
    let t = tok.tokenizer();
    let batch = val.batch();
    let t0 = Instant::now();
    let codes = t.encode(&batch)?;
    let encode_s = t0.elapsed().as_secs_f64();
    if codes.len() != val.n {
        return Err(TokenizeError::InvalidInput(format!(
            "{name}: encode returned {} sequences for {} chunks",
            codes.len(),
            val.n
        )));
    }
    let t1 = Instant::now();
    let (recon, failed) = tok.decode_detailed(&codes, seed)?;
    let decode_s = t1.elapsed().as_secs_f64();
    let (h, s) = (val.horizon, val.slots);
    if recon.len() != val.n * h * s || failed.len() != val.n {
        return Err(TokenizeError::ShapeMismatch {
            what: format!("{name}: decoded chunks [n*H*S] / failure flags [n]"),
            expected: vec![val.n * h * s, val.n],
            actual: vec![recon.len(), failed.len()],
        });
    }
    let all: Vec<usize> = (0..val.n).collect();
    let ce = chunk_errors(val, &recon, &all, units);
    let error = summary(&ce);
    let names = records::slots::slot_names();
    let per_dim = ce
        .dims
        .iter()
        .map(|(&(e, j), &(r, n, c))| DimError {
            embodiment: units.embodiments[e as usize].clone(),
            slot: names.get(j).cloned().unwrap_or_else(|| format!("slot{j}")),
            index: j,
            mse_raw: r / (c.max(1) as f64),
            mse_norm: n / (c.max(1) as f64),
        })
        .collect();
    let lens: Vec<f64> = codes.iter().map(|c| c.len() as f64).collect();
    let tokens = Dist::of(&lens);
    let vocab = t.vocab_size();
    let failures = failed.iter().filter(|&&f| f).count();
    let oor = tok.out_of_range_decodes(&codes)?;
    let oor_count = oor.as_ref().map_or(0, |v| v.iter().filter(|&&x| x).count());
    let error_in_range = if failures + oor_count == 0 {
        None
    } else {
        let keep: Vec<usize> = (0..val.n)
            .filter(|&i| !failed[i] && !oor.as_ref().is_some_and(|v| v[i]))
            .collect();
        let mut sub = Vec::with_capacity(keep.len() * h * s);
        for &i in &keep {
            sub.extend_from_slice(&recon[i * h * s..(i + 1) * h * s]);
        }
        (!keep.is_empty()).then(|| summary(&chunk_errors(val, &sub, &keep, units)))
    };

    // Robustness: one token replaced per chunk.
    let bad = corrupt(&codes, vocab, seed);
    let (recon_bad, failed_bad) = tok.decode_detailed(&bad, seed)?;
    if recon_bad.len() != val.n * h * s || failed_bad.len() != val.n {
        return Err(TokenizeError::ShapeMismatch {
            what: format!("{name}: decoded corrupted chunks / failure flags"),
            expected: vec![val.n * h * s, val.n],
            actual: vec![recon_bad.len(), failed_bad.len()],
        });
    }
    let corrupted: Vec<usize> = (0..val.n).filter(|&i| !codes[i].is_empty()).collect();
    let decoded: Vec<usize> = corrupted
        .iter()
        .copied()
        .filter(|&i| !failed_bad[i])
        .collect();
    let mut sub = Vec::with_capacity(decoded.len() * h * s);
    for &i in &decoded {
        sub.extend_from_slice(&recon_bad[i * h * s..(i + 1) * h * s]);
    }
    let oor_bad = tok.out_of_range_decodes(&bad)?;
    let robust_oor = oor_bad.map_or(0, |v| decoded.iter().filter(|&&i| v[i]).count());
    let robust_error = if decoded.is_empty() {
        None
    } else {
        Some(summary(&chunk_errors(val, &sub, &decoded, units)))
    };
    let result = VariantResult {
        name: name.to_string(),
        family,
        setting,
        tokenizer: t.id(),
        vocab_size: vocab,
        code_len: t.code_len(),
        bits_per_chunk: tokens.mean * (vocab as f64).log2(),
        tokens_per_chunk: tokens,
        error,
        decode_failures: failures,
        decode_failure_rate: failures as f64 / val.n.max(1) as f64,
        out_of_range_decodes: oor_count,
        error_in_range,
        robustness: Robustness {
            corrupted: corrupted.len(),
            decoded: decoded.len(),
            decoded_fraction: decoded.len() as f64 / corrupted.len().max(1) as f64,
            out_of_range_decodes: robust_oor,
            error: robust_error,
        },
        per_dim,
    };
    let rate = |secs: f64| if secs > 0.0 { val.n as f64 / secs } else { 0.0 };
    Ok((
        result,
        VariantTiming {
            encode_chunks_per_s: rate(encode_s),
            decode_chunks_per_s: rate(decode_s),
            encode_s,
            decode_s,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_nearest_rank() {
        let d = Dist::of(&(1..=200).map(|v| v as f64).collect::<Vec<_>>());
        assert_eq!(d.p99, 198.0);
        assert_eq!(d.median, 100.5);
        assert_eq!(d.mean, 100.5);
        assert_eq!((d.min, d.max), (1.0, 200.0));
    }

    #[test]
    fn corruption_changes_exactly_one_token_deterministically() {
        let codes: Vec<Vec<u32>> = (0..50).map(|i| vec![i % 7, 3, 5, 1]).collect();
        let a = corrupt(&codes, 8, 1);
        assert_eq!(a, corrupt(&codes, 8, 1));
        assert_ne!(a, corrupt(&codes, 8, 2));
        for (x, y) in codes.iter().zip(&a) {
            let diff = x.iter().zip(y).filter(|(p, q)| p != q).count();
            assert_eq!(diff, 1);
            assert!(y.iter().all(|&v| v < 8));
        }
        // Chunk i's corruption does not depend on the others.
        assert_eq!(corrupt(&codes[..10], 8, 1), a[..10].to_vec());
        assert_eq!(corrupt(&[vec![]], 8, 1), vec![Vec::<u32>::new()]);
    }
}
