//! `pipeline report recon` end to end on real G1 chunks with tiny models:
//! the numbers in report.json are present and consistent with what each
//! tokenizer can do (binning within its bin width, FAST at a high scale
//! near-lossless), the figures are valid PNG/SVG, a rerun reuses the trained
//! models, and report.json is byte-identical across worker counts.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;
use serde_json::Value;

const BINS: f64 = 256.0;
const HIGH_SCALE: f64 = 200.0;

fn write_config(dir: &Path, data: &Path, per_dim: &str) -> PathBuf {
    let cfg = format!(
        r#"
data = "{}"
val_fraction = 0.25
val_max_chunks = 96
fit_max_chunks = 1500
seed = 3
per_dim = [{per_dim}]

[fact]
code_lens = [2, 4]
checkpoint_every = 5

[fact.model]
code_bits = 8
d_model = 32
heads = 2
enc_layers = 1
dec_layers = 1
mlp_ratio = 2
time_freq_dim = 16
decode_steps = 3
decode_from_mean = true

[fact.train]
steps = 10
batch_size = 16
lr = 3e-3
warmup_steps = 2
seed = 7

[vq]
code_lens = [4]
checkpoint_every = 5

[vq.model]
code_bits = 8
d_model = 32
heads = 2
enc_layers = 1
dec_layers = 1
mlp_ratio = 2

[vq.train]
steps = 10
batch_size = 16
lr = 3e-3
warmup_steps = 2
seed = 7

[fast]
scales = [5.0, {HIGH_SCALE}]
vocab_size = 4096
min_frequency = 2
fast_plus = false

[binning]
bins = [{BINS}]
"#,
        data.display()
    );
    let p = dir.join("report.toml");
    std::fs::write(&p, cfg).unwrap();
    p
}

fn recon(cfg: &Path, out: &Path, workers: &str) -> std::process::Output {
    run(&[
        "report",
        "recon",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--workers",
        workers,
        "--no-progress",
    ])
}

