//! The pictures of the Markdown report, as plain SVG (no plotting library:
//! two chart shapes, written as text, byte-identical for the same data).
//!
//! * Episode lengths: a histogram of frames per episode, with the chunk
//!   horizon and the mean + 3 sd line the `episodes` check uses, so short
//!   and long episodes are seen against the rest.
//! * Dimension ranges: per action and state dimension, its min..max over
//!   the dataset as a bar and the mean as a tick, each dimension scaled to
//!   the widest range of its field; constant dimensions show as a dot and
//!   dimensions with findings are drawn in red.

use std::fmt::Write;

/// What the range chart shows of one dimension.
#[derive(Debug, Clone, PartialEq)]
pub struct DimRange {
    /// `action[3]`.
    pub label: String,
    pub min: f64,
    pub max: f64,
    pub mean: f64,
    /// A finding names it.
    pub flagged: bool,
}

const W: f64 = 640.0;

fn header(w: f64, h: f64, title: &str) -> String {
    format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w:.0}\" height=\"{h:.0}\" viewBox=\"0 0 {w:.0} {h:.0}\" font-family=\"sans-serif\" font-size=\"11\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{:.0}\" y=\"16\" text-anchor=\"middle\" font-size=\"13\">{}</text>\n",
        w / 2.0,
        escape(title)
    )
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// A histogram of `lengths` (frames per episode) in 30 bins, with vertical
/// lines at `horizon` and at the mean + 3 sd.
pub fn lengths_svg(source: &str, lengths: &[u64], horizon: usize) -> String {
    let h = 260.0;
    let (x0, x1, y0, y1) = (50.0, W - 20.0, h - 40.0, 30.0);
    let mut s = header(
        W,
        h,
        &format!("{source}: frames per episode ({} episodes)", lengths.len()),
    );
    if lengths.is_empty() {
        s.push_str("</svg>\n");
        return s;
    }
    let n = lengths.len() as f64;
    let mean = lengths.iter().sum::<u64>() as f64 / n;
    let sd = (lengths
        .iter()
        .map(|&l| (l as f64 - mean).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    let long = mean + 3.0 * sd;
    let lo = 0.0;
    let hi = (*lengths.iter().max().expect("not empty") as f64)
        .max(long)
        .max(horizon as f64)
        .max(1.0);
    let bins = 30usize;
    let mut counts = vec![0u64; bins];
    for &l in lengths {
        let b = (((l as f64 - lo) / (hi - lo)) * bins as f64) as usize;
        counts[b.min(bins - 1)] += 1;
    }
    let top = *counts.iter().max().expect("bins") as f64;
    let x = |v: f64| x0 + (v - lo) / (hi - lo) * (x1 - x0);
    let bw = (x1 - x0) / bins as f64;
    for (i, &c) in counts.iter().enumerate() {
        let bh = c as f64 / top * (y0 - y1);
        let _ = writeln!(
            s,
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"#4878a8\"/>",
            x0 + i as f64 * bw + 0.5,
            y0 - bh,
            (bw - 1.0).max(0.5)
        );
    }
    axis(&mut s, x0, x1, y0, lo, hi, "frames");
    let _ = writeln!(
        s,
        "<text x=\"{:.0}\" y=\"{:.0}\" text-anchor=\"end\">{top:.0}</text>",
        x0 - 4.0,
        y1 + 4.0
    );
    for (v, what, color) in [
        (horizon as f64, "horizon", "#d08000"),
        (long, "mean + 3 sd", "#c03030"),
    ] {
        let _ = writeln!(
            s,
            "<line x1=\"{0:.1}\" y1=\"{y1:.1}\" x2=\"{0:.1}\" y2=\"{y0:.1}\" stroke=\"{color}\" stroke-dasharray=\"4 3\"/>\n<text x=\"{1:.1}\" y=\"{2:.1}\" fill=\"{color}\">{what} ({v:.0})</text>",
            x(v),
            x(v) + 3.0,
            y1 + 12.0
        );
    }
    s.push_str("</svg>\n");
    s
}

fn axis(s: &mut String, x0: f64, x1: f64, y0: f64, lo: f64, hi: f64, label: &str) {
    let _ = writeln!(
        s,
        "<line x1=\"{x0:.1}\" y1=\"{y0:.1}\" x2=\"{x1:.1}\" y2=\"{y0:.1}\" stroke=\"black\"/>"
    );
    for k in 0..=4 {
        let v = lo + (hi - lo) * k as f64 / 4.0;
        let px = x0 + (x1 - x0) * k as f64 / 4.0;
        let _ = writeln!(
            s,
            "<text x=\"{px:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>",
            y0 + 14.0,
            short(v)
        );
    }
    let _ = writeln!(
        s,
        "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{label}</text>",
        (x0 + x1) / 2.0,
        y0 + 30.0
    );
}

fn short(v: f64) -> String {
    if v.abs() >= 1e4 || (v != 0.0 && v.abs() < 1e-2) {
        format!("{v:.2e}")
    } else {
        format!("{v:.3}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string()
    }
}

/// One row per dimension: its min..max as a bar, its mean as a tick, on
/// the common scale of all `dims` (one field); the values printed beside.
pub fn ranges_svg(source: &str, field: &str, dims: &[DimRange]) -> String {
    let row = 16.0;
    let h = 50.0 + row * dims.len() as f64;
    let (x0, x1) = (90.0, W - 170.0);
    let mut s = header(
        W,
        h,
        &format!("{source}: {field} ranges (min .. max, mean)"),
    );
    let lo = dims.iter().map(|d| d.min).fold(f64::INFINITY, f64::min);
    let hi = dims.iter().map(|d| d.max).fold(f64::NEG_INFINITY, f64::max);
    let span = if hi > lo { hi - lo } else { 1.0 };
    let x = |v: f64| x0 + (v - lo) / span * (x1 - x0);
    for (i, d) in dims.iter().enumerate() {
        let y = 34.0 + row * i as f64;
        let color = if d.flagged { "#c03030" } else { "#4878a8" };
        let _ = writeln!(
            s,
            "<text x=\"{:.0}\" y=\"{:.1}\" text-anchor=\"end\" fill=\"{color}\">{}</text>",
            x0 - 6.0,
            y + 4.0,
            escape(&d.label)
        );
        if d.max > d.min {
            let (bx, bw, mx) = (x(d.min), (x(d.max) - x(d.min)).max(1.0), x(d.mean));
            let _ = writeln!(
                s,
                "<rect x=\"{bx:.1}\" y=\"{:.1}\" width=\"{bw:.1}\" height=\"8\" fill=\"{color}\" opacity=\"0.6\"/>\n<line x1=\"{mx:.1}\" y1=\"{:.1}\" x2=\"{mx:.1}\" y2=\"{:.1}\" stroke=\"black\"/>",
                y - 4.0,
                y - 6.0,
                y + 6.0
            );
        } else {
            let _ = writeln!(
                s,
                "<circle cx=\"{:.1}\" cy=\"{y:.1}\" r=\"3\" fill=\"{color}\"/>",
                x(d.min)
            );
        }
        let _ = writeln!(
            s,
            "<text x=\"{:.0}\" y=\"{:.1}\">{} .. {}</text>",
            x1 + 8.0,
            y + 4.0,
            short(d.min),
            short(d.max)
        );
    }
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn charts_are_well_formed_and_place_values() {
        let s = lengths_svg("g1", &[10, 20, 30, 40], 30);
        assert!(s.starts_with("<svg") && s.ends_with("</svg>\n"));
        // 30 bins over 0..max(40, mean + 3 sd, horizon): four bars of one.
        assert_eq!(s.matches("<rect x=").count(), 30);
        assert!(s.contains("horizon (30)"));
        let d = [
            DimRange {
                label: "action[0]".into(),
                min: -1.0,
                max: 1.0,
                mean: 0.0,
                flagged: false,
            },
            DimRange {
                label: "action[1]".into(),
                min: 0.5,
                max: 0.5,
                mean: 0.5,
                flagged: true,
            },
        ];
        let s = ranges_svg("g1", "action", &d);
        // Dimension 0 spans the whole scale: x0 = 90 to x1 = 470.
        assert!(
            s.contains("<rect x=\"90.0\" y=\"30.0\" width=\"380.0\""),
            "{s}"
        );
        assert!(s.contains("<circle cx=\"375.0\""), "{s}");
        assert!(s.contains("fill=\"#c03030\">action[1]"), "{s}");
    }
}
