//! report.md: the numbers of report.json as tables, with the caveats a
//! reader needs to interpret them.

use std::fmt::Write;
use std::path::Path;

use serde_json::Value;

use super::{Family, Report, VariantResult};

fn g(v: f64) -> String {
    if !v.is_finite() {
        return "n/a".into();
    }
    if v == 0.0 {
        return "0".into();
    }
    if v.abs() >= 1000.0 || v.abs() < 1e-3 {
        format!("{v:.3e}")
    } else {
        format!("{v:.4}")
    }
}

fn tokens(r: &VariantResult) -> String {
    match r.code_len {
        Some(l) => l.to_string(),
        None => format!(
            "{:.1} (p99 {})",
            r.tokens_per_chunk.mean, r.tokens_per_chunk.p99
        ),
    }
}

/// FAST's MSE at `tokens` mean tokens per chunk, interpolated on its scale
/// sweep (log MSE linear in tokens between the two neighbouring settings);
/// None outside the measured range.
pub(crate) fn fast_at_tokens(results: &[VariantResult], tokens: f64) -> Option<f64> {
    let mut pts: Vec<(f64, f64)> = results
        .iter()
        .filter(|r| r.family == Family::Fast && r.error.mse_norm_mean > 0.0)
        .map(|r| (r.tokens_per_chunk.mean, r.error.mse_norm_mean))
        .collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    pts.windows(2).find_map(|w| {
        let ((t0, m0), (t1, m1)) = (w[0], w[1]);
        if !(t0..=t1).contains(&tokens) {
            return None;
        }
        if t1 == t0 {
            return Some(m0.min(m1));
        }
        let f = (tokens - t0) / (t1 - t0);
        Some((m0.ln() + f * (m1.ln() - m0.ln())).exp())
    })
}

/// A comparison at each FACT code length: VQ at the same L, the best other
/// fixed-length tokenizer at the same L (the classical PCA+PQ code when it
/// is in the report), FAST at the same mean token count (interpolated on
/// its sweep), and the FAST variant with the closest mean token count.
fn comparisons(report: &Report) -> Vec<String> {
    let mut lines = Vec::new();
    for f in report.results.iter().filter(|r| r.family == Family::Fact) {
        let mut s = format!(
            "- {} tokens ({:.0} bits): FACT MSE {}",
            f.code_len.unwrap_or(0),
            f.bits_per_chunk,
            g(f.error.mse_norm_mean)
        );
        let rd = report
            .gaussian_rd
            .as_ref()
            .and_then(|rd| rd.points.iter().find(|p| p.name == f.name));
        if let Some(p) = rd {
            let _ = write!(
                s,
                " ({:.2}x the Gaussian reference at these bits, {})",
                f.error.mse_norm_mean / p.mse,
                g(p.mse)
            );
        }
        if let Some(v) = report
            .results
            .iter()
            .find(|r| r.family == Family::VqMse && r.code_len == f.code_len)
        {
            let _ = write!(
                s,
                "; VQ-MSE {} ({:.2}x FACT)",
                g(v.error.mse_norm_mean),
                v.error.mse_norm_mean / f.error.mse_norm_mean
            );
        }
        let best = report
            .results
            .iter()
            .filter(|r| !matches!(r.family, Family::Fact | Family::VqMse))
            .filter(|r| r.code_len == f.code_len)
            .min_by(|a, b| a.error.mse_norm_mean.total_cmp(&b.error.mse_norm_mean));
        if let Some(b) = best {
            let _ = write!(
                s,
                "; best other tokenizer at {} tokens: {} {} ({:.2}x FACT)",
                f.code_len.unwrap_or(0),
                b.name,
                g(b.error.mse_norm_mean),
                b.error.mse_norm_mean / f.error.mse_norm_mean
            );
        }
        match fast_at_tokens(&report.results, f.tokens_per_chunk.mean) {
            Some(m) => {
                let _ = write!(
                    s,
                    "; FAST at {:.1} tokens (interpolated on its scale sweep): MSE {} ({:.2}x FACT)",
                    f.tokens_per_chunk.mean,
                    g(m),
                    m / f.error.mse_norm_mean
                );
            }
            None => {
                let _ = write!(
                    s,
                    "; FAST's sweep does not reach {:.1} tokens (add smaller or larger fast.scales)",
                    f.tokens_per_chunk.mean
                );
            }
        }
        let fast = report
            .results
            .iter()
            .filter(|r| matches!(r.family, Family::Fast | Family::FastPlus))
            .min_by(|a, b| {
                let da = (a.tokens_per_chunk.mean - f.tokens_per_chunk.mean).abs();
                let db = (b.tokens_per_chunk.mean - f.tokens_per_chunk.mean).abs();
                da.total_cmp(&db)
            });
        if let Some(x) = fast {
            let _ = write!(
                s,
                "; nearest FAST in length: {} with {:.1} tokens, MSE {} ({:.2}x FACT)",
                x.name,
                x.tokens_per_chunk.mean,
                g(x.error.mse_norm_mean),
                x.error.mse_norm_mean / f.error.mse_norm_mean
            );
        }
        lines.push(s);
    }
    lines
}

