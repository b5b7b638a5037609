//! Deterministic synthetic action chunks for tests, benchmarks and smoke runs.
//!
//! Robot joint trajectories within a 1-2 s chunk are smooth and strongly
//! correlated across joints, so each chunk here is a low-rank mix of a few
//! low-frequency sinusoids (random frequency, phase and amplitude) plus
//! per-slot offsets: smooth in time, correlated across slots, roughly unit
//! variance like normalised actions. Some chunks get padded slots and a
//! padded tail so that masking is always exercised.

use crate::rng::Rng;
use crate::ChunkBatch;

/// Owned buffers of a [`ChunkBatch`].
#[derive(Clone, Debug)]
pub struct SyntheticChunks {
    pub actions: Vec<f32>,
    pub slot_mask: Vec<bool>,
    pub valid: Vec<bool>,
    pub n: usize,
    pub horizon: usize,
    pub slots: usize,
}

impl SyntheticChunks {
    /// `n` chunks of `horizon` x `slots`. With `padding`, every third chunk
    /// masks its last quarter of slots and every fourth drops its last
    /// fifth of timesteps.
    pub fn generate(n: usize, horizon: usize, slots: usize, seed: u64, padding: bool) -> Self {
        let mut rng = Rng::new(seed);
        let rank = 3;
        let mut actions = vec![0f32; n * horizon * slots];
        let mut slot_mask = vec![true; n * slots];
        let mut valid = vec![true; n * horizon];
        for b in 0..n {
            let comps: Vec<(f64, f64, f64)> = (0..rank)
                .map(|k| {
                    let cycles = 0.25 + 1.25 * rng.uniform(); // per chunk
                    let phase = std::f64::consts::TAU * rng.uniform();
                    let amp = 1.0 / (1.0 + k as f64);
                    (cycles, phase, amp)
                })
                .collect();
            for j in 0..slots {
                let offset = 0.5 * rng.normal();
                let mix: Vec<f64> = (0..rank).map(|_| rng.normal()).collect();
                for t in 0..horizon {
                    let u = t as f64 / horizon as f64;
                    let mut v = offset;
                    for (k, &(c, p, a)) in comps.iter().enumerate() {
                        v += 0.6 * mix[k] * a * (std::f64::consts::TAU * c * u + p).sin();
                    }
                    actions[(b * horizon + t) * slots + j] = v as f32;
                }
            }
            if padding && b % 3 == 2 {
                for j in slots - slots / 4..slots {
                    slot_mask[b * slots + j] = false;
                    for t in 0..horizon {
                        actions[(b * horizon + t) * slots + j] = f32::NAN;
                    }
                }
            }
            if padding && b % 4 == 3 {
                for t in horizon - horizon / 5..horizon {
                    valid[b * horizon + t] = false;
                }
            }
        }
        SyntheticChunks {
            actions,
            slot_mask,
            valid,
            n,
            horizon,
            slots,
        }
    }

    pub fn batch(&self) -> ChunkBatch<'_> {
        ChunkBatch {
            actions: &self.actions,
            slot_mask: &self.slot_mask,
            valid: &self.valid,
            n: self.n,
            horizon: self.horizon,
            slots: self.slots,
        }
    }
}
