//! `pipeline query`: SQL over shard datasets, against Python polars running
//! the same SQL over the same shard files (a separate implementation,
//! reading the files through its own Parquet reader).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

fn golden(name: &str) -> PathBuf {
    repo().join("tests/data/golden").join(name)
}

const ORACLE: &str = r#"
import json, sys
import polars as pl
sql, tables = sys.argv[1], sys.argv[2:]
ctx = pl.SQLContext()
for t in tables:
    name, d = t.split("=", 1)
    m = json.load(open(d + "/manifest.json"))
    ctx.register(name, pl.scan_parquet([d + "/" + s["file"] for s in m["shards"]]))
for row in ctx.execute(sql).collect().to_dicts():
    print(json.dumps(row))
"#;

/// Rows from `pipeline query --format jsonl` and from Python polars.
fn both(
    dir: &Path,
    extra: &[(&str, PathBuf)],
    sql: &str,
) -> (Vec<serde_json::Value>, Vec<serde_json::Value>) {
    let mut args = vec![
        "query".to_string(),
        dir.display().to_string(),
        sql.to_string(),
        "--format".into(),
        "jsonl".into(),
    ];
    let kind = serde_json::from_slice::<serde_json::Value>(
        &std::fs::read(dir.join("manifest.json")).unwrap(),
    )
    .unwrap()["kind"]
        .as_str()
        .unwrap()
        .to_string();
    let mut tables = vec![
        format!("data={}", dir.display()),
        format!("{kind}={}", dir.display()),
    ];
    for (n, d) in extra {
        args.push("--table".into());
        args.push(format!("{n}={}", d.display()));
        tables.push(format!("{n}={}", d.display()));
    }
    let argv: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = run(&argv);
    assert!(o.status.success(), "{}", text(&o));
    let py = Command::new(python())
        .args(["-c", ORACLE, sql])
        .args(&tables)
        .output()
        .unwrap();
    assert!(py.status.success(), "{}", text(&py));
    let rows = |b: &[u8]| -> Vec<serde_json::Value> {
        String::from_utf8_lossy(b)
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    (rows(&o.stdout), rows(&py.stdout))
}

#[test]
fn counts_per_embodiment_and_episode_match_python_polars() {
    let d = golden("action_chunks_v1_h30");
    let sql = "SELECT embodiment, COUNT(*) AS chunks, COUNT(DISTINCT episode_index) AS episodes \
               FROM data GROUP BY embodiment ORDER BY embodiment";
    let (ours, theirs) = both(&d, &[], sql);
    assert!(!ours.is_empty());
    assert_eq!(ours, theirs);
    // The row count is the manifest's.
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("manifest.json")).unwrap()).unwrap();
    let total: u64 = ours.iter().map(|r| r["chunks"].as_u64().unwrap()).sum();
    assert_eq!(total, m["total_rows"].as_u64().unwrap());

    let sql = "SELECT episode_index, COUNT(*) AS chunks, MIN(start_frame) AS first, \
               MAX(timestamp) AS last_t FROM action_chunks GROUP BY episode_index ORDER BY episode_index";
    let (ours, theirs) = both(&d, &[], sql);
    assert!(!ours.is_empty());
    assert_eq!(ours, theirs);
}

#[test]
fn code_usage_and_joins_match_python_polars() {
    let codes = golden("action_codes_v1");
    let sql = "SELECT code, COUNT(*) AS n FROM (SELECT UNNEST(codes) AS code FROM data) \
               GROUP BY code ORDER BY n DESC, code LIMIT 10";
    let (ours, theirs) = both(&codes, &[], sql);
    assert_eq!(ours.len(), 10);
    assert_eq!(ours, theirs);
    let sql = "SELECT d.embodiment, COUNT(*) AS n, MAX(c.fps) AS fps FROM data d JOIN chunks c \
               ON d.episode_index = c.episode_index AND d.start_frame = c.start_frame \
               GROUP BY d.embodiment ORDER BY d.embodiment";
    let (ours, theirs) = both(&codes, &[("chunks", golden("action_chunks_v1_h30"))], sql);
    assert!(!ours.is_empty());
    assert_eq!(ours, theirs);
}

#[test]
fn bad_sql_and_non_datasets_are_refused_by_name() {
    let o = run(&[
        "query",
        golden("action_codes_v1").to_str().unwrap(),
        "SELECT nope FROM data",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("query:") && text(&o).contains("nope"),
        "{}",
        text(&o)
    );
    let t = tempfile::tempdir().unwrap();
    let o = run(&["query", t.path().to_str().unwrap(), "SELECT 1"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("manifest.json"), "{}", text(&o));
}
