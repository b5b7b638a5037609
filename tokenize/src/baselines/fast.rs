//! FAST: DCT along time, scalar rounding, then byte-level BPE over the
//! rounded coefficients (Pertsch et al. 2025).
//!
//! The paper's numbers come from one specific implementation (the
//! `UniversalActionProcessor` published with the tokenizer), and a baseline
//! is only a fair comparison if it is that algorithm, including its quirks.
//! So this module reproduces it step by step rather than improving it:
//!
//! 1. Orthonormal DCT-II along time of the [H, S_active] chunk (scipy
//!    `dct(a, axis=0, norm="ortho")`), computed here as a matrix product with
//!    an f64 basis, then `* scale` and round half to even (`np.around`).
//! 2. Flatten row-major: frequency-major, dims interleaved, lowest frequency
//!    first. Subtract the minimum coefficient seen in `fit` (clamping
//!    anything below it to 0, as the reference's `np.maximum(.., 0)` does)
//!    and map each integer to the char with that code point.
//! 3. Byte-level BPE (`ByteLevelBPETokenizer`: GPT-2 regex pre-split, UTF-8
//!    bytes mapped to printable chars, no unknown token), trained with the
//!    initial alphabet `chr(0..=max-min)`, `min_frequency`, no special tokens
//!    and `max_token_length = 10000`, exactly as the reference does, using
//!    the same Hugging Face `tokenizers` code the Python package wraps.
//! 4. Decode: BPE decode, `ord` each char, add the minimum; if the count is
//!    not H * S_active the chunk decodes to all zeros (the reference catches
//!    the reshape error and returns zeros). Then `/ scale` and inverse DCT.
//!
//! # Exactness against scipy
//!
//! scipy computes the DCT through an FFT, this module through the matrix
//! form; both are f64 with errors around 1e-15 of the coefficient
//! magnitude. The integer coefficients can only differ when `c * scale`
//! falls within that distance of a half-integer, i.e. a rounding tie in one
//! implementation and not the other. For real-valued sensor data that has
//! probability ~1e-13 per coefficient; exactly representable ties (all-zero
//! or constant chunks give exact zeros) round identically. The conformance
//! test checks equality on every coefficient of real G1 chunks.
//!
//! # Known failure modes of the published algorithm
//!
//! * **Unseen coefficients are dropped silently.** The BPE has no unknown
//!   token, so a byte-level char that is neither in the initial alphabet nor
//!   in the training data is skipped by the encoder without an error. A
//!   coefficient outside the range seen in `fit` maps to a code point beyond
//!   `chr(max-min)`; its UTF-8 bytes may be partly or wholly unknown. The
//!   known bytes that remain decode to U+FFFD each (invalid UTF-8 on their
//!   own), so the decoded length is either off (the chunk decodes to zeros)
//!   or still right, and the chunk "succeeds" with a coefficient of
//!   65533 + min. Both happen (`unseen_coefficients_are_dropped_silently`
//!   shows concrete code points), on real held-out G1 chunks too (about 2%
//!   of them at scale 10); [`Fast::decode_checked`] flags the second kind as
//!   `out_of_range`. Coefficients below the fit minimum are clamped instead.
//! * **Single-token corruption usually destroys the whole chunk.** Tokens
//!   cover a variable number of coefficients, so one wrong id shifts the
//!   decoded length and the reshape fails, zeroing the chunk. The
//!   conformance test measures the fraction on real G1 chunks;
//!   [`Fast::decode_detailed`] reports each such event so evaluations can
//!   count them as decode failures. Ids outside the vocabulary are skipped by
//!   the BPE decoder (as in the reference), which also shortens the length.

use std::collections::HashSet;
use std::path::Path;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tokenizers::decoders::DecoderWrapper;
use tokenizers::models::bpe::{BpeTrainer, BPE};
use tokenizers::normalizers::NormalizerWrapper;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::PreTokenizerWrapper;
use tokenizers::processors::PostProcessorWrapper;
use tokenizers::TokenizerImpl;

use super::{check_format, read_file, write_file, xxh3_hex, Layout};
use crate::{ActionTokenizer, ChunkBatch, TokenizeError};

type Bpe = TokenizerImpl<
    BPE,
    NormalizerWrapper,
    PreTokenizerWrapper,
    PostProcessorWrapper,
    DecoderWrapper,
>;

