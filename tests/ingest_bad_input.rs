//! Damaged inputs: each bad episode fails its own unit with an error naming
//! the file, the episode and the reason; good episodes are still ingested and
//! the exit code says the run was partial.

mod common;

use std::path::Path;
use std::sync::Arc;

use arrow_array::{Array, ArrayRef, FixedSizeListArray, Float32Array, RecordBatch};
use arrow_schema::{DataType, Field};
use common::*;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;

fn episode_path(root: &Path, ep: usize) -> std::path::PathBuf {
    root.join(format!("data/chunk-000/episode_{ep:06}.parquet"))
}

/// Rewrite one episode file with the real parquet writer after `edit`
/// changes its columns (action values, timestamps, or the whole batch).
fn rewrite(path: &Path, edit: impl Fn(RecordBatch) -> RecordBatch) {
    let file = std::fs::File::open(path).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<RecordBatch> = reader.map(|b| b.unwrap()).collect();
    let schema = batches[0].schema();
    let batch = arrow_select::concat::concat_batches(&schema, &batches).unwrap();
    let batch = edit(batch);
    let out = std::fs::File::create(path).unwrap();
    let mut w = ArrowWriter::try_new(out, batch.schema(), None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

fn replace_column(b: &RecordBatch, name: &str, col: ArrayRef) -> RecordBatch {
    let schema = b.schema();
    let idx = schema.index_of(name).unwrap();
    let mut fields: Vec<Field> = schema.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields[idx] = Field::new(name, col.data_type().clone(), true);
    let mut cols = b.columns().to_vec();
    cols[idx] = col;
    RecordBatch::try_new(Arc::new(arrow_schema::Schema::new(fields)), cols).unwrap()
}

fn action_values(b: &RecordBatch) -> (Vec<f32>, usize) {
    let l = b
        .column_by_name("action")
        .unwrap()
        .as_any()
        .downcast_ref::<FixedSizeListArray>()
        .unwrap();
    let v = l.values().as_any().downcast_ref::<Float32Array>().unwrap();
    (v.values().to_vec(), l.value_length() as usize)
}

fn fixed_list(values: Vec<f32>, dim: usize) -> ArrayRef {
    Arc::new(
        FixedSizeListArray::try_new(
            Arc::new(Field::new("element", DataType::Float32, true)),
            dim as i32,
            Arc::new(Float32Array::from(values)),
            None,
        )
        .unwrap(),
    )
}

fn damaged_copy(dir: &Path, episodes: usize) -> std::path::PathBuf {
    let root = dir.join("g1");
    std::fs::create_dir_all(root.join("data/chunk-000")).unwrap();
    copy_tree(&g1().join("meta"), &root.join("meta"));
    let jsonl = std::fs::read_to_string(root.join("meta/episodes.jsonl")).unwrap();
    let kept: Vec<&str> = jsonl.lines().take(episodes).collect();
    std::fs::write(root.join("meta/episodes.jsonl"), kept.join("\n") + "\n").unwrap();
    for ep in 0..episodes {
        std::fs::copy(episode_path(&g1(), ep), episode_path(&root, ep)).unwrap();
        let p = episode_path(&root, ep);
        let mut perm = std::fs::metadata(&p).unwrap().permissions();
        #[allow(clippy::permissions_set_readonly_false)]
        perm.set_readonly(false);
        std::fs::set_permissions(&p, perm).unwrap();
    }
    root
}

#[test]
fn bad_episodes_fail_alone_and_good_ones_land() {
    let t = tempfile::tempdir().unwrap();
    let root = damaged_copy(t.path(), 8);
    // 1: missing file. 2: truncated file. 3: NaN. 4: timestamps go backwards.
    // 5: 25 values per frame instead of 26. 6: no rows at all.
    std::fs::remove_file(episode_path(&root, 1)).unwrap();
    let p2 = episode_path(&root, 2);
    let b = std::fs::read(&p2).unwrap();
    std::fs::write(&p2, &b[..b.len() / 2]).unwrap();
    rewrite(&episode_path(&root, 3), |b| {
        let (mut v, dim) = action_values(&b);
        v[10 * dim + 4] = f32::NAN;
        replace_column(&b, "action", fixed_list(v, dim))
    });
    rewrite(&episode_path(&root, 4), |b| {
        let ts = b
            .column_by_name("timestamp")
            .unwrap()
            .as_any()
            .downcast_ref::<Float32Array>()
            .unwrap();
        let mut v = ts.values().to_vec();
        v[20] = v[18];
        replace_column(&b, "timestamp", Arc::new(Float32Array::from(v)))
    });
    rewrite(&episode_path(&root, 5), |b| {
        let (v, dim) = action_values(&b);
        let short: Vec<f32> = v.chunks(dim).flat_map(|r| r[..dim - 1].to_vec()).collect();
        replace_column(&b, "action", fixed_list(short, dim - 1))
    });
    rewrite(&episode_path(&root, 6), |b| b.slice(0, 0));

    let cfg = g1_config(t.path(), &root, 100, 1);
    let out = t.path().join("out");
    let o = ingest(&cfg, &out, &[]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "partial failure exit code\n{}",
        text(&o)
    );
    let s = String::from_utf8_lossy(&o.stdout).to_string();
    let expect = [
        ("episode_000001.parquet", "No such file"),
        ("episode_000002.parquet", "parquet"),
        ("episode 3, frame 10", "action dimension 4 is NaN"),
        ("episode 4, frame 20", "not strictly increasing"),
        ("episode_000005.parquet", "25 values per frame, expected 26"),
        ("episode 6", "no rows for this episode"),
    ];
    for (what, why) in expect {
        assert!(
            s.lines()
                .any(|l| l.contains("FAILED") && l.contains(what) && l.contains(why)),
            "no failure line with {what:?} and {why:?} in\n{s}"
        );
    }
    // The good episodes (0 and 7) form a complete, verifiable dataset.
    let m = shards::Manifest::load(&out).unwrap();
    assert_eq!(m.attrs["episodes"], 2);
    assert_eq!(m.attrs["failed_units"].as_array().unwrap().len(), 6);
    let frames: u64 = [0usize, 7]
        .iter()
        .map(|&e| {
            let f = std::fs::File::open(episode_path(&root, e)).unwrap();
            ParquetRecordBatchReaderBuilder::try_new(f)
                .unwrap()
                .metadata()
                .file_metadata()
                .num_rows() as u64
        })
        .sum();
    assert_eq!(m.total_rows, frames);
    let v = run(&["shards", "verify", out.to_str().unwrap()]);
    assert!(v.status.success(), "{}", text(&v));
    let st = run(&["jobs", "status", out.to_str().unwrap()]);
    assert_eq!(st.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&st.stdout).contains("6 failed"));

    // Repair one episode: only the failed units run again, and it lands.
    std::fs::copy(episode_path(&g1(), 1), episode_path(&root, 1)).unwrap();
    let o = ingest(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let m = shards::Manifest::load(&out).unwrap();
    assert_eq!(m.attrs["episodes"], 3);
    assert!(String::from_utf8_lossy(&o.stdout).contains("2 already done"));
}

#[test]
fn broken_metadata_is_a_clear_fatal_error() {
    let t = tempfile::tempdir().unwrap();
    let root = damaged_copy(t.path(), 2);
    std::fs::write(
        root.join("meta/info.json"),
        "{\"codebase_version\": \"v2.1\", \"fps\": ",
    )
    .unwrap();
    let cfg = g1_config(t.path(), &root, 100, 1000);
    let out = t.path().join("out");
    let o = ingest(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("meta/info.json") && e.contains("malformed JSON"),
        "{e}"
    );
    assert!(!out.join("manifest.json").exists());

    std::fs::remove_file(root.join("meta/info.json")).unwrap();
    let o = ingest(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("meta/info.json"));
}

#[test]
fn config_errors_name_the_field() {
    let t = tempfile::tempdir().unwrap();
    let cfg = g1_config(t.path(), &g1(), 2, 1000);
    let text_cfg = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("\"right_hand.0-5\"", "\"right_hand.0-4\"");
    std::fs::write(&cfg, text_cfg).unwrap();
    let o = run(&[
        "ingest",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        "/nonexistent/x",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("slots.action") && e.contains("maps 25 dimensions") && e.contains("26"),
        "{e}"
    );
}

#[test]
fn validate_names_every_damaged_episode_and_checks_the_rest() {
    let t = tempfile::tempdir().unwrap();
    let root = damaged_copy(t.path(), 6);
    std::fs::remove_file(episode_path(&root, 1)).unwrap();
    rewrite(&episode_path(&root, 3), |b| {
        let (mut v, dim) = action_values(&b);
        v[10 * dim + 4] = f32::NAN;
        replace_column(&b, "action", fixed_list(v, dim))
    });
    let cfg = g1_config(t.path(), &root, 100, 1);
    let json = t.path().join("validate.json");
    let o = run(&[
        "validate",
        "--config",
        cfg.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "errors exit 1\n{}", text(&o));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(r["sources"][0]["episodes"], 6);
    assert_eq!(r["sources"][0]["episodes_read"], 4, "{}", r["sources"]);
    let reads: Vec<&serde_json::Value> = r["findings"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["check"] == "read")
        .collect();
    assert_eq!(reads.len(), 2, "{reads:?}");
    assert_eq!(reads[0]["episode"], 1);
    // The missing file is named in `file`, the reason in `message`.
    assert!(reads[0]["file"]
        .as_str()
        .unwrap()
        .ends_with("episode_000001.parquet"));
    assert!(!reads[0]["message"].as_str().unwrap().is_empty());
    assert_eq!(reads[1]["episode"], 3);
    assert_eq!(reads[1]["frame"], 10);
    assert_eq!(reads[1]["message"], "action dimension 4 is NaN");
    assert!(reads[1]["file"]
        .as_str()
        .unwrap()
        .ends_with("episode_000003.parquet"));
    // The summary names them too, and nothing was written.
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        s.contains("episode 3, frame 10: action dimension 4 is NaN"),
        "{s}"
    );
    assert!(!t.path().join("out").exists());
}
