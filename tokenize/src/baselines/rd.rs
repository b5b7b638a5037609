//! The Gaussian rate-distortion reference at a code's bit budget: the MSE
//! an ideal code of that many bits reaches on Gaussian data with the
//! training chunks' covariance. Reverse water-filling over the covariance
//! spectrum: components with variance above the water level theta are
//! coded to distortion theta, the rest are dropped, and theta is set so
//! that sum(max(0, log2(var / theta) / 2)) = bits; the MSE per value is
//! sum(min(theta, var)) / D over the D active values of a chunk.
//!
//! It is a reference, not a floor: Gaussian data is the hardest data for a
//! given covariance, so real trajectories can be coded below it. A report
//! shows each tokenizer's ratio to it so a table says how far a code is
//! from this yardstick, not only from the other tokenizers.

use super::pq::{column_mean, covariance, gather_all};
use super::{eigen, Layout};
use crate::{ChunkBatch, TokenizeError};

/// The training spectrum of one slot layout.
#[derive(Clone, Debug, PartialEq)]
pub struct GaussianReference {
    /// Eigenvalues of the covariance of the active values, descending.
    variances: Vec<f64>,
}

impl GaussianReference {
    /// The spectrum of `train` (one slot layout: every chunk fills the same
    /// slots, else an error naming the first that does not).
    pub fn fit(train: &ChunkBatch) -> Result<Self, TokenizeError> {
        let layout = Layout::from_train(train)?;
        let d = layout.values();
        let x = gather_all(&layout, train);
        let mean = column_mean(&x, d);
        let (values, _) = eigen::symmetric_eigen(&covariance(&x, &mean, d), d);
        Ok(GaussianReference {
            variances: values.into_iter().map(|v| v.max(0.0)).collect(),
        })
    }

    /// From a spectrum (any order; negative round-off is clamped to 0).
    pub fn from_variances(variances: &[f64]) -> Self {
        let mut v: Vec<f64> = variances.iter().map(|&x| x.max(0.0)).collect();
        v.sort_by(|a, b| b.total_cmp(a));
        GaussianReference { variances: v }
    }

    /// Values per chunk (the spectrum's dimension).
    pub fn values(&self) -> usize {
        self.variances.len()
    }

    /// MSE per value of the ideal Gaussian code of `bits` bits per chunk.
    pub fn mse_at(&self, bits: f64) -> f64 {
        let d = self.variances.len().max(1) as f64;
        let top = self.variances.first().copied().unwrap_or(0.0);
        if bits <= 0.0 || top <= 0.0 {
            return self.variances.iter().sum::<f64>() / d;
        }
        let rate = |theta: f64| -> f64 {
            self.variances
                .iter()
                .map(|&v| {
                    if v > theta {
                        0.5 * (v / theta).log2()
                    } else {
                        0.0
                    }
                })
                .sum()
        };
        // Bisection in log space: rate falls as theta rises.
        let (mut lo, mut hi) = (top * 1e-30, top);
        for _ in 0..200 {
            let mid = (lo * hi).sqrt();
            if rate(mid) > bits {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let theta = (lo * hi).sqrt();
        self.variances.iter().map(|&v| v.min(theta)).sum::<f64>() / d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn water_filling_matches_the_closed_form() {
        // Two components of variance 4 and 1 at R bits: while both are
        // coded (theta <= 1), each gets distortion theta with
        // 0.5 log2(4 / theta) + 0.5 log2(1 / theta) = R, so theta = 2^-R * 2
        // and the MSE per value is theta.
        let r = GaussianReference::from_variances(&[1.0, 4.0]);
        for bits in [2.0, 3.0, 6.0] {
            let theta = 2f64.powf(-bits) * 2.0;
            assert!((r.mse_at(bits) - theta).abs() < 1e-12 * theta, "{bits}");
        }
        // At 0.5 bit only the first is coded: 0.5 log2(4 / theta) = 0.5,
        // theta = 2; MSE per value (2 + 1) / 2.
        assert!((r.mse_at(0.5) - 1.5).abs() < 1e-12);
        assert!((r.mse_at(0.0) - 2.5).abs() < 1e-12);
    }
}