pub(crate) const META_FILE: &str = "fast.json";
const TOKENIZER_FILE: &str = "tokenizer.json";
const FORMAT: &str = "fast-tokenizer";
const VERSION: u32 = 1;
/// The reference's `max_token_length`.
const MAX_TOKEN_LENGTH: usize = 10_000;
/// First code point that `char` cannot hold (surrogates).
const FIRST_SURROGATE: i64 = 0xD800;

/// FAST hyperparameters. Defaults are the paper's (scale 10, vocab 1024,
/// the reference trainer's `min_frequency` 2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FastConfig {
    /// Multiplier applied to DCT coefficients before rounding.
    pub scale: f64,
    /// BPE vocabulary size (an upper bound: training stops early when no
    /// pair occurs `min_frequency` times).
    pub vocab_size: usize,
    /// Minimum pair count for a BPE merge.
    pub min_frequency: u64,
}

impl Default for FastConfig {
    fn default() -> Self {
        FastConfig {
            scale: 10.0,
            vocab_size: 1024,
            min_frequency: 2,
        }
    }
}

impl FastConfig {
    /// The FAST+ recipe: scale 10, vocabulary 2048.
    pub fn fast_plus() -> Self {
        FastConfig {
            vocab_size: 2048,
            ..FastConfig::default()
        }
    }

    /// Whether this is the FAST+ recipe.
    pub fn is_fast_plus(&self) -> bool {
        *self == Self::fast_plus()
    }

    fn validate(&self) -> Result<(), TokenizeError> {
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return Err(TokenizeError::Config {
                field: "scale",
                reason: format!("must be finite and > 0, got {}", self.scale),
            });
        }
        if self.vocab_size == 0 || self.vocab_size > u32::MAX as usize {
            return Err(TokenizeError::Config {
                field: "vocab_size",
                reason: format!("must be in 1..=2^32-1, got {}", self.vocab_size),
            });
        }
        Ok(())
    }
}

/// Orthonormal DCT-II / DCT-III (its inverse) along time, as an H x H basis.
#[derive(Clone, Debug)]
struct Dct {
    n: usize,
    /// `basis[k * n + t] = s_k cos(pi (2t + 1) k / 2n)`, `s_0 = sqrt(1/n)`,
    /// `s_k = sqrt(2/n)`.
    basis: Vec<f64>,
}

impl Dct {
    fn new(n: usize) -> Dct {
        let mut basis = Vec::with_capacity(n * n);
        for k in 0..n {
            let s = if k == 0 {
                (1.0 / n as f64).sqrt()
            } else {
                (2.0 / n as f64).sqrt()
            };
            for t in 0..n {
                let arg = std::f64::consts::PI * ((2 * t + 1) * k) as f64 / (2 * n) as f64;
                basis.push(s * arg.cos());
            }
        }
        Dct { n, basis }
    }

    /// `x` is [n, a] row-major; `out` receives the [n, a] coefficients.
    fn forward(&self, x: &[f64], a: usize, out: &mut [f64]) {
        out.fill(0.0);
        for k in 0..self.n {
            let o = &mut out[k * a..(k + 1) * a];
            for t in 0..self.n {
                let b = self.basis[k * self.n + t];
                for (o, &v) in o.iter_mut().zip(&x[t * a..(t + 1) * a]) {
                    *o += b * v;
                }
            }
        }
    }