pub fn render(report: &Report, timings: &Value, data_dir: &Path) -> String {
    let d = &report.data;
    let mut m = String::new();
    let _ = writeln!(m, "# Action tokenizer reconstruction report\n");
    let _ = writeln!(
        m,
        "Data: `{}` (manifest xxh3 `{}`, stats xxh3 `{}`), H = {}, S = {}, embodiments {:?}. \
         Split by episode: {} training episodes / {} chunks, {} validation episodes / {} chunks; \
         {} validation chunks scored, FAST and binning fitted on {} training chunks.\n",
        data_dir.display(),
        d.manifest_xxh3,
        d.stats_xxh3,
        d.horizon,
        d.slots,
        d.embodiments,
        d.train_episodes,
        d.train_chunks,
        d.val_episodes,
        d.val_chunks,
        d.val_chunks_used,
        d.fit_chunks
    );
    let _ = writeln!(
        m,
        "MSE is per chunk over valid steps and active slots, then averaged (mean) or the median \
         over chunks; normalized units are the dataset's [-1, 1] (q01/q99) scaling, raw units are \
         denormalized with its `stats.json`. Failed decodes count with the chunk they produce \
         (FAST: all zeros). Robustness: one token per chunk replaced by a different random id \
         (seeded); `decoded` is the fraction that still decode, MSE is over those. Out-of-range \
         decodes are FAST decodes reported as successful that contain a coefficient outside \
         the range seen in fit: where the byte-level BPE dropped its bytes it comes back as \
         U+FFFD (65533 + min, a huge error), otherwise the value may be right; they are \
         included in the MSE, and `in range` is the MSE without them and without failed \
         decodes.\n"
    );
    let _ = writeln!(
        m,
        "FAST note: the published FAST+ vocabulary lives on a model hub this machine cannot \
         reach, so FAST and FAST+ are fitted here with their recipes (FAST: the scales below, \
         vocab {}; FAST+: scale 10, vocab 2048) on the same training chunks FACT sees. A \
         universal tokenizer fitted on far more data may compress these chunks differently.\n",
        report.config["fast"]["vocab_size"]
    );
    let part = report.config["split"].as_str().unwrap_or("val");
    let _ = writeln!(
        m,
        "## Reconstruction ({})\n",
        if part == "test" {
            "test episodes"
        } else {
            "validation episodes"
        }
    );
    let _ = writeln!(
        m,
        "| tokenizer | tokens/chunk | vocab | bits/chunk | MSE norm (mean) | MSE norm (median) | MSE raw (mean) | MSE raw (median) | max abs err (norm) | decode failures | out-of-range decodes | MSE norm (mean, in range) | corrupted: decoded | corrupted: MSE norm |"
    );
    let _ = writeln!(
        m,
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for r in &report.results {
        let e = &r.error;
        let rb = &r.robustness;
        let _ = writeln!(
            m,
            "| {} ({}) | {} | {} | {:.0} | {} | {} | {} | {} | {} | {} ({:.2}%) | {} | {} | {:.1}% | {} |",
            r.family.label(),
            r.name,
            tokens(r),
            r.vocab_size,
            r.bits_per_chunk,
            g(e.mse_norm_mean),
            g(e.mse_norm_median),
            g(e.mse_raw_mean),
            g(e.mse_raw_median),
            g(e.max_abs_err_norm),
            r.decode_failures,
            100.0 * r.decode_failure_rate,
            r.out_of_range_decodes,
            r.error_in_range
                .as_ref()
                .map(|x| g(x.mse_norm_mean))
                .unwrap_or_else(|| g(e.mse_norm_mean)),
            100.0 * rb.decoded_fraction,
            rb.error
                .as_ref()
                .map(|x| g(x.mse_norm_mean))
                .unwrap_or_else(|| "n/a".into())
        );
    }
    if let Some(rd) = &report.gaussian_rd {
        let _ = writeln!(
            m,
            "\n## Against the Gaussian rate-distortion reference\n\n\
             The MSE per value an ideal code of the same bits per chunk reaches on Gaussian data \
             with the covariance of the {} fitted training chunks ({} values per chunk; reverse \
             water-filling over its spectrum). Gaussian data is the hardest for a given \
             covariance, so real trajectories can be coded below it: a reference, not a floor.\n",
            report.data.fit_chunks, rd.values
        );
        let _ = writeln!(
            m,
            "| tokenizer | bits/chunk | MSE norm (mean) | Gaussian D(R) at these bits | ratio |"
        );
        let _ = writeln!(m, "|---|---|---|---|---|");
        for (r, p) in report.results.iter().zip(&rd.points) {
            let ratio = r.error.mse_norm_mean / p.mse;
            let _ = writeln!(
                m,
                "| {} ({}) | {:.0} | {} | {} | {} |",
                r.family.label(),
                r.name,
                p.bits_per_chunk,
                g(r.error.mse_norm_mean),
                g(p.mse),
                if ratio < 1000.0 {
                    format!("{ratio:.2}")
                } else {
                    format!("{ratio:.2e}")
                }
            );
        }
    }
    let cmp = comparisons(report);
    if !cmp.is_empty() {
        let _ = writeln!(m, "\n## At equal code length\n");
        for l in cmp {
            let _ = writeln!(m, "{l}");
        }
    }
    if !report.skipped.is_empty() {
        let _ = writeln!(m, "\n## Not evaluated\n");
        for s in &report.skipped {
            let _ = writeln!(m, "- {s}");
        }
    }
    let _ = writeln!(
        m,
        "\n## Figures\n\n![MSE vs tokens per chunk](mse_vs_tokens.svg)\n\n![Per-dimension MSE](per_dim.svg)\n"
    );
    let _ = writeln!(
        m,
        "## Speed (this machine, {} scoring threads; not part of report.json)\n",
        timings["threads"]
    );
    let _ = writeln!(
        m,
        "| tokenizer | encode chunks/s | decode chunks/s | fit or load s | training s |"
    );
    let _ = writeln!(m, "|---|---|---|---|---|");
    for r in &report.results {
        let t = &timings["variants"][&r.name];
        let num = |v: &Value| v.as_f64().map(g).unwrap_or_else(|| "-".into());
        let _ = writeln!(
            m,
            "| {} | {} | {} | {} | {} |",
            r.name,
            num(&t["encode_chunks_per_s"]),
            num(&t["decode_chunks_per_s"]),
            num(&t["fit_or_load_s"]),
            num(&t["train_wall_s_total"])
        );
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fast(tokens: f64, mse: f64) -> VariantResult {
        let v = serde_json::json!({
            "name": format!("fast-{tokens}"), "family": "fast", "setting": null,
            "tokenizer": "t", "vocab_size": 1024, "code_len": null,
            "tokens_per_chunk": {"mean": tokens, "median": tokens, "p99": tokens, "min": tokens, "max": tokens},
            "bits_per_chunk": 0.0,
            "error": {"chunks": 1, "mse_norm_mean": mse, "mse_norm_median": mse, "mse_raw_mean": mse,
                      "mse_raw_median": mse, "max_abs_err_norm": 0.0, "max_abs_err_raw": 0.0},
            "decode_failures": 0, "decode_failure_rate": 0.0, "out_of_range_decodes": 0,
            "error_in_range": null,
            "robustness": {"corrupted": 0, "decoded": 0, "decoded_fraction": 0.0,
                           "out_of_range_decodes": 0, "error": null},
            "per_dim": []
        });
        serde_json::from_value(v).unwrap()
    }

    #[test]
    fn fast_is_interpolated_in_log_mse_between_its_neighbours() {
        let r = vec![fast(30.0, 1e-3), fast(10.0, 1e-1), fast(20.0, 1e-2)];
        // Halfway between 10 and 20 tokens in log space: sqrt(1e-1 * 1e-2).
        let m = fast_at_tokens(&r, 15.0).unwrap();
        assert!((m - (1e-1f64 * 1e-2).sqrt()).abs() < 1e-12, "{m}");
        assert!((fast_at_tokens(&r, 20.0).unwrap() - 1e-2).abs() < 1e-15);
        assert_eq!(fast_at_tokens(&r, 5.0), None);
        assert_eq!(fast_at_tokens(&r, 31.0), None);
    }
}
