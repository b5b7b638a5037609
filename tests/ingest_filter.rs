//! `[filter]` in the ingest config: episodes left out by their metadata
//! before any pass reads them, each listed with its reason, and absent from
//! the chunks and the statistics.

mod common;

use std::collections::BTreeSet;

use common::*;
use records::KindAttrs;

#[test]
fn filtered_episodes_are_listed_and_never_ingested() {
    let t = tempfile::tempdir().unwrap();
    let cfg = g1_config(t.path(), &g1(), 8, 1000);
    let mut toml_text = std::fs::read_to_string(&cfg).unwrap();
    toml_text.push_str("\n[filter]\nmin_frames = 400\nexclude = [\"g1/0\"]\n");
    std::fs::write(&cfg, toml_text).unwrap();
    let out = t.path().join("out");
    let o = ingest(&cfg, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));

    // Expected from the dataset's own metadata: episode 0 excluded, every
    // other of the first 8 with fewer than 400 frames too short.
    let jsonl = std::fs::read_to_string(g1().join("meta/episodes.jsonl")).unwrap();
    let lengths: Vec<(i64, u64)> = jsonl
        .lines()
        .take(8)
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (
                v["episode_index"].as_i64().unwrap(),
                v["length"].as_u64().unwrap(),
            )
        })
        .collect();
    let short: Vec<i64> = lengths
        .iter()
        .filter(|(e, n)| *e != 0 && *n < 400)
        .map(|(e, _)| *e)
        .collect();
    assert!(!short.is_empty());
    let d = records::ChunkAttrs::open(&out).unwrap();
    let dropped: Vec<(i64, String)> = d
        .attrs
        .dropped_episodes
        .iter()
        .map(|v| {
            (
                v["episode"].as_i64().unwrap(),
                v["reason"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    assert_eq!(dropped[0], (0, "excluded (filter.exclude)".to_string()));
    let too_short: Vec<i64> = dropped[1..].iter().map(|d| d.0).collect();
    assert_eq!(too_short, short);
    assert!(dropped[1].1.starts_with("too short:"), "{dropped:?}");
    // The chunks hold exactly the kept episodes, and their frames.
    let kept: BTreeSet<i64> = lengths
        .iter()
        .map(|l| l.0)
        .filter(|e| *e != 0 && !short.contains(e))
        .collect();
    assert_eq!(d.attrs.episodes as usize, kept.len());
    let frames: u64 = lengths
        .iter()
        .filter(|l| kept.contains(&l.0))
        .map(|l| l.1)
        .sum();
    assert_eq!(d.attrs.frames, frames);
    let o = run(&[
        "query",
        out.to_str().unwrap(),
        "SELECT DISTINCT episode_index FROM data ORDER BY episode_index",
        "--format",
        "jsonl",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let seen: BTreeSet<i64> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["episode_index"]
                .as_i64()
                .unwrap()
        })
        .collect();
    assert_eq!(seen, kept);
    // The statistics count only the kept frames.
    let stats = records::StatsFile::load(&out.join(records::STATS_FILE)).unwrap();
    let e = stats.embodiments.values().next().unwrap();
    assert_eq!(e.action[0].stats.count, frames);

    // A filter naming no source is refused by field.
    let bad = t.path().join("bad.toml");
    let bad_text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("g1/0", "h1/0");
    std::fs::write(&bad, bad_text).unwrap();
    let o = ingest(&bad, &t.path().join("bad-out"), &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("filter.exclude[0]"), "{}", text(&o));
}

/// Runs `tests/python/quality_reference.py` with `args`; its stdout.
fn quality_reference(args: &[&str]) -> String {
    let o = std::process::Command::new(python())
        .arg(repo().join("tests/python/quality_reference.py"))
        .args(args)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    String::from_utf8_lossy(&o.stdout).trim().to_string()
}

#[test]
fn data_rules_drop_exactly_what_the_raw_data_shows() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path().join("g1-damaged");
    quality_reference(&["make", g1().to_str().unwrap(), root.to_str().unwrap(), "8"]);
    let cfg = g1_config(t.path(), &root, 8, 1000);
    let mut toml_text = std::fs::read_to_string(&cfg).unwrap();
    toml_text.push_str(
        "\n[filter]\nmax_idle_fraction = 0.5\ndrop_non_finite = true\ndrop_gaps = true\n\
         drop_duplicates = true\n\n[quality]\nidle_tolerance = 0.001\n",
    );
    std::fs::write(&cfg, toml_text).unwrap();
    let out = t.path().join("out");
    let o = ingest(&cfg, &out, &["--workers", "2"]);
    assert!(o.status.success(), "{}", text(&o));

    // numpy's reading of the same files: every measure, and the drops.
    let quality = out.join(records::QUALITY_FILE);
    let expected = quality_reference(&[
        "check",
        root.to_str().unwrap(),
        quality.to_str().unwrap(),
        "0.001",
        "1.5",
        "0.5",
    ]);
    let expected: Vec<(i64, String)> = serde_json::from_str(&expected).unwrap();
    let rules: Vec<(i64, &str)> = expected.iter().map(|(e, r)| (*e, r.as_str())).collect();
    assert_eq!(
        rules,
        [
            (2, "non-finite"),
            (3, "gaps"),
            (4, "idle"),
            (5, "duplicate of g1/1")
        ]
    );
    let d = records::ChunkAttrs::open(&out).unwrap();
    let listed: Vec<i64> = d
        .attrs
        .dropped_episodes
        .iter()
        .map(|v| v["episode"].as_i64().unwrap())
        .collect();
    assert_eq!(listed, [2, 3, 4, 5]);
    let q = d.attrs.quality.as_ref().expect("attrs.quality");
    let (_, xxh3) = shards::fsio::file_xxh3(&quality).unwrap();
    assert_eq!(
        (q.file.as_str(), q.xxh3.as_str()),
        ("quality.json", xxh3.as_str())
    );

    // The chunks and the statistics hold the other four episodes only.
    let jsonl = std::fs::read_to_string(root.join("meta/episodes.jsonl")).unwrap();
    let kept_frames: u64 = jsonl
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let e = v["episode_index"].as_i64().unwrap();
            (!listed.contains(&e)).then(|| v["length"].as_u64().unwrap())
        })
        .sum();
    assert_eq!((d.attrs.episodes, d.attrs.frames), (4, kept_frames));
    let stats = records::StatsFile::load(&out.join(records::STATS_FILE)).unwrap();
    let e = stats.embodiments.values().next().unwrap();
    assert_eq!(e.action[0].stats.count, kept_frames);

    // Without drop_non_finite the NaN episode fails its unit, as before;
    // the quality record still names it.
    let strict = t.path().join("strict.toml");
    let text_strict = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("drop_non_finite = true\n", "");
    std::fs::write(&strict, text_strict).unwrap();
    let out2 = t.path().join("out-strict");
    let o = ingest(&strict, &out2, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("action dimension 4 is NaN"),
        "{}",
        text(&o)
    );
    let qf = records::QualityFile::load(&out2.join(records::QUALITY_FILE)).unwrap();
    let nan = qf.episodes.iter().find(|e| e.episode == 2).unwrap();
    assert_eq!(
        nan.non_finite.as_deref(),
        Some("action dimension 4 is NaN at frame 10")
    );
    assert!(nan.dropped.is_none());
}