    fn inverse(&self, c: &[f64], a: usize, out: &mut [f64]) {
        out.fill(0.0);
        for t in 0..self.n {
            let o = &mut out[t * a..(t + 1) * a];
            for k in 0..self.n {
                let b = self.basis[k * self.n + t];
                for (o, &v) in o.iter_mut().zip(&c[k * a..(k + 1) * a]) {
                    *o += b * v;
                }
            }
        }
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MetaFile {
    format: String,
    version: u32,
    config: FastConfig,
    layout: Layout,
    min_token: i64,
    max_token: i64,
    /// Checksum of `tokenizer.json`, so a mismatched pair is caught on load.
    tokenizer_xxh3: String,
}

/// A fitted FAST tokenizer; see the module docs.
pub struct Fast {
    cfg: FastConfig,
    layout: Layout,
    min_token: i64,
    max_token: i64,
    dct: Dct,
    bpe: Bpe,
    meta_bytes: Vec<u8>,
    tokenizer_bytes: Vec<u8>,
    id: String,
}

impl std::fmt::Debug for Fast {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Fast")
            .field("id", &self.id)
            .field("cfg", &self.cfg)
            .field("layout", &self.layout)
            .field("min_token", &self.min_token)
            .field("max_token", &self.max_token)
            .finish_non_exhaustive()
    }
}

fn bpe_err(what: &str, e: impl std::fmt::Display) -> TokenizeError {
    TokenizeError::InvalidInput(format!("BPE {what}: {e}"))
}

impl Fast {
    /// Fits the coefficient range and the BPE on `train` (one embodiment).
    pub fn fit(cfg: &FastConfig, train: &ChunkBatch) -> Result<Fast, TokenizeError> {
        cfg.validate()?;
        let layout = Layout::from_train(train)?;
        let dct = Dct::new(layout.horizon);
        let coeffs = chunk_coefficients(&layout, &dct, cfg.scale, train);
        let (mut min, mut max) = (i64::MAX, i64::MIN);
        for &c in coeffs.iter().flatten() {
            min = min.min(c);
            max = max.max(c);
        }
        let range = max.saturating_sub(min);
        if range > cfg.vocab_size as i64 {
            return Err(TokenizeError::Config {
                field: "vocab_size",
                reason: format!(
                    "{} is smaller than the range of rounded coefficients ({min}..={max}, {range}); \
                     increase vocab_size or lower scale",
                    cfg.vocab_size
                ),
            });
        }
        if range >= FIRST_SURROGATE {
            return Err(TokenizeError::Config {
                field: "scale",
                reason: format!("coefficient range {range} exceeds the char range of the BPE"),
            });
        }
        if range + 100 > cfg.vocab_size as i64 {
            tracing::warn!(
                "FAST initial alphabet ({} chars) is almost as large as the vocabulary ({}); \
                 consider a larger vocab_size",
                range + 1,
                cfg.vocab_size
            );
        }
        let strings: Vec<String> = coeffs
            .iter()
            .map(|c| {
                c.iter()
                    .map(|&v| char::from_u32((v - min) as u32).expect("below the surrogate range"))
                    .collect()
            })
            .collect();
        drop(coeffs);

        let alphabet: HashSet<char> = (0..=range as u32)
            .map(|i| char::from_u32(i).expect("below the surrogate range"))
            .collect();
        let mut trainer = BpeTrainer::builder()
            .vocab_size(cfg.vocab_size)
            .min_frequency(cfg.min_frequency)
            .show_progress(false)
            .special_tokens(vec![])
            .initial_alphabet(alphabet)
            .max_token_length(Some(MAX_TOKEN_LENGTH))
            .build();
        let mut bpe = new_bpe();
        bpe.train(&mut trainer, strings.iter())
            .map_err(|e| bpe_err("training", e))?;
        let tokenizer_bytes = bpe
            .to_string(false)
            .map_err(|e| bpe_err("serialization", e))?
            .into_bytes();
        let meta = MetaFile {
            format: FORMAT.into(),
            version: VERSION,
            config: cfg.clone(),
            layout: layout.clone(),
            min_token: min,
            max_token: max,
            tokenizer_xxh3: xxh3_hex(&[&tokenizer_bytes]),
        };
        let mut meta_bytes = serde_json::to_vec_pretty(&meta).expect("plain struct serializes");
        meta_bytes.push(b'\n');
        Ok(Fast::assemble(meta, meta_bytes, tokenizer_bytes, bpe, dct))
    }

    fn assemble(
        meta: MetaFile,
        meta_bytes: Vec<u8>,
        tokenizer_bytes: Vec<u8>,
        bpe: Bpe,
        dct: Dct,
    ) -> Fast {
        let id = format!(
            "fast-s{}-v{}-{}",
            meta.config.scale,
            bpe.get_vocab_size(true),
            xxh3_hex(&[&meta_bytes, &tokenizer_bytes])
        );
        Fast {
            cfg: meta.config,
            layout: meta.layout,
            min_token: meta.min_token,
            max_token: meta.max_token,
            dct,
            bpe,
            meta_bytes,
            tokenizer_bytes,
            id,
        }
    }

