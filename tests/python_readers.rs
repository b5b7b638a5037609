//! The trainer side reads our shards with pyarrow and polars, and an
//! independent numpy implementation agrees with our normalization and
//! statistics. Python comes from the venv the test command creates
//! (`PIPELINE_PYTHON`, default `.venv/bin/python`).

mod common;

use common::*;

fn python() -> std::path::PathBuf {
    let p = std::env::var_os("PIPELINE_PYTHON")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| repo().join(".venv/bin/python"));
    assert!(
        p.exists(),
        "{} not found: run scripts/test.sh (it creates the venv) or set PIPELINE_PYTHON",
        p.display()
    );
    p
}

fn check(out: &std::path::Path, raw: &std::path::Path, source: &str) {
    let o = std::process::Command::new(python())
        .arg(repo().join("tests/python/check_chunks.py"))
        .args([out.as_os_str(), raw.as_os_str()])
        .arg(source)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).starts_with("ok:"),
        "{}",
        text(&o)
    );
}

#[test]
fn pyarrow_polars_and_numpy_agree_on_g1() {
    let t = tempfile::tempdir().unwrap();
    let cfg = g1_config(t.path(), &g1(), 10, 1500);
    let out = t.path().join("o");
    let o = ingest(&cfg, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    check(&out, &g1(), "g1");
}

#[test]
fn pyarrow_polars_and_numpy_agree_on_so101_v3() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("o");
    let cfg = repo().join("configs/so101.toml");
    let o = ingest(&cfg, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    check(&out, &repo().join("data/lerobot-v30-so101"), "so101");
}
