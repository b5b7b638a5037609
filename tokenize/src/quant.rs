//! Lookup-free bitwise quantizer (LFQ) and its losses.
//!
//! Why lookup-free: with c = sign(e) the "codebook" is the hypercube
//! {-1, +1}^Dbits, so there is no embedding table that can collapse or need
//! re-seeding, the vocabulary grows as 2^Dbits at no parameter cost, and a
//! token id is just the bit pattern (so any id below the vocabulary size is a
//! valid code the decoder has a defined input for).
//!
//! Bit order: bit `k` of a token id (value `1 << k`) is set iff latent
//! channel `k` is positive. Channel 0 is the least significant bit. Zero maps
//! to -1 (bit clear).
//!
//! Entropy loss (MAGVIT-v2): per-sample entropy (pushes each latent to commit
//! to a corner) minus gamma times the entropy of the batch-averaged code
//! distribution (pushes the batch to use many codes). With
//! p(bit k = +1 | e) = sigmoid(4 tau e_k) the code distribution of one token
//! is a product over bits, so the per-sample entropy is exactly the sum of
//! per-bit binary entropies. The batch distribution is a *mixture* of
//! products and does not factorise; computing it over all 2^Dbits codes
//! naively is an [N, 2^Dbits] tensor. We split the bits into a low half and a
//! high half: each token's distribution is the outer product
//! `p_lo[n] (x) p_hi[n]`, so the batch average is the single matmul
//! p_lo^T p_hi / N of shape [2^(D/2), 2^(D - D/2)]. For Dbits = 12 that is
//! two [N, 64] tables and one 64x64 result instead of an [N, 4096] tensor.

use candle_core::{DType, Device, Result, Tensor};

use crate::TokenizeError;

/// Token id of one sign vector (`signs[k] > 0` sets bit k).
pub fn signs_to_id(signs: &[f32]) -> u32 {
    let mut id = 0u32;
    for (k, &v) in signs.iter().enumerate() {
        if v > 0.0 {
            id |= 1 << k;
        }
    }
    id
}

/// Writes the ±1 code of `id` into `out` (len = Dbits).
pub fn id_to_signs(id: u32, out: &mut [f32]) {
    for (k, o) in out.iter_mut().enumerate() {
        *o = if (id >> k) & 1 == 1 { 1.0 } else { -1.0 };
    }
}

/// Checks one code sequence: length L and every id < 2^bits.
pub fn check_code(
    index: usize,
    code: &[u32],
    len: usize,
    bits: usize,
) -> std::result::Result<(), TokenizeError> {
    if code.len() != len {
        return Err(TokenizeError::InvalidCode {
            index,
            reason: format!("expected {len} tokens, got {}", code.len()),
        });
    }
    let vocab = 1u64 << bits;
    if let Some((pos, &bad)) = code.iter().enumerate().find(|(_, &c)| c as u64 >= vocab) {
        return Err(TokenizeError::InvalidCode {
            index,
            reason: format!("token {pos} has id {bad} >= vocab size {vocab}"),
        });
    }
    Ok(())
}

/// c = sign(e) with 0 -> -1, as f32 (no gradient).
pub fn hard_sign(e: &Tensor) -> Result<Tensor> {
    let pos = e.detach().gt(0.0)?.to_dtype(e.dtype())?;
    pos.affine(2.0, -1.0)
}

/// Straight-through estimator: forward value c, gradient of identity w.r.t. e.
/// Needed because `sign` silently passes zero gradient.
pub fn straight_through(e: &Tensor, c: &Tensor) -> Result<Tensor> {
    e + (c - e)?.detach()
}

/// log(sigmoid(x)) computed stably: -(relu(-x) + log1p(exp(-|x|))).
fn log_sigmoid(x: &Tensor) -> Result<Tensor> {
    let soft = (x.neg()?.relu()? + ((x.abs()?.neg()?.exp()? + 1.0)?.log()?))?;
    soft.neg()
}

/// The quantities of the LFQ entropy loss (all in nats, summed over bits).
pub struct EntropyTerms {
    /// Mean over tokens of the entropy of each token's code distribution.
    pub per_sample: Tensor,
    /// Entropy of the batch-averaged code distribution (exact up to
    /// `exact_max_bits`, else the per-bit factorised upper bound).
    pub batch: Tensor,
}

/// [k, 2^k] 0/1 matrix with entry (j, c) = bit j of c.
fn bit_table(k: usize, dev: &Device) -> Result<Tensor> {
    let n = 1usize << k;
    let mut v = vec![0f32; k * n];
    for j in 0..k {
        for c in 0..n {
            v[j * n + c] = ((c >> j) & 1) as f32;
        }
    }
    Tensor::from_vec(v, (k, n), dev)
}