    /// Writes `fast.json` and `tokenizer.json` into `dir` (created if
    /// needed). The bytes depend only on the fit data and config.
    pub fn save(&self, dir: &Path) -> Result<(), TokenizeError> {
        write_file(dir, TOKENIZER_FILE, &self.tokenizer_bytes)?;
        write_file(dir, META_FILE, &self.meta_bytes)
    }

    /// Loads a tokenizer written by [`Fast::save`], checking format, version,
    /// layout and the checksum tying the two files together.
    pub fn load(dir: &Path) -> Result<Fast, TokenizeError> {
        let meta_path = dir.join(META_FILE);
        let tok_path = dir.join(TOKENIZER_FILE);
        let bad = |path: &Path, reason: String| TokenizeError::BadCheckpoint {
            path: path.to_path_buf(),
            reason,
        };
        let meta_bytes = read_file(dir, META_FILE)?;
        let meta: MetaFile = serde_json::from_slice(&meta_bytes)
            .map_err(|e| bad(&meta_path, format!("not a FAST tokenizer file: {e}")))?;
        check_format(&meta_path, (&meta.format, meta.version), (FORMAT, VERSION))?;
        meta.config
            .validate()
            .map_err(|e| bad(&meta_path, e.to_string()))?;
        meta.layout.validate(&meta_path)?;
        let range = meta.max_token.checked_sub(meta.min_token);
        if !matches!(range, Some(r) if (0..FIRST_SURROGATE).contains(&r)) {
            return Err(bad(
                &meta_path,
                format!(
                    "coefficient range {}..={} is empty or too wide",
                    meta.min_token, meta.max_token
                ),
            ));
        }
        let tokenizer_bytes = read_file(dir, TOKENIZER_FILE)?;
        let sum = xxh3_hex(&[&tokenizer_bytes]);
        if sum != meta.tokenizer_xxh3 {
            return Err(bad(
                &tok_path,
                format!(
                    "checksum {sum} does not match {} recorded in {META_FILE}",
                    meta.tokenizer_xxh3
                ),
            ));
        }
        let text = std::str::from_utf8(&tokenizer_bytes)
            .map_err(|e| bad(&tok_path, format!("not UTF-8: {e}")))?;
        let bpe: Bpe = text
            .parse()
            .map_err(|e| bad(&tok_path, format!("not a BPE tokenizer: {e}")))?;
        let dct = Dct::new(meta.layout.horizon);
        Ok(Fast::assemble(meta, meta_bytes, tokenizer_bytes, bpe, dct))
    }

    pub fn config(&self) -> &FastConfig {
        &self.cfg
    }

    /// Unified-slot indices this tokenizer encodes, ascending.
    pub fn active_slots(&self) -> &[usize] {
        &self.layout.active_slots
    }

    /// Smallest rounded coefficient seen in `fit`; char code = coefficient - min.
    pub fn min_token(&self) -> i64 {
        self.min_token
    }

    /// Largest rounded coefficient seen in `fit`.
    pub fn max_token(&self) -> i64 {
        self.max_token
    }

    /// The rounded DCT coefficients of each chunk, flattened as fed to BPE
    /// (frequency-major, active dims interleaved), before the minimum is
    /// subtracted.
    pub fn coefficients(&self, chunks: &ChunkBatch) -> Result<Vec<Vec<i64>>, TokenizeError> {
        self.layout.check(chunks)?;
        Ok(chunk_coefficients(
            &self.layout,
            &self.dct,
            self.cfg.scale,
            chunks,
        ))
    }

    /// Decodes to flat [n, H, S] chunks plus, per chunk, whether the decode
    /// failed (wrong coefficient count, so the chunk is all zeros, as in the
    /// reference). Never errors on bad ids: that is what the flag is for.
    pub fn decode_detailed(
        &self,
        codes: &[Vec<u32>],
    ) -> Result<(Vec<f32>, Vec<bool>), TokenizeError> {
        let d = self.decode_checked(codes)?;
        Ok((d.values, d.failed))
    }

