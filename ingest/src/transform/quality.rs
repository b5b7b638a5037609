//! One episode's quality in raw units: what `quality.json` records and
//! what the data rules of `[filter]` decide on (FORMAT.md).
//!
//! Measured on the episode as the source gives it, before normalization,
//! so the numbers are in the robot's units and do not depend on the
//! dataset's statistics (which are computed after the filter, from the
//! kept episodes only).

use records::EpisodeQuality;
use xxhash_rust::xxh3::Xxh3;

use crate::sources::Episode;
use crate::QualityConfig;

/// Measures `ep` (at `fps`); `source` and `file` name it in the record.
pub fn measure(
    ep: &Episode,
    fps: f64,
    q: &QualityConfig,
    source: &str,
    file: &str,
) -> EpisodeQuality {
    let n = ep.frames();
    let ts = &ep.timestamps;
    let steps: Vec<f64> = ts.windows(2).map(|w| w[1] - w[0]).collect();
    let gap = q.gap_factor / fps;
    EpisodeQuality {
        source: source.to_string(),
        episode: ep.index,
        file: file.to_string(),
        frames: n as u64,
        duration_s: ts.last().zip(ts.first()).map_or(0.0, |(l, f)| l - f),
        idle_fraction: idle_fraction(&ep.action, ep.action_dim, q.idle_tolerance),
        gaps: steps.iter().filter(|&&s| s > gap).count() as u64,
        max_step_s: steps.iter().copied().fold(0.0, f64::max),
        spike: spike(&ep.action, ep.action_dim),
        non_finite: ep
            .first_non_finite()
            .map(|(frame, what)| format!("{what} at frame {frame}")),
        content_xxh3: content_xxh3(ep),
        dropped: None,
    }
}

/// Share of consecutive frame pairs where every action dimension changes
/// by at most `tol` (0 for an episode of one frame).
fn idle_fraction(a: &[f32], dim: usize, tol: f64) -> f64 {
    let n = a.len() / dim.max(1);
    if n < 2 || dim == 0 {
        return 0.0;
    }
    let idle = (1..n)
        .filter(|&t| {
            (0..dim).all(|d| (a[t * dim + d] as f64 - a[(t - 1) * dim + d] as f64).abs() <= tol)
        })
        .count();
    idle as f64 / (n - 1) as f64
}

/// Largest |a[t+1] - 2 a[t] + a[t-1]| over the dimension's range in the
/// episode, over the dimensions that move (NaN values are skipped).
fn spike(a: &[f32], dim: usize) -> f64 {
    let n = a.len() / dim.max(1);
    let mut worst = 0.0f64;
    for d in 0..dim {
        let col = |t: usize| a[t * dim + d] as f64;
        let (lo, hi) = (0..n)
            .map(col)
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
                (l.min(v), h.max(v))
            });
        let range = hi - lo;
        if range.is_nan() || range <= 0.0 {
            continue;
        }
        for t in 1..n.saturating_sub(1) {
            let s = (col(t + 1) - 2.0 * col(t) + col(t - 1)).abs() / range;
            if s.is_finite() {
                worst = worst.max(s);
            }
        }
    }
    worst
}

/// xxh3-64 of the action dim and state dim (u64) and then every action and
/// every state value (f32 bits), little-endian.
fn content_xxh3(ep: &Episode) -> String {
    let mut h = Xxh3::new();
    h.update(&(ep.action_dim as u64).to_le_bytes());
    h.update(&(ep.state_dim as u64).to_le_bytes());
    for v in ep.action.iter().chain(&ep.state) {
        h.update(&v.to_bits().to_le_bytes());
    }
    format!("{:016x}", h.digest())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idle_and_spike_are_hand_computed() {
        // 2 dims, 5 frames: dim 0 = 0, 0, 1, 1, 1; dim 1 = 5, 5, 5, 5, 5.
        let a = [0.0f32, 5.0, 0.0, 5.0, 1.0, 5.0, 1.0, 5.0, 1.0, 5.0];
        // Steps: idle, move, idle, idle -> 3 of 4.
        assert_eq!(idle_fraction(&a, 2, 1e-3), 0.75);
        // Second differences of dim 0: 1, -1, 0 over range 1; dim 1 is flat.
        assert_eq!(spike(&a, 2), 1.0);
        assert_eq!(idle_fraction(&a[..2], 2, 1e-3), 0.0);
    }
}
