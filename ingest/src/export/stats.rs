//! LeRobot v3.0 feature statistics (`min`, `max`, `mean`, `std`, `count`,
//! `q01`, `q10`, `q50`, `q90`, `q99`), per episode and over the export.
//!
//! Quantiles are exact: numpy's default ("linear") `numpy.quantile` of the
//! values as float64, with numpy's `_lerp`, the rule of this system's
//! `stats.json` (FORMAT.md). LeRobot's own writer estimates each
//! episode's quantiles from a histogram and takes the count-weighted mean
//! of those as the dataset's, which is not a quantile of the data; exact
//! ones over the exported frames make `meta/stats.json`'s q01/q99 the ones
//! the chunks were normalized with (one source, all its episodes).

/// The quantiles LeRobot v3.0 writes, with their key names.
pub(crate) const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// One feature's statistics, per dimension.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Stats {
    /// Integer features keep integer min / max (LeRobot writes them so).
    pub integer: bool,
    pub count: u64,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// In [`QUANTILES`] order.
    pub quantiles: [Vec<f64>; 5],
}

/// Statistics of row-major `values` with `dim` columns.
pub(crate) fn stats_of(values: &[f64], dim: usize, integer: bool) -> Stats {
    let n = values.len().checked_div(dim).unwrap_or(0);
    let mut s = Stats {
        integer,
        count: n as u64,
        min: Vec::with_capacity(dim),
        max: Vec::with_capacity(dim),
        mean: Vec::with_capacity(dim),
        std: Vec::with_capacity(dim),
        quantiles: Default::default(),
    };
    let mut col = Vec::with_capacity(n);
    for d in 0..dim {
        col.clear();
        col.extend(values.iter().skip(d).step_by(dim).copied());
        col.sort_by(f64::total_cmp);
        let mean = col.iter().sum::<f64>() / n as f64;
        let var = col.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        s.min.push(col[0]);
        s.max.push(col[n - 1]);
        s.mean.push(mean);
        s.std.push(var.sqrt());
        for (i, (_, q)) in QUANTILES.iter().enumerate() {
            s.quantiles[i].push(quantile(&col, *q));
        }
    }
    s
}

/// numpy's linear quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let last = sorted.len() - 1;
    let pos = last as f64 * q;
    if pos >= last as f64 {
        return sorted[last];
    }
    let lo = pos.floor();
    let t = pos - lo;
    let (a, b) = (sorted[lo as usize], sorted[lo as usize + 1]);
    let d = b - a;
    if t >= 0.5 {
        b - d * (1.0 - t)
    } else {
        a + d * t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_hand_computed_numpy_values() {
        // numpy.quantile([1, 2, 3, 4, 10], [.01, .1, .5, .9, .99])
        // = [1.04, 1.4, 3.0, 7.6, 9.76]
        let s = stats_of(&[4.0, 1.0, 10.0, 3.0, 2.0], 1, false);
        let want = [1.04, 1.4, 3.0, 7.6, 9.76];
        for (q, w) in s.quantiles.iter().zip(want) {
            assert!((q[0] - w).abs() < 1e-12, "{q:?} vs {w}");
        }
        assert_eq!(s.mean, vec![4.0]);
        assert!((s.std[0] - 3.1622776601683795).abs() < 1e-12);
        assert_eq!((s.min[0], s.max[0], s.count), (1.0, 10.0, 5));
    }

    #[test]
    fn columns_are_independent() {
        let s = stats_of(&[1.0, 10.0, 2.0, 20.0], 2, true);
        assert_eq!(s.min, vec![1.0, 10.0]);
        assert_eq!(s.max, vec![2.0, 20.0]);
        assert_eq!(s.std, vec![0.5, 5.0]);
    }
}