    /// [`Fast::decode_detailed`] plus the chunks that decoded to the right
    /// length but with a coefficient outside the fitted range (the U+FFFD
    /// case of the module docs): the reference accepts those, an evaluation
    /// may want to count them separately.
    pub fn decode_checked(&self, codes: &[Vec<u32>]) -> Result<FastDecode, TokenizeError> {
        let (h, s, a) = (self.layout.horizon, self.layout.slots, self.layout.active());
        let per = h * s;
        let mut values = vec![0f32; codes.len() * per];
        let mut failed = vec![false; codes.len()];
        let mut out_of_range = vec![false; codes.len()];
        let (lo, hi) = (self.min_token as f64, self.max_token as f64);
        values
            .par_chunks_mut(per)
            .zip(failed.par_iter_mut())
            .zip(out_of_range.par_iter_mut())
            .zip(codes.par_iter())
            .for_each_init(
                || (Vec::with_capacity(h * a), vec![0f64; h * a]),
                |(coeffs, buf), (((out, failed), oor), ids)| {
                    if self.decode_coefficients(ids, coeffs) {
                        *oor = coeffs.iter().any(|&c| c < lo || c > hi);
                        for c in coeffs.iter_mut() {
                            *c /= self.cfg.scale;
                        }
                        self.dct.inverse(coeffs, a, buf);
                        self.layout.scatter(buf, out);
                    } else {
                        *failed = true;
                    }
                },
            );
        Ok(FastDecode {
            values,
            failed,
            out_of_range,
        })
    }

    /// BPE decode + `ord` + min into `out`; false when the count is not
    /// H * S_active (the reference's failed reshape).
    fn decode_coefficients(&self, ids: &[u32], out: &mut Vec<f64>) -> bool {
        out.clear();
        let Ok(text) = self.bpe.decode(ids, false) else {
            return false;
        };
        let want = self.layout.values();
        for c in text.chars() {
            if out.len() == want {
                return false;
            }
            out.push((c as i64 + self.min_token) as f64);
        }
        out.len() == want
    }

    fn encode_chunk(&self, coeffs: &[i64], b: usize) -> Result<Vec<u32>, TokenizeError> {
        let mut text = String::with_capacity(coeffs.len() * 2);
        for (i, &c) in coeffs.iter().enumerate() {
            let v = c.saturating_sub(self.min_token).max(0);
            let ch = u32::try_from(v)
                .ok()
                .and_then(char::from_u32)
                .ok_or_else(|| {
                    TokenizeError::InvalidInput(format!(
                    "chunk {b}: DCT coefficient {i} rounds to {c}, {v} above the fitted minimum, \
                     which is not a valid char for the BPE (fitted range {}..={})",
                    self.min_token, self.max_token
                ))
                })?;
            text.push(ch);
        }
        let enc = self
            .bpe
            .encode_fast(text.as_str(), false)
            .map_err(|e| bpe_err(&format!("encoding chunk {b}"), e))?;
        Ok(enc.get_ids().to_vec())
    }
}

/// What [`Fast::decode_checked`] returns.
#[derive(Clone, Debug)]
pub struct FastDecode {
    /// Flat [n, H, S], as [`ActionTokenizer::decode`].
    pub values: Vec<f32>,
    /// Per chunk: wrong decoded length, chunk is all zeros (the reference's
    /// failure).
    pub failed: Vec<bool>,
    /// Per chunk: right length, but some coefficient outside
    /// `min_token..=max_token` (never true for the fit data).
    pub out_of_range: Vec<bool>,
}

fn new_bpe() -> Bpe {
    // The components `ByteLevelBPETokenizer()` sets up in the reference.
    let mut bpe = Bpe::new(BPE::default());
    bpe.with_pre_tokenizer(Some(ByteLevel::new(false, true, true)));
    bpe.with_decoder(Some(ByteLevel::default()));
    bpe.with_post_processor(Some(ByteLevel::default().trim_offsets(false)));
    bpe
}

/// Rounded DCT coefficients of every chunk (shape already checked).
fn chunk_coefficients(
    layout: &Layout,
    dct: &Dct,
    scale: f64,
    chunks: &ChunkBatch,
) -> Vec<Vec<i64>> {
    let m = layout.values();
    (0..chunks.n)
        .into_par_iter()
        .map_init(
            || (Vec::with_capacity(m), vec![0f64; m]),
            |(x, c), b| {
                layout.gather(chunks, b, x);
                dct.forward(x, layout.active(), c);
                c.iter()
                    .map(|&v| (v * scale).round_ties_even() as i64)
                    .collect()
            },
        )
        .collect()
}

impl ActionTokenizer for Fast {
    fn id(&self) -> String {
        self.id.clone()
    }

    fn code_len(&self) -> Option<usize> {
        None
    }

    fn vocab_size(&self) -> usize {
        self.bpe.get_vocab_size(true)
    }