/// Per-token probabilities of all 2^k patterns of the bit columns in `lp`
/// (log p(+1)) / `lq` (log p(-1)), both [N, k]: exp(lp @ B + lq @ (1 - B)).
fn pattern_probs(lp: &Tensor, lq: &Tensor) -> Result<Tensor> {
    let (n, k) = lp.dims2()?;
    if k == 0 {
        return Tensor::ones((n, 1), lp.dtype(), lp.device());
    }
    let b = bit_table(k, lp.device())?;
    let nb = b.affine(-1.0, 1.0)?;
    (lp.matmul(&b)? + lq.matmul(&nb)?)?.exp()
}

/// Entropy terms of latents `e` ([N, Dbits], N = tokens in the batch).
pub fn lfq_entropy(
    e: &Tensor,
    inv_temperature: f64,
    exact_max_bits: usize,
) -> Result<EntropyTerms> {
    let (n, bits) = e.dims2()?;
    let x = (e * (4.0 * inv_temperature))?;
    let lp = log_sigmoid(&x)?; // log p(+1)
    let lq = log_sigmoid(&x.neg()?)?; // log p(-1)
    let p = lp.exp()?;
    let q = lq.exp()?;
    // Binary entropy per bit, summed over bits, averaged over tokens.
    let h = ((&p * &lp)? + (&q * &lq)?)?.neg()?;
    let per_sample = (h.sum_all()? / n as f64)?;
    let eps = 1e-12;
    let batch = if bits <= exact_max_bits {
        let lo = bits / 2;
        let p_lo = pattern_probs(&lp.narrow(1, 0, lo)?, &lq.narrow(1, 0, lo)?)?;
        let p_hi = pattern_probs(&lp.narrow(1, lo, bits - lo)?, &lq.narrow(1, lo, bits - lo)?)?;
        // Batch-averaged distribution over all 2^Dbits codes.
        let avg = (p_lo.t()?.matmul(&p_hi)? / n as f64)?;
        (&avg * (&avg + eps)?.log()?)?.sum_all()?.neg()?
    } else {
        // Upper bound: sum of entropies of the batch-averaged bit marginals.
        let pm = p.mean(0)?;
        let qm = pm.affine(-1.0, 1.0)?;
        let hb = ((&pm * (&pm + eps)?.log()?)? + (&qm * (&qm + eps)?.log()?)?)?;
        hb.sum_all()?.neg()?
    };
    Ok(EntropyTerms { per_sample, batch })
}

/// mean((e - sg(c))^2).
pub fn commitment(e: &Tensor, c: &Tensor) -> Result<Tensor> {
    (e - c.detach())?.sqr()?.mean_all()
}

/// Number of distinct code ids in a token-major [N, Dbits] sign matrix.
pub fn unique_codes(c: &Tensor) -> Result<usize> {
    let v = c.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    let mut ids: Vec<u32> = v.iter().map(|row| signs_to_id(row)).collect();
    ids.sort_unstable();
    ids.dedup();
    Ok(ids.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn id_bits_round_trip() {
        let mut s = vec![0f32; 12];
        for id in [0u32, 1, 2, 5, 1234, 4095] {
            id_to_signs(id, &mut s);
            assert_eq!(signs_to_id(&s), id);
        }
        // Bit order: channel 0 is the least significant bit.
        id_to_signs(1, &mut s);
        assert_eq!(s[0], 1.0);
        assert!(s[1..].iter().all(|&v| v == -1.0));
        // Zero maps to -1 (bit clear).
        assert_eq!(signs_to_id(&[0.0, 0.5, -0.5]), 2);
    }

    #[test]
    fn exact_batch_entropy_matches_brute_force() {
        let dev = Device::Cpu;
        let n = 5;
        let bits = 5;
        let vals: Vec<f32> = (0..n * bits)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.002)
            .collect();
        let e = Tensor::from_vec(vals.clone(), (n, bits), &dev).unwrap();
        let tau = 100.0;
        let t = lfq_entropy(&e, tau, 12).unwrap();
        // Brute force over all 2^bits codes.
        let mut avg = vec![0f64; 1 << bits];
        let mut per = 0f64;
        for r in 0..n {
            for (c, a) in avg.iter_mut().enumerate() {
                let mut pr = 1f64;
                for k in 0..bits {
                    let p1 = 1.0 / (1.0 + (-(4.0 * tau) * vals[r * bits + k] as f64).exp());
                    pr *= if (c >> k) & 1 == 1 { p1 } else { 1.0 - p1 };
                }
                *a += pr / n as f64;
                per -= pr * pr.max(1e-300).ln() / n as f64;
            }
        }
        let hb: f64 = avg.iter().map(|&p| -p * (p + 1e-12).ln()).sum();
        let got_b = t.batch.to_scalar::<f32>().unwrap() as f64;
        let got_s = t.per_sample.to_scalar::<f32>().unwrap() as f64;
        assert!((got_b - hb).abs() < 1e-4, "batch {got_b} vs {hb}");
        assert!((got_s - per).abs() < 1e-4, "per-sample {got_s} vs {per}");
        // The factorised bound is >= the exact value.
        let approx = lfq_entropy(&e, tau, 0).unwrap();
        assert!(approx.batch.to_scalar::<f32>().unwrap() as f64 >= hb - 1e-4);
    }
}