fn result<'a>(report: &'a Value, name: &str) -> &'a Value {
    report["results"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["name"] == name)
        .unwrap_or_else(|| panic!("no result {name} in {report}"))
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn recon_report_end_to_end() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let icfg = g1_config(dir, &g1(), 8, 1000);
    let data = dir.join("chunks");
    let o = ingest(&icfg, &data, &[]);
    assert!(o.status.success(), "{}", text(&o));

    // A per_dim name that is not a variant is refused, naming the field.
    let bad = write_config(dir, &data, "\"fact-L3\"");
    let o = recon(&bad, &dir.join("bad"), "1");
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("`per_dim`"),
        "{}",
        text(&o)
    );

    let cfg = write_config(dir, &data, "\"fact-L4\", \"vq-L4\", \"binning-256\"");
    let out = dir.join("report");
    let o = recon(&cfg, &out, "2");
    assert!(o.status.success(), "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        stdout.contains("report.train: 3 units planned, 0 already done, 3 ran, 0 failed"),
        "{stdout}"
    );

    let bytes1 = std::fs::read(out.join("report.json")).unwrap();
    let report: Value = serde_json::from_slice(&bytes1).unwrap();
    assert_eq!(report["format"], "tokenizer-recon-report");
    assert_eq!(report["config"]["seed"], 3);
    assert!(
        report["config"].get("data").is_none(),
        "paths are not recorded"
    );
    // The Gaussian rate-distortion reference at every result's bits, as
    // numpy computes it from the same fitted chunks.
    let o = Command::new(python())
        .arg(repo().join("tests/python/check_gaussian_rd.py"))
        .arg(&data)
        .arg(out.join("report.json"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let points = report["gaussian_rd"]["points"].as_array().unwrap();
    assert_eq!(points.len(), report["results"].as_array().unwrap().len());
    let d = &report["data"];
    let manifest = std::fs::read(data.join("manifest.json")).unwrap();
    assert_eq!(
        d["manifest_xxh3"],
        format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&manifest))
    );
    assert_eq!(
        (d["horizon"].as_u64(), d["slots"].as_u64()),
        (Some(30), Some(49))
    );
    let val_n = d["val_chunks_used"].as_u64().unwrap() as usize;
    assert!(val_n > 0 && val_n <= 96, "{d}");
    assert!(d["val_episodes"].as_u64().unwrap() >= 1);
    assert_eq!(
        d["train_chunks"].as_u64().unwrap() + d["val_chunks"].as_u64().unwrap(),
        d["chunks"].as_u64().unwrap()
    );

    let names: Vec<&str> = report["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "fact-L2",
            "fact-L4",
            "vq-L4",
            "fast-s5-v4096",
            "fast-s200-v4096",
            "binning-256"
        ]
    );
    for r in report["results"].as_array().unwrap() {
        let name = r["name"].as_str().unwrap();
        let e = &r["error"];
        assert_eq!(e["chunks"].as_u64(), Some(val_n as u64), "{name}");
        for k in [
            "mse_norm_mean",
            "mse_norm_median",
            "mse_raw_mean",
            "mse_raw_median",
            "max_abs_err_norm",
            "max_abs_err_raw",
        ] {
            let v = f(&e[k]);
            assert!(v.is_finite() && v >= 0.0, "{name}.{k} = {v}");
        }
        assert!(f(&e["mse_norm_median"]) <= f(&e["max_abs_err_norm"]).powi(2));
        let tokens = &r["tokens_per_chunk"];
        assert!(f(&tokens["mean"]) > 0.0 && f(&tokens["p99"]) >= f(&tokens["median"]));
        let vocab = f(&r["vocab_size"]);
        let bits = f(&r["bits_per_chunk"]);
        assert!((bits - f(&tokens["mean"]) * vocab.log2()).abs() < 1e-6 * bits.max(1.0));
        // Failure accounting: counted and consistent with the rate.
        let fails = r["decode_failures"].as_u64().unwrap() as usize;
        assert!(fails <= val_n);
        assert!((f(&r["decode_failure_rate"]) - fails as f64 / val_n as f64).abs() < 1e-12);
        // Out-of-range decodes (FAST) are counted, and the in-range error
        // leaves out exactly them and the failures.
        let oor = r["out_of_range_decodes"].as_u64().unwrap() as usize;
        if fails + oor == 0 {
            assert!(r["error_in_range"].is_null(), "{name}: {r}");
        } else if fails + oor < val_n {
            let in_range = r["error_in_range"]["chunks"].as_u64().unwrap() as usize;
            assert_eq!(
                in_range,
                r["error"]["chunks"].as_u64().unwrap() as usize - fails - oor
            );
        }
        if !name.starts_with("fast") {
            assert_eq!(oor, 0, "{name}");
        }
        let rb = &r["robustness"];
        let (corr, dec) = (
            rb["corrupted"].as_u64().unwrap() as usize,
            rb["decoded"].as_u64().unwrap() as usize,
        );
        assert!(dec <= corr && corr <= val_n, "{name}: {rb}");
        assert!((f(&rb["decoded_fraction"]) - dec as f64 / corr.max(1) as f64).abs() < 1e-12);
        assert_eq!(rb["error"].is_null(), dec == 0, "{name}: {rb}");
        assert!(!r["per_dim"].as_array().unwrap().is_empty());
        let family = r["family"].as_str().unwrap();
        if family != "fast" {
            // Fixed-length codes always decode, corrupted or not.
            assert_eq!(fails, 0, "{name}");
            assert_eq!((corr, dec), (val_n, val_n), "{name}");
            assert_eq!(f(&tokens["min"]), f(&tokens["max"]), "{name}");
        }
    }
    // Fixed lengths are what they say.
    assert_eq!(result(&report, "fact-L2")["code_len"], 2);
    assert_eq!(f(&result(&report, "vq-L4")["bits_per_chunk"]), 32.0);
    assert!(result(&report, "vq-L4")["tokenizer"]
        .as_str()
        .unwrap()
        .starts_with("vq-L4-D8-"));
    // Binning: an in-range value is off by at most half a bin (1/bins in
    // [-1, 1]), so a dimension without values clipped beyond the q01/q99
    // range has MSE below (1/bins)^2 (uniform error: 1/(3 bins^2)). Clipping
    // touches ~2% of values, so some dimensions of these few episodes are
    // clean: the best one must meet the bound.
    let b = result(&report, "binning-256");
    let best = b["per_dim"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| f(&d["mse_norm"]))
        .fold(f64::INFINITY, f64::min);
    assert!(best <= (1.0 / BINS).powi(2), "{b}");
    for r in ["fact-L2", "fact-L4", "vq-L4"] {
        assert!(
            f(&b["error"]["mse_norm_mean"]) < f(&result(&report, r)["error"]["mse_norm_mean"]),
            "780 tokens of 8 bits reconstruct better than {r}"
        );
    }
    // One token per (timestep, active slot).
    let active = b["per_dim"].as_array().unwrap().len() as f64;
    assert_eq!(f(&b["tokens_per_chunk"]["max"]), 30.0 * active);
    // FAST at a high scale: rounding error only, at most half a step per
    // orthonormal DCT coefficient, so the typical chunk is within
    // (0.5/scale)^2 (uniform rounding: 1/(12 scale^2)) and the mean close.
    let hi = result(&report, "fast-s200-v4096");
    let bound = (0.5 / HIGH_SCALE).powi(2);
    assert_eq!(hi["decode_failures"], 0, "{hi}");
    assert!(f(&hi["error"]["mse_norm_median"]) <= bound, "{hi}");
    assert!(f(&hi["error"]["mse_norm_mean"]) <= 4.0 * bound, "{hi}");
    let lo = result(&report, "fast-s5-v4096");
    assert!(f(&lo["tokens_per_chunk"]["mean"]) < f(&hi["tokens_per_chunk"]["mean"]));
    assert!(f(&lo["error"]["mse_norm_mean"]) > f(&hi["error"]["mse_norm_mean"]));

    // Figures: PNG signature, SVG well-formed XML.
    for stem in ["mse_vs_tokens", "per_dim"] {
        let png = std::fs::read(out.join(format!("{stem}.png"))).unwrap();
        assert!(
            png.len() > 1000 && png.starts_with(b"\x89PNG\r\n\x1a\n"),
            "{stem}"
        );
        let svg = out.join(format!("{stem}.svg"));
        let o = Command::new(python())
            .args([
                "-c",
                "import sys, xml.etree.ElementTree as E; r = E.parse(sys.argv[1]).getroot(); assert r.tag.endswith('svg'), r.tag",
            ])
            .arg(&svg)
            .output()
            .unwrap();
        assert!(o.status.success(), "{stem}.svg: {}", text(&o));
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("| FACT (fact-L4) |")
            && md.contains("model hub")
            && md.contains("a reference, not a floor"),
        "{md}"
    );
    let timings: Value =
        serde_json::from_slice(&std::fs::read(out.join("timings.json")).unwrap()).unwrap();
    assert!(f(&timings["variants"]["fact-L4"]["encode_chunks_per_s"]) > 0.0);

    // Rerun with another worker count: no training, identical report.json.
    let model = out.join("models/fact-L4/model.safetensors");
    let train_report = out.join("models/fact-L4/train_report.json");
    let (m1, t1) = (
        std::fs::metadata(&model).unwrap().modified().unwrap(),
        std::fs::read(&train_report).unwrap(),
    );
    let o = recon(&cfg, &out, "1");
    assert!(o.status.success(), "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        stdout.contains("report.train: 3 units planned, 3 already done, 0 ran, 0 failed"),
        "{stdout}"
    );
    assert_eq!(std::fs::read(out.join("report.json")).unwrap(), bytes1);
    assert_eq!(std::fs::metadata(&model).unwrap().modified().unwrap(), m1);
    assert_eq!(std::fs::read(&train_report).unwrap(), t1);

    // Without the job folder the units run again, but each finds its
    // finished train-tokenizer run and trains nothing.
    std::fs::remove_dir_all(out.join("_jobs")).unwrap();
    let o = recon(&cfg, &out, "2");
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(std::fs::read(&train_report).unwrap(), t1);
    assert_eq!(std::fs::metadata(&model).unwrap().modified().unwrap(), m1);
    assert_eq!(std::fs::read(out.join("report.json")).unwrap(), bytes1);
}