    fn encode(&self, chunks: &ChunkBatch) -> Result<Vec<Vec<u32>>, TokenizeError> {
        let coeffs = self.coefficients(chunks)?;
        let results: Vec<Result<Vec<u32>, TokenizeError>> = coeffs
            .par_iter()
            .enumerate()
            .map(|(b, c)| self.encode_chunk(c, b))
            .collect();
        // Collected in order, so the first bad chunk is the one reported.
        results.into_iter().collect()
    }

    /// Failed decodes are all-zero chunks; see [`Fast::decode_detailed`].
    fn decode(&self, codes: &[Vec<u32>], _seed: u64) -> Result<Vec<f32>, TokenizeError> {
        Ok(self.decode_detailed(codes)?.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{OwnedChunks, Rng, SyntheticChunks};

    const H: usize = 30;
    const S: usize = 12;

    fn owned(actions: Vec<f32>, mask: &[bool], n: usize) -> OwnedChunks {
        OwnedChunks {
            actions,
            slot_mask: (0..n).flat_map(|_| mask.iter().copied()).collect(),
            valid: vec![true; n * H],
            embodiment: vec![0; n],
            n,
            horizon: H,
            slots: S,
        }
    }

    /// Smooth synthetic chunks on slots 0..9 of 12 (slots 9..12 inactive).
    fn synth(n: usize, seed: u64) -> OwnedChunks {
        let g = SyntheticChunks::generate(n, H, S, seed, false);
        let mask: Vec<bool> = (0..S).map(|j| j < 9).collect();
        let mut actions = g.batch().actions.to_vec();
        for (i, v) in actions.iter_mut().enumerate() {
            if !mask[i % S] {
                *v = f32::NAN; // inactive slots must never be read
            }
        }
        owned(actions, &mask, n)
    }

    /// A chunk (all slots active) whose rounded coefficients are `coeffs`
    /// ([H, S] frequency-major), built by the inverse DCT.
    fn chunk_with_coefficients(coeffs: &[i64], scale: f64) -> Vec<f32> {
        let dct = Dct::new(H);
        let c: Vec<f64> = coeffs.iter().map(|&v| v as f64 / scale).collect();
        let mut x = vec![0f64; H * S];
        dct.inverse(&c, S, &mut x);
        x.iter().map(|&v| v as f32).collect()
    }

    #[test]
    fn dct_is_orthonormal_and_matches_the_formula() {
        let dct = Dct::new(H);
        for k in 0..H {
            for l in 0..H {
                let dot: f64 = (0..H)
                    .map(|t| dct.basis[k * H + t] * dct.basis[l * H + t])
                    .sum();
                let want = if k == l { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-12, "rows {k},{l}: {dot}");
            }
        }
        // A constant signal has only a DC coefficient, c * sqrt(H).
        let x = vec![0.5f64; H];
        let mut c = vec![0f64; H];
        dct.forward(&x, 1, &mut c);
        assert!((c[0] - 0.5 * (H as f64).sqrt()).abs() < 1e-12);
        assert!(c[1..].iter().all(|v| v.abs() < 1e-12));
        let mut back = vec![0f64; H];
        dct.inverse(&c, 1, &mut back);
        assert!(back.iter().all(|v| (v - 0.5).abs() < 1e-12));
    }

    #[test]
    fn round_trip_error_is_bounded_by_the_rounding() {
        let data = synth(400, 1);
        let cfg = FastConfig::default();
        let fast = Fast::fit(&cfg, &data.batch()).unwrap();
        assert_eq!(fast.active_slots(), &(0..9).collect::<Vec<_>>()[..]);
        let codes = fast.encode(&data.batch()).unwrap();
        let (recon, failed) = fast.decode_detailed(&codes).unwrap();
        assert!(failed.iter().all(|f| !f));
        // Each coefficient is off by at most 0.5 / scale; through the
        // orthonormal inverse a time step is off by at most
        // sum_k |basis[k][t]| * 0.5 / scale (plus f32 output rounding).
        let dct = Dct::new(H);
        let bound: Vec<f64> = (0..H)
            .map(|t| (0..H).map(|k| dct.basis[k * H + t].abs()).sum::<f64>() * 0.5 / cfg.scale)
            .collect();
        let mut worst = 0f64;
        for b in 0..data.n {
            for (t, &bt) in bound.iter().enumerate() {
                for j in 0..S {
                    let i = (b * H + t) * S + j;
                    if j >= 9 {
                        assert_eq!(recon[i], 0.0, "inactive slot decodes to zero");
                        continue;
                    }
                    let err = (recon[i] as f64 - data.actions[i] as f64).abs();
                    assert!(err <= bt + 1e-6, "chunk {b} t {t} j {j}: {err}");
                    worst = worst.max(err / bt);
                }
            }
        }
        // The bound is not vacuous: rounding does cost something.
        assert!(worst > 0.01, "worst error / bound {worst}");
        let tokens: usize = codes.iter().map(Vec::len).sum();
        assert!(tokens < data.n * H * 9, "BPE compresses: {tokens} tokens");
    }

    #[test]
    fn fit_is_deterministic_across_thread_counts_and_save_load_round_trips() {
        let data = synth(300, 2);
        let fit_with = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| Fast::fit(&FastConfig::default(), &data.batch()).unwrap())
        };
        let a = fit_with(1);
        let b = fit_with(3);
        let dir = tempfile::tempdir().unwrap();
        let (da, db) = (dir.path().join("a"), dir.path().join("b"));
        a.save(&da).unwrap();
        b.save(&db).unwrap();
        for f in [META_FILE, TOKENIZER_FILE] {
            assert_eq!(
                std::fs::read(da.join(f)).unwrap(),
                std::fs::read(db.join(f)).unwrap(),
                "{f} differs between 1 and 3 threads"
            );
        }
        let loaded = Fast::load(&da).unwrap();
        assert_eq!(loaded.id(), a.id());
        assert_eq!(loaded.vocab_size(), a.vocab_size());
        let held_out = synth(50, 3);
        let codes = a.encode(&held_out.batch()).unwrap();
        assert_eq!(loaded.encode(&held_out.batch()).unwrap(), codes);
        assert_eq!(
            loaded.decode(&codes, 0).unwrap(),
            a.decode(&codes, 7).unwrap()
        );
        // A tampered tokenizer.json is caught by the checksum.
        let mut bytes = std::fs::read(da.join(TOKENIZER_FILE)).unwrap();
        let last = bytes.len() - 2;
        bytes[last] = b' ';
        std::fs::write(da.join(TOKENIZER_FILE), bytes).unwrap();
        let err = Fast::load(&da).unwrap_err().to_string();
        assert!(err.contains("checksum"), "{err}");
    }

