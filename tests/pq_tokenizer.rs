//! `pipeline fit-tokenizer` (PCA+PQ) through the binary on real G1 chunks:
//! its mean, axes and codebooks checked against numpy
//! (tests/python/check_pq.py), `eval-tokenizer`'s MSE recomputed by the
//! numpy encoder and decoder of the Python package, `pipeline tokenize` and
//! `pipeline decode` with the model against the same numpy coder,
//! byte-identical model files for any thread count, every code and every
//! one-token corruption decoding, and a fit the data cannot support refused
//! by name.

mod common;

use std::path::Path;
use std::process::Command;

use common::*;
use serde_json::Value;

fn ok(o: &std::process::Output) {
    assert!(o.status.success(), "{}", text(o));
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `eval-tokenizer --split all` of `model` on `chunks`, its JSON parsed.
fn eval_all(model: &Path, chunks: &Path, json: &Path) -> Value {
    ok(&run(&[
        "eval-tokenizer",
        "--model",
        s(model),
        "--data",
        s(chunks),
        "--split",
        "all",
        "--json",
        s(json),
    ]));
    serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap()
}

/// Fits on every episode (val and test fractions 0).
fn fit(chunks: &Path, out: &Path, threads: &str, codebook: &str) -> std::process::Output {
    let mut c = pipeline();
    c.env("RAYON_NUM_THREADS", threads).args([
        "fit-tokenizer",
        "--data",
        s(chunks),
        "--out",
        s(out),
        "--tokens",
        "4",
        "--codebook",
        codebook,
        "--coefficients",
        "24",
        "--iterations",
        "300",
        "--val-fraction",
        "0",
        "--test-fraction",
        "0",
    ]);
    c.output().unwrap()
}

/// The first `episodes` G1 episodes ingested into `TMP/chunks`.
fn g1_chunks(episodes: usize) -> (tempfile::TempDir, std::path::PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let chunks = tmp.path().join("chunks");
    ok(&ingest(
        &g1_config(tmp.path(), &g1(), episodes, 4096),
        &chunks,
        &[],
    ));
    (tmp, chunks)
}

#[test]
fn pq_fit_matches_numpy_and_is_thread_independent() {
    let (tmp, chunks) = g1_chunks(12);
    let dir = tmp.path();
    let model = dir.join("pq");
    ok(&fit(&chunks, &model, "1", "64"));
    let other = dir.join("pq-3");
    ok(&fit(&chunks, &other, "3", "64"));
    for f in ["pq.json", "pq.safetensors", "run.json", "stats.json"] {
        assert_eq!(
            std::fs::read(model.join(f)).unwrap(),
            std::fs::read(other.join(f)).unwrap(),
            "{f} differs between 1 and 3 threads"
        );
    }
    let json = dir.join("eval.json");
    let ev = eval_all(&model, &chunks, &json);
    let r = &ev["result"];
    assert_eq!(r["family"], "pq", "{r}");
    assert_eq!(r["vocab_size"], 64);
    assert_eq!(r["tokens_per_chunk"]["mean"], 4.0);
    assert_eq!(r["decode_failures"], 0);
    assert_eq!(
        r["robustness"]["decoded_fraction"], 1.0,
        "{}",
        r["robustness"]
    );
    let codes = dir.join("codes");
    ok(&run(&[
        "tokenize",
        "--model",
        s(&model),
        "--data",
        s(&chunks),
        "--out",
        s(&codes),
        "--no-progress",
    ]));
    let m: Value =
        serde_json::from_slice(&std::fs::read(codes.join("manifest.json")).unwrap()).unwrap();
    let a = &m["attrs"];
    assert_eq!(
        (&a["code_len"], &a["vocab"], &a["code_bits"]),
        (&4.into(), &64.into(), &6.into())
    );
    assert_eq!(a["tokenizer"], r["tokenizer"]);
    let decode = |out: &Path, extra: &str| {
        let args = [
            "decode",
            "--model",
            s(&model),
            "--codes",
            s(&codes),
            "--out",
            s(out),
        ];
        let extra: Vec<&str> = extra.split_whitespace().collect();
        run(&[&args[..], &extra[..]].concat())
    };
    let decoded = dir.join("decoded");
    ok(&decode(&decoded, "--no-progress"));
    let o = decode(&dir.join("d2"), "--steps 4");
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("apply to FACT"),
        "{}",
        text(&o)
    );
    let o = Command::new(python())
        .arg(repo().join("tests/python/check_pq.py"))
        .args([&model, &chunks, &json, &codes, &decoded])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    eprintln!("{}", String::from_utf8_lossy(&o.stdout));
}

#[test]
fn pq_fit_refuses_more_entries_than_chunks() {
    let (tmp, chunks) = g1_chunks(1);
    let dir = tmp.path();
    let o = fit(&chunks, &dir.join("pq"), "1", "60000");
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(chunks.to_str().unwrap()) && err.contains("60000-entry codebook"),
        "{err}"
    );
    assert!(!dir.join("pq").join("pq.json").exists());
}

/// The shipped PCA+PQ models: their files match SHA256SUMS (sha256sum, not
/// our hashing), and each one still opens, encodes G1 chunks (the
/// multi-embodiment one through its union of slots) and decodes every code.
#[test]
fn shipped_pq_models_match_their_checksums() {
    let tmp = tempfile::tempdir().unwrap();
    let chunks = tmp.path().join("chunks");
    ok(&ingest(
        &g1_config(tmp.path(), &g1(), 2, 4096),
        &chunks,
        &[],
    ));
    for (name, l) in [
        ("pq-g1-L4", 4),
        ("pq-g1-L8", 8),
        ("pq-g1-L16", 16),
        ("pq-multi-L16", 16),
    ] {
        let model = repo().join("models").join(name);
        let sums = Command::new("sha256sum")
            .args(["--check", "--strict", "SHA256SUMS"])
            .current_dir(&model)
            .output()
            .unwrap();
        ok(&sums);
        let ev = eval_all(
            &model,
            &chunks,
            &tmp.path().join(format!("eval-{name}.json")),
        );
        assert_eq!(ev["result"]["code_len"], l);
        assert_eq!(ev["result"]["decode_failures"], 0);
        assert_eq!(ev["result"]["robustness"]["decoded_fraction"], 1.0);
    }
}
