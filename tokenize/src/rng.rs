//! A tiny seeded RNG (xoshiro256++ seeded through SplitMix64).
//!
//! Why our own instead of `rand`: candle's CPU device cannot be seeded, so
//! every random number (weight init, flow noise, flow times) must come from
//! the host, and the trainer must be able to write its exact RNG state into a
//! checkpoint and restore it bit for bit. xoshiro256++'s whole state is four
//! `u64`s, which serialise trivially into `config.json`; depending on a
//! particular `rand` version's internal state layout would tie the checkpoint
//! format to that crate's release cadence.

use serde::{Deserialize, Serialize};

/// xoshiro256++ generator. Deterministic across platforms.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rng {
    s: [u64; 4],
}

/// Serialisable RNG state (hex strings so that any JSON reader keeps all 64 bits).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState(pub [String; 4]);

fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        let mut x = seed;
        let s = [
            splitmix64(&mut x),
            splitmix64(&mut x),
            splitmix64(&mut x),
            splitmix64(&mut x),
        ];
        Rng { s }
    }

    /// An independent stream for (`seed`, `stream`); used so that the noise of
    /// sample `i` in a decode call does not depend on how the batch is split.
    pub fn stream(seed: u64, stream: u64) -> Self {
        let mut x = seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03);
        let mixed = splitmix64(&mut x) ^ stream;
        Rng::new(mixed)
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in the open interval (0, 1).
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64)
    }

    /// Fill `out` with standard normals (Box-Muller, both outputs used).
    pub fn fill_normal(&mut self, out: &mut [f32]) {
        let mut chunks = out.chunks_exact_mut(2);
        for pair in &mut chunks {
            let (a, b) = self.normal_pair();
            pair[0] = a as f32;
            pair[1] = b as f32;
        }
        for x in chunks.into_remainder() {
            *x = self.normal_pair().0 as f32;
        }
    }

    pub fn normal(&mut self) -> f64 {
        self.normal_pair().0
    }

    fn normal_pair(&mut self) -> (f64, f64) {
        let u1 = self.uniform();
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let th = std::f64::consts::TAU * u2;
        (r * th.cos(), r * th.sin())
    }

    pub fn state(&self) -> RngState {
        RngState(self.s.map(|w| format!("{w:016x}")))
    }

    pub fn from_state(state: &RngState) -> Result<Self, String> {
        let mut s = [0u64; 4];
        for (dst, w) in s.iter_mut().zip(state.0.iter()) {
            *dst = u64::from_str_radix(w, 16).map_err(|e| format!("rng word {w:?}: {e}"))?;
        }
        if s == [0; 4] {
            return Err("rng state is all zeros".into());
        }
        Ok(Rng { s })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_round_trip_continues_the_stream() {
        let mut a = Rng::new(7);
        a.next_u64();
        let mut b = Rng::from_state(&a.state()).unwrap();
        for _ in 0..10 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
    }

    #[test]
    fn normals_have_unit_moments() {
        let mut r = Rng::new(1);
        let mut v = vec![0f32; 20001];
        r.fill_normal(&mut v);
        let n = v.len() as f64;
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }
}