    #[test]
    fn other_embodiments_and_non_finite_values_are_rejected() {
        let data = synth(100, 4);
        let fast = Fast::fit(&FastConfig::default(), &data.batch()).unwrap();
        let mut other = synth(3, 5);
        other.slot_mask[S + 9] = true;
        let err = fast.encode(&other.batch()).unwrap_err().to_string();
        assert!(err.contains("chunk 1") && err.contains("slot 9"), "{err}");
        let mut bad = synth(3, 5);
        bad.valid[2 * H + 29] = false;
        bad.actions[(2 * H + 29) * S + 4] = f32::INFINITY;
        let err = fast.encode(&bad.batch()).unwrap_err().to_string();
        assert!(err.contains("chunk 2, step 29, slot 4"), "{err}");
        // A training set that mixes embodiments is refused too.
        let mut mixed = synth(10, 6);
        mixed.slot_mask[5 * S] = false;
        assert!(Fast::fit(&FastConfig::default(), &mixed.batch()).is_err());
        // So is a vocabulary smaller than the coefficient range.
        let tiny = FastConfig {
            vocab_size: 8,
            ..FastConfig::default()
        };
        let err = Fast::fit(&tiny, &data.batch()).unwrap_err().to_string();
        assert!(err.contains("vocab_size"), "{err}");
    }

    #[test]
    fn wrong_length_decodes_to_zeros_and_is_reported() {
        let data = synth(200, 7);
        let fast = Fast::fit(&FastConfig::default(), &data.batch()).unwrap();
        let mut codes = fast.encode(&data.batch()).unwrap();
        codes[0].pop();
        codes[1].clear();
        codes[2].push(u32::MAX); // unknown ids are skipped: no change
        let (recon, failed) = fast.decode_detailed(&codes).unwrap();
        assert_eq!(&failed[..4], &[true, true, false, false]);
        let per = H * S;
        assert!(recon[..2 * per].iter().all(|&v| v == 0.0));
        assert!(recon[2 * per..3 * per].iter().any(|&v| v != 0.0));
    }

    /// The first known failure mode (module docs): a coefficient outside the
    /// fitted range can lose bytes in the BPE without any error.
    #[test]
    fn unseen_coefficients_are_dropped_silently() {
        let scale = 10.0;
        let mut rng = Rng::new(11);
        // Fit on chunks whose rounded coefficients cover -100..=100, so the
        // alphabet is chr(0..=200): ASCII plus the two-byte chars C2/C3 xx.
        let n = 200;
        let mut coeffs = vec![0i64; n * H * S];
        for (i, c) in coeffs.iter_mut().enumerate() {
            *c = if i % (H * S) == 0 {
                -100 + ((i / (H * S)) % 2) as i64 * 200
            } else {
                (rng.next_u64() % 201) as i64 - 100
            };
        }
        let actions: Vec<f32> = coeffs
            .chunks(H * S)
            .flat_map(|c| chunk_with_coefficients(c, scale))
            .collect();
        let all = vec![true; S];
        let train = owned(actions, &all, n);
        let fast = Fast::fit(&FastConfig::default(), &train.batch()).unwrap();
        assert_eq!(
            fast.coefficients(&train.batch()).unwrap().concat(),
            coeffs,
            "chunks carry the intended coefficients"
        );
        assert_eq!((fast.min_token(), fast.max_token()), (-100, 100));

        // Probe: one chunk of zeros except coefficient 0, set to min + v.
        let probe = |v: i64| {
            let mut c = vec![0i64; H * S];
            c[0] = fast.min_token() + v;
            let x = owned(chunk_with_coefficients(&c, scale), &all, 1);
            let codes = fast.encode(&x.batch()).unwrap();
            let mut back = Vec::new();
            let ok = fast.decode_coefficients(&codes[0], &mut back);
            (ok, back.first().map(|&b| b as i64), c[0])
        };
        let (mut exact, mut zeroed, mut wrong) = (0, None, None);
        for v in 0..0x1000i64 {
            match probe(v) {
                (true, Some(b), want) if b == want => exact += 1,
                (true, Some(b), _) => {
                    wrong = wrong.or(Some((v, b)));
                }
                _ => zeroed = zeroed.or(Some(v)),
            }
            if v <= 200 {
                assert!(matches!(probe(v), (true, Some(b), w) if b == w), "v {v}");
            }
        }
        let (wv, wb) = wrong.expect("some unseen coefficient decodes 'successfully' to garbage");
        let zv = zeroed.expect("some unseen coefficient changes the decoded length");
        println!(
            "unseen coefficients: {exact}/4096 offsets round-trip; offset {zv} (U+{zv:04X}) \
             changes the decoded length -> all-zero chunk; offset {wv} (U+{wv:04X}) keeps \
             the length but decodes to {wb} (U+FFFD + min)"
        );
        assert_eq!(wb, 0xFFFD + fast.min_token());
        let mut c = vec![0i64; H * S];
        c[0] = fast.min_token() + wv;
        let x = owned(chunk_with_coefficients(&c, scale), &all, 1);
        let d = fast
            .decode_checked(&fast.encode(&x.batch()).unwrap())
            .unwrap();
        assert_eq!((d.failed[0], d.out_of_range[0]), (false, true));
        assert!(zv > 200 && wv > 200);
    }

    #[test]
    fn single_token_corruption_mostly_fails() {
        let data = synth(300, 8);
        let fast = Fast::fit(&FastConfig::default(), &data.batch()).unwrap();
        let mut codes = fast.encode(&data.batch()).unwrap();
        let mut rng = Rng::new(3);
        let v = fast.vocab_size() as u64;
        for c in codes.iter_mut() {
            let p = (rng.next_u64() % c.len() as u64) as usize;
            let old = c[p];
            while c[p] == old {
                c[p] = (rng.next_u64() % v) as u32;
            }
        }
        let (_, failed) = fast.decode_detailed(&codes).unwrap();
        let rate = failed.iter().filter(|&&f| f).count() as f64 / failed.len() as f64;
        println!(
            "synthetic single-token corruption: {:.1}% decode failures",
            rate * 100.0
        );
        assert!(rate > 0.5, "{rate}");
    }
}
