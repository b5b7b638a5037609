//! Frozen datasets and files (tests/data/golden, each made once by its
//! make.sh, README.md lists them) must stay readable, bit for bit, by every
//! later build: action chunks (shard format v1 with stats v1 and v2),
//! action codes, decoded actions, vqa (ingested and embodied templates),
//! mixed samples, the mix cursor, the FACT checkpoint config and the FAST
//! tokenizer files. Each is opened with today's typed reader and compared
//! with an expectation written by pyarrow / json (`dump_expected.py`), and
//! today's command on the same frozen input must still write the same
//! records (wall-clock fields aside: the formats here hold none).

mod common;

use arrow_array::{
    Array, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, ListArray,
    RecordBatch, StringArray, StructArray,
};
use common::*;
use records::KindAttrs;
use shards::{OpenOptions, RecordKind, ShardDataset};

/// The golden folder today's ingest must reproduce.
const NEWEST: &str = "action_chunks_v1_stats_v2";

fn golden_dir(name: &str) -> std::path::PathBuf {
    golden_root().join(name)
}

fn col<'a, T: 'static>(b: &'a RecordBatch, name: &str) -> &'a T {
    b.column_by_name(name)
        .unwrap()
        .as_any()
        .downcast_ref::<T>()
        .unwrap()
}

fn f32_row(b: &RecordBatch, name: &str, r: usize) -> Vec<f32> {
    let l = col::<FixedSizeListArray>(b, name).value(r);
    l.as_any()
        .downcast_ref::<Float32Array>()
        .unwrap()
        .values()
        .to_vec()
}

#[test]
fn golden_v1_still_reads_with_the_same_content() {
    check_golden("action_chunks_v1", 1, 8);
}

#[test]
fn golden_v1_stats_v2_still_reads_with_the_same_content() {
    check_golden("action_chunks_v1_stats_v2", 2, 8);
}

#[test]
fn golden_v1_h30_still_reads_with_the_same_content() {
    check_golden("action_chunks_v1_h30", 2, 30);
}

/// Open a golden folder with today's reader and compare it with the
/// pyarrow-written expectation beside it; its `stats.json` must load as
/// `stats_version`, its chunks have horizon `horizon`.
fn check_golden(name: &str, stats_version: u32, horizon: usize) {
    let stats = ingest::StatsFile::load(&golden_dir(name).join("stats.json")).unwrap();
    assert_eq!(stats.version, stats_version);
    let ds = ShardDataset::open_with(
        &golden_dir(name),
        OpenOptions {
            verify: true,
            expect_kind: Some(RecordKind::ActionChunks),
        },
    )
    .unwrap();
    assert_eq!(
        ds.manifest().schema_fingerprint,
        shards::schema_fingerprint(&ingest::chunk_schema(horizon)),
        "the chunk schema changed: bump the format version and add a new golden folder"
    );
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join(format!("tests/data/golden/{name}.expected.json")))
            .unwrap(),
    )
    .unwrap();
    assert_eq!(ds.len(), expected["total_rows"].as_u64().unwrap());
    assert_eq!(
        ds.manifest().shards.len() as u64,
        expected["shards"].as_u64().unwrap()
    );
    let mut keys = Vec::new();
    for b in ds.iter() {
        let b = b.unwrap();
        let ep = col::<Int64Array>(&b, "episode_index");
        let st = col::<Int64Array>(&b, "start_frame");
        for r in 0..b.num_rows() {
            keys.push(serde_json::json!([ep.value(r), st.value(r)]));
        }
    }
    assert_eq!(serde_json::Value::Array(keys), expected["keys"]);
    for (idx, want) in expected["rows"].as_object().unwrap() {
        let b = ds.row(idx.parse().unwrap()).unwrap();
        assert_eq!(
            col::<Int64Array>(&b, "start_frame").value(0),
            want["start_frame"].as_i64().unwrap()
        );
        let as_f32 = |v: &serde_json::Value| -> Vec<f32> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect()
        };
        assert_eq!(
            f32_row(&b, "actions", 0),
            as_f32(&want["actions"]),
            "row {idx} actions"
        );
        assert_eq!(
            f32_row(&b, "state", 0),
            as_f32(&want["state"]),
            "row {idx} state"
        );
        let valid = col::<FixedSizeListArray>(&b, "action_valid").value(0);
        let valid: Vec<bool> = valid
            .as_any()
            .downcast_ref::<BooleanArray>()
            .unwrap()
            .iter()
            .map(|v| v.unwrap())
            .collect();
        let want_valid: Vec<bool> = want["action_valid"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_bool().unwrap())
            .collect();
        assert_eq!(valid, want_valid);
        assert_eq!(
            col::<StringArray>(&b, "instruction").value(0),
            want["instruction"].as_str().unwrap()
        );
        let video = col::<ListArray>(&b, "video").value(0);
        let video = video.as_any().downcast_ref::<StructArray>().unwrap();
        let wv = want["video"].as_array().unwrap();
        assert_eq!(video.len(), wv.len());
        for (i, w) in wv.iter().enumerate() {
            let cam = video
                .column(0)
                .as_any()
                .downcast_ref::<StringArray>()
                .unwrap()
                .value(i);
            let fi = video
                .column(2)
                .as_any()
                .downcast_ref::<Int64Array>()
                .unwrap()
                .value(i);
            let ts = video
                .column(3)
                .as_any()
                .downcast_ref::<Float64Array>()
                .unwrap()
                .value(i);
            assert_eq!(cam, w["camera"].as_str().unwrap());
            assert_eq!(fi, w["frame_index"].as_i64().unwrap());
            assert_eq!(ts, w["timestamp"].as_f64().unwrap());
        }
    }
}

#[test]
fn todays_ingest_reproduces_the_golden_records() {
    check_reingest("golden.toml", NEWEST);
}

#[test]
fn todays_ingest_reproduces_the_h30_golden_records() {
    check_reingest("golden-h30.toml", "action_chunks_v1_h30");
}

/// Today's ingest of `config` must write the records, attrs and
/// `stats.json` bytes of the golden folder `name`.
fn check_reingest(config: &str, name: &str) {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("o");
    let o = ingest(&golden_root().join(config), &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(golden_dir(name).join("stats.json").exists());
    assert_same_records(name, &out);
}

// ---------------------------------------------------------------------------
// Derived record kinds and versioned files. Their folders were made by
// `make.sh KIND VERSION` inside tests/data/golden with relative paths, so
// the re-runs below run there too and must write identical attrs.

/// The model the codes and decoded goldens were made with, relative to
/// tests/data/golden (as make.sh names it).
const MODEL: &str = "../../../models/fact-multi-L16";

fn golden_root() -> std::path::PathBuf {
    repo().join("tests/data/golden")
}

fn expected(name: &str) -> serde_json::Value {
    let p = golden_root().join(format!("{name}.expected.json"));
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap()
}

/// `pipeline ARGS...` run inside tests/data/golden.
fn run_in_golden(args: &[&str]) -> std::process::Output {
    let o = pipeline()
        .current_dir(golden_root())
        .args(args)
        .output()
        .expect("pipeline runs");
    assert!(o.status.success(), "pipeline {args:?}: {}", text(&o));
    o
}

fn all_rows(d: &ShardDataset) -> RecordBatch {
    let v: Vec<RecordBatch> = d.iter().map(|x| x.unwrap()).collect();
    arrow_select::concat::concat_batches(&v[0].schema(), &v).unwrap()
}

/// One cell as the JSON pyarrow's `to_pylist` gives after
/// `dump_expected.py`'s `plain`: NaN as null, binary as `{len}`.
fn cell(a: &dyn Array, i: usize) -> serde_json::Value {
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Int32Type, Int64Type, UInt16Type, UInt32Type, UInt64Type};
    use arrow_schema::DataType as D;
    use serde_json::{json, Value};
    if a.is_null(i) {
        return Value::Null;
    }
    let float = |v: f64| if v.is_nan() { Value::Null } else { json!(v) };
    match a.data_type() {
        D::Boolean => json!(a.as_boolean().value(i)),
        D::Int32 => json!(a.as_primitive::<Int32Type>().value(i)),
        D::Int64 => json!(a.as_primitive::<Int64Type>().value(i)),
        D::UInt64 => json!(a.as_primitive::<UInt64Type>().value(i)),
        D::UInt32 => json!(a.as_primitive::<UInt32Type>().value(i)),
        D::UInt16 => json!(a.as_primitive::<UInt16Type>().value(i)),
        D::Float32 => float(a.as_any().downcast_ref::<Float32Array>().unwrap().value(i) as f64),
        D::Float64 => float(a.as_any().downcast_ref::<Float64Array>().unwrap().value(i)),
        D::Utf8 => json!(a.as_string::<i32>().value(i)),
        D::Binary => json!({"len": a.as_binary::<i32>().value(i).len()}),
        D::List(_) => {
            let l = a.as_list::<i32>().value(i);
            Value::Array((0..l.len()).map(|k| cell(l.as_ref(), k)).collect())
        }
        D::FixedSizeList(..) => {
            let l = a.as_fixed_size_list().value(i);
            Value::Array((0..l.len()).map(|k| cell(l.as_ref(), k)).collect())
        }
        D::Struct(fields) => {
            let s = a.as_struct();
            Value::Object(
                fields
                    .iter()
                    .zip(s.columns())
                    .map(|(f, c)| (f.name().clone(), cell(c.as_ref(), i)))
                    .collect(),
            )
        }
        other => panic!("no JSON form for {other:?}"),
    }
}

/// Row `r` of `b`, every column, as JSON.
fn row_json(b: &RecordBatch, r: usize) -> serde_json::Value {
    serde_json::Value::Object(
        b.schema()
            .fields()
            .iter()
            .zip(b.columns())
            .map(|(f, c)| (f.name().clone(), cell(c.as_ref(), r)))
            .collect(),
    )
}

/// Column `names` of every row of `b`, one JSON list per row.
fn keys_json(b: &RecordBatch, names: &[&str]) -> serde_json::Value {
    serde_json::Value::Array(
        (0..b.num_rows())
            .map(|r| {
                serde_json::Value::Array(
                    names
                        .iter()
                        .map(|n| cell(b.column_by_name(n).unwrap().as_ref(), r))
                        .collect(),
                )
            })
            .collect(),
    )
}

/// What every shard-dataset golden checks after its kind's typed open: the
/// manifest header and schema pyarrow read equal today's schema for these
/// attrs, every row key, and the full rows of the expectation.
fn check_shards<A: records::KindAttrs>(
    name: &str,
    o: &records::Opened<A>,
    schema: &arrow_schema::SchemaRef,
    want: &serde_json::Value,
    keys: &[&str],
) -> RecordBatch {
    let m = o.shards.manifest();
    assert_eq!(want["format"], "vla-shards");
    assert_eq!(want["version"], 1);
    assert_eq!(m.kind, A::KIND);
    assert_eq!(want["kind"], A::KIND.to_string());
    assert_eq!(
        want["schema_fingerprint"].as_str().unwrap(),
        shards::schema_fingerprint(schema),
        "{name}: the {} schema changed: bump the format version and add a new golden folder",
        A::KIND
    );
    let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
    assert_eq!(want["columns"], serde_json::json!(names), "{name}: columns");
    assert_eq!(o.shards.len(), want["total_rows"].as_u64().unwrap());
    assert_eq!(m.shards.len() as u64, want["shards"].as_u64().unwrap());
    let typed = serde_json::to_value(&o.attrs).unwrap();
    for (k, v) in want["attrs"].as_object().unwrap() {
        match v {
            // Dataset references: compared without their path.
            serde_json::Value::Object(sub)
                if ["chunks", "codes", "source"].contains(&k.as_str()) =>
            {
                for (sk, sv) in sub {
                    assert_eq!(&typed[k][sk], sv, "{name}: attrs.{k}.{sk}");
                }
            }
            _ => assert_eq!(&typed[k], v, "{name}: attrs.{k}"),
        }
    }
    let all = all_rows(&o.shards);
    assert_eq!(
        shards::schema_fingerprint(&all.schema()),
        shards::schema_fingerprint(schema),
        "{name}: shard schema"
    );
    assert_eq!(keys_json(&all, keys), want["keys"], "{name}: row keys");
    for (idx, row) in want["rows"].as_object().unwrap() {
        let i: usize = idx.parse().unwrap();
        assert_eq!(&row_json(&all, i), row, "{name}: row {idx}");
        // The same row through the random-access reader.
        let one = o.shards.row(i as u64).unwrap();
        assert_eq!(&row_json(&one, 0), row, "{name}: row({idx})");
    }
    all
}

/// `pipeline ARGS... --out TMP` run inside tests/data/golden must write
/// what the golden `name` holds.
fn assert_rerun_reproduces(name: &str, args: &[&str]) {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join(name);
    let mut all = args.to_vec();
    all.extend(["--out", out.to_str().unwrap()]);
    run_in_golden(&all);
    assert_same_records(name, &out);
}

/// The derived dataset `out` holds the golden `name`'s records and attrs,
/// and the same `stats.json` where the golden has one.
fn assert_same_records(name: &str, out: &std::path::Path) {
    let a = ShardDataset::open(&golden_dir(name)).unwrap();
    let b = ShardDataset::open(out).unwrap();
    assert_eq!(a.manifest().kind, b.manifest().kind);
    assert_eq!(a.manifest().attrs, b.manifest().attrs, "{name}: attrs");
    assert_eq!(
        a.manifest().schema_fingerprint,
        b.manifest().schema_fingerprint
    );
    assert_eq!(all_rows(&a), all_rows(&b), "{name}: records");
    let stats = golden_dir(name).join("stats.json");
    if stats.exists() {
        assert_eq!(
            std::fs::read(&stats).unwrap(),
            std::fs::read(out.join("stats.json")).unwrap(),
            "{name}: stats.json"
        );
    }
}

#[test]
fn golden_action_codes_v1_still_reads_with_the_same_content() {
    let name = "action_codes_v1";
    let want = expected(name);
    let o = records::CodeAttrs::open(&golden_dir(name)).unwrap();
    assert_eq!(o.attrs.code_len, 16);
    let all = check_shards(
        name,
        &o,
        &records::code_schema(o.attrs.code_len),
        &want,
        &["chunk_row", "episode_index", "start_frame"],
    );
    // Every code row through the typed column reader.
    let c = records::CodeColumns::new(&all).unwrap();
    let codes: Vec<Vec<u16>> = (0..all.num_rows())
        .map(|r| c.codes_of(r).to_vec())
        .collect();
    assert_eq!(serde_json::json!(codes), want["codes"]);
    let rows = records::read_code_rows(&o.shards, 0, o.shards.len()).unwrap();
    assert_eq!(serde_json::json!(rows.codes), want["codes"]);
    assert!(rows.embodiment.iter().all(|e| e == "so101_follower"));
    // The chunks the codes name are the frozen chunk golden.
    let chunks = records::ChunkAttrs::open(&golden_dir("action_chunks_v1_h30")).unwrap();
    assert_eq!(o.attrs.chunks.path, "action_chunks_v1_h30");
    assert_eq!(o.attrs.chunks.manifest_xxh3, chunks.manifest_xxh3);
    assert_eq!(o.attrs.chunks.rows, chunks.shards.len());
    let stats = records::StatsFile::load(&golden_dir(name).join("stats.json")).unwrap();
    assert_eq!(stats.version, 2);
}

#[test]
fn todays_tokenize_reproduces_the_golden_codes() {
    assert_rerun_reproduces(
        "action_codes_v1",
        &[
            "tokenize",
            "--model",
            MODEL,
            "--data",
            "action_chunks_v1_h30",
            "--no-progress",
            "--workers",
            "1",
        ],
    );
}

/// JSON text with the whitespace between tokens removed (strings kept as
/// they are): the compact form of a pretty-printed file.
fn without_json_whitespace(text: &[u8]) -> Vec<u8> {
    let (mut out, mut in_string, mut escaped) = (Vec::new(), false, false);
    for &b in text {
        if in_string {
            out.push(b);
            (in_string, escaped) = match (escaped, b) {
                (true, _) => (true, false),
                (false, b'\\') => (true, true),
                (false, b'"') => (false, false),
                _ => (true, false),
            };
        } else if !b.is_ascii_whitespace() {
            in_string = b == b'"';
            out.push(b);
        }
    }
    out
}

#[test]
fn golden_decoded_actions_v1_still_reads_with_the_same_content() {
    let name = "decoded_actions_v1";
    let want = expected(name);
    let o = records::DecodedAttrs::open(&golden_dir(name)).unwrap();
    let all = check_shards(
        name,
        &o,
        &records::decoded_schema(o.attrs.horizon, o.attrs.slots),
        &want,
        &["chunk_row", "episode_index", "start_frame"],
    );
    // Decoded from the frozen codes, by their model, in the codes' units.
    let codes = records::CodeAttrs::open(&golden_dir("action_codes_v1")).unwrap();
    assert_eq!(o.attrs.tokenizer, codes.attrs.tokenizer);
    assert_eq!(o.attrs.codes.path, "action_codes_v1");
    // decoded_actions v1 records the xxh3 of the codes manifest serialized
    // compactly, not of the file's bytes (FORMAT.md, `decoded_actions`).
    let file = std::fs::read(golden_dir("action_codes_v1").join("manifest.json")).unwrap();
    assert_eq!(
        o.attrs.codes.manifest_xxh3,
        shards::xxh3_hex(&without_json_whitespace(&file))
    );
    assert_eq!(o.attrs.codes.rows, all.num_rows() as u64);
    assert_eq!(Some(&o.attrs.stats), codes.attrs.stats.as_ref());
    let stats = records::StatsFile::load(&golden_dir(name).join("stats.json")).unwrap();
    assert_eq!(stats.version, 2);
}

#[test]
fn todays_decode_reproduces_the_golden_decoded_actions() {
    assert_rerun_reproduces(
        "decoded_actions_v1",
        &[
            "decode",
            "--model",
            MODEL,
            "--codes",
            "action_codes_v1",
            "--no-progress",
            "--workers",
            "1",
        ],
    );
}

fn check_vqa(name: &str) -> serde_json::Value {
    let want = expected(name);
    let o = records::VqaAttrs::open(&golden_dir(name)).unwrap();
    let all = check_shards(
        name,
        &o,
        &records::vqa_schema(),
        &want,
        &["source", "file", "record_index", "id"],
    );
    // Typed columns read what pyarrow read.
    let c = records::VqaColumns::new(&all).unwrap();
    for (idx, row) in want["rows"].as_object().unwrap() {
        let r: usize = idx.parse().unwrap();
        let turns: Vec<serde_json::Value> = c
            .turns(r)
            .map(|(role, text)| serde_json::json!({"role": role, "text": text}))
            .collect();
        assert_eq!(serde_json::json!(turns), row["conversation"]);
        let paths: Vec<&str> = c.image_paths(r).collect();
        let want_paths: Vec<&str> = row["images"]
            .as_array()
            .unwrap()
            .iter()
            .map(|i| i["path"].as_str().unwrap())
            .collect();
        assert_eq!(paths, want_paths);
        assert_eq!(c.id.value(r), row["id"].as_str().unwrap());
    }
    // Embedded bytes: the image files themselves (pyarrow saw the same).
    let images = all
        .column_by_name("images")
        .unwrap()
        .as_any()
        .downcast_ref::<ListArray>()
        .unwrap();
    let mut embedded = Vec::new();
    for r in 0..all.num_rows() {
        let l = images.value(r);
        let s = l.as_any().downcast_ref::<StructArray>().unwrap();
        let path = s
            .column_by_name("path")
            .unwrap()
            .as_any()
            .downcast_ref::<StringArray>()
            .unwrap();
        let data = s
            .column_by_name("data")
            .unwrap()
            .as_any()
            .downcast_ref::<arrow_array::BinaryArray>()
            .unwrap();
        for k in 0..s.len() {
            if data.is_valid(k) {
                let file = repo().join("tests/data/vqa").join(path.value(k));
                assert_eq!(data.value(k), std::fs::read(&file).unwrap().as_slice());
                embedded.push(path.value(k).to_string());
            }
        }
    }
    assert_eq!(serde_json::json!(embedded), want["embedded_equal_files"]);
    want
}

#[test]
fn golden_vqa_v1_still_reads_with_the_same_content() {
    let want = check_vqa("vqa_v1");
    // The skipped records are part of the frozen attrs.
    assert!(want["attrs"]["skipped"].as_u64().unwrap() > 0);
    assert!(!want["embedded_equal_files"].as_array().unwrap().is_empty());
}

#[test]
fn golden_vqa_v1_embodied_still_reads_with_the_same_content() {
    let want = check_vqa("vqa_v1_embodied");
    assert_eq!(want["attrs"]["generator"], "embodied-templates-v1");
    let o = records::VqaAttrs::open(&golden_dir("vqa_v1_embodied")).unwrap();
    let chunks = records::ChunkAttrs::open(&golden_dir("action_chunks_v1_h30")).unwrap();
    let c = o.attrs.chunks.as_ref().unwrap();
    assert_eq!(c["path"], "action_chunks_v1_h30");
    assert_eq!(c["manifest_xxh3"].as_str().unwrap(), chunks.manifest_xxh3);
}

#[test]
fn todays_ingest_vqa_reproduces_the_golden_vqa() {
    assert_rerun_reproduces(
        "vqa_v1",
        &[
            "ingest-vqa",
            "--config",
            "golden-vqa.toml",
            "--no-progress",
            "--workers",
            "1",
        ],
    );
}

#[test]
fn todays_embodied_templates_reproduce_the_golden_vqa() {
    assert_rerun_reproduces(
        "vqa_v1_embodied",
        &["make-embodied-vqa", "--chunks", "action_chunks_v1_h30"],
    );
}

#[test]
fn golden_images_v1_still_reads_with_the_same_content() {
    let name = "images_v1";
    let want = expected(name);
    let o = records::ImagesAttrs::open(&golden_dir(name)).unwrap();
    let all = check_shards(name, &o, &records::images_schema(), &want, &["key"]);
    assert_eq!(o.attrs.images_format, 1);
    let input = records::ChunkAttrs::open(&golden_dir("frames_input_v1")).unwrap();
    assert_eq!(o.attrs.source.manifest_xxh3, input.manifest_xxh3);
    // The JPEG bytes: xxhash's digest and Pillow's size of them.
    let jpeg = col::<arrow_array::BinaryArray>(&all, "jpeg");
    let got: Vec<serde_json::Value> = (0..all.num_rows())
        .map(|r| {
            let b = jpeg.value(r);
            let (w, h) = (
                col::<arrow_array::Int32Array>(&all, "width").value(r),
                col::<arrow_array::Int32Array>(&all, "height").value(r),
            );
            serde_json::json!({"xxh3": shards::xxh3_hex(b), "size": [w, h]})
        })
        .collect();
    assert_eq!(serde_json::json!(got), want["jpegs"]);
}

#[test]
fn todays_frames_reproduce_the_golden_images() {
    // The same ffmpeg build (the pinned imageio-ffmpeg wheel) encodes the
    // same bytes; the decoder line is part of the frozen attrs.
    let ffmpeg = ffmpeg();
    assert_rerun_reproduces(
        "images_v1",
        &[
            "frames",
            "--from",
            "frames_input_v1",
            "--video-root",
            "../../../data/lerobot-v21-unitree-g1",
            "--max-side",
            "160",
            "--ffmpeg",
            ffmpeg.to_str().unwrap(),
            "--no-progress",
        ],
    );
}

#[test]
fn golden_mixed_samples_v1_still_reads_with_the_same_content() {
    let name = "mixed_samples_v1";
    let want = expected(name);
    let o = records::MixAttrs::open(&golden_dir(name)).unwrap();
    assert_eq!(o.attrs.mix_format, 1);
    assert!(!o.attrs.plan_only);
    let all = check_shards(
        name,
        &o,
        &records::mixed_schema(false),
        &want,
        &["index", "step", "slot", "source", "source_row", "epoch"],
    );
    let ids = keys_json(&all, &["sample_id"]);
    let ids: Vec<&serde_json::Value> = ids.as_array().unwrap().iter().map(|v| &v[0]).collect();
    assert_eq!(serde_json::json!(ids), want["sample_ids"]);
    let typed = serde_json::to_value(&o.attrs.sources).unwrap();
    for (t, w) in typed
        .as_array()
        .unwrap()
        .iter()
        .zip(want["sources"].as_array().unwrap())
    {
        for (k, v) in w.as_object().unwrap() {
            assert_eq!(&t[k], v, "{name}: attrs.sources[].{k}");
        }
    }
    // Today's mixer plans the same stream over the frozen sources.
    let cfg = mixer::MixConfig::load(&golden_root().join("golden-mix.toml")).unwrap();
    let mx = mixer::Mixer::open(&cfg, 2).unwrap();
    assert_eq!(mx.config_hash(), o.attrs.stream_hash);
    assert_eq!(mx.len(), all.num_rows() as u64);
}

#[test]
fn todays_mix_reproduces_the_golden_stream() {
    assert_rerun_reproduces(
        "mixed_samples_v1",
        &[
            "mix",
            "--stage",
            "2",
            "--config",
            "golden-mix.toml",
            "--no-progress",
            "--workers",
            "1",
        ],
    );
}

#[test]
fn golden_mix_cursor_v1_parses_to_the_same_fields_and_resumes() {
    let name = "mix_cursor_v1";
    let want = &expected(name)["cursor"];
    let path = golden_dir(name).join("cursor.json");
    let c = mixer::Cursor::load(&path).unwrap();
    assert_eq!(c.format, want["format"].as_str().unwrap());
    assert_eq!(c.format, mixer::CURSOR_FORMAT);
    assert_eq!(c.version, want["version"].as_u64().unwrap() as u32);
    assert_eq!(c.version, mixer::CURSOR_VERSION);
    assert_eq!(c.stage, want["stage"].as_u64().unwrap() as u32);
    assert_eq!(c.step, want["step"].as_u64().unwrap());
    assert_eq!(c.config_hash, want["config_hash"].as_str().unwrap());
    let epochs: std::collections::BTreeMap<String, u64> =
        serde_json::from_value(want["epochs"].clone()).unwrap();
    assert_eq!(c.epochs, epochs);
    assert_eq!(serde_json::to_value(&c).unwrap(), *want);

    // Today's mixer accepts it and resumes at its step.
    let cfg = mixer::MixConfig::load(&golden_root().join("golden-mix.toml")).unwrap();
    let mx = mixer::Mixer::open(&cfg, 2).unwrap();
    assert_eq!(mx.resume_step(&c, "golden cursor").unwrap(), c.step);
    assert_eq!(mx.cursor(c.step), c);
    let mixed = records::MixAttrs::open(&golden_dir("mixed_samples_v1")).unwrap();
    assert_eq!(c.config_hash, mixed.attrs.stream_hash);

    // `pipeline mix-cursor` still prints the same bytes.
    let o = run_in_golden(&[
        "mix-cursor",
        "--stage",
        "2",
        "--config",
        "golden-mix.toml",
        "--step",
        &c.step.to_string(),
    ]);
    assert_eq!(o.stdout, std::fs::read(&path).unwrap());

    // `pipeline mix --cursor` writes the golden stream from that step on.
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("resumed");
    run_in_golden(&[
        "mix",
        "--stage",
        "2",
        "--config",
        "golden-mix.toml",
        "--cursor",
        "mix_cursor_v1/cursor.json",
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
        "--workers",
        "1",
    ]);
    let resumed = records::MixAttrs::open(&out).unwrap();
    assert_eq!(resumed.attrs.start_step, c.step);
    let b = mixed.attrs.global_batch as usize;
    let golden = all_rows(&mixed.shards);
    let tail = golden.slice(c.step as usize * b, golden.num_rows() - c.step as usize * b);
    assert_eq!(all_rows(&resumed.shards), tail);
}

#[test]
fn golden_fact_checkpoint_v1_config_loads_to_the_same_values() {
    use tokenize::ActionTokenizer;
    let name = "fact_checkpoint_v1";
    let want = &expected(name)["config"];
    assert_eq!(want["format"], "fact-checkpoint");
    assert_eq!(want["version"], 1);
    // Today's loader reads the frozen config.json beside the weights it
    // names (the shipped model's, checked against `files`).
    let t = tempfile::tempdir().unwrap();
    let weights = golden_root().join(MODEL).join("model.safetensors");
    std::fs::copy(
        golden_dir(name).join("config.json"),
        t.path().join("config.json"),
    )
    .unwrap();
    std::fs::copy(&weights, t.path().join("model.safetensors")).unwrap();
    let fact = tokenize::Fact::load(t.path()).unwrap_or_else(|e| {
        panic!(
            "today's loader refuses the frozen fact-checkpoint v1 config.json \
             (if {} was retrained, its checksum no longer matches `files`): {e}",
            weights.display()
        )
    });
    assert_eq!(serde_json::to_value(fact.config()).unwrap(), want["model"]);
    let cfg = fact.config();
    assert_eq!(
        cfg.horizon as u64,
        want["model"]["horizon"].as_u64().unwrap()
    );
    assert_eq!(cfg.slots as u64, want["model"]["slots"].as_u64().unwrap());
    assert_eq!(
        cfg.code_len as u64,
        want["model"]["code_len"].as_u64().unwrap()
    );
    assert_eq!(
        cfg.code_bits as u64,
        want["model"]["code_bits"].as_u64().unwrap()
    );
    assert_eq!(
        cfg.group_bits as u64,
        want["model"]["group_bits"].as_u64().unwrap()
    );
    assert_eq!(
        cfg.query_from_chunk,
        want["model"]["query_from_chunk"].as_bool().unwrap()
    );
    assert_eq!(cfg.ln_eps, want["model"]["ln_eps"].as_f64().unwrap());
    // The rest of the file through today's types, unchanged both ways.
    let train: tokenize::TrainConfig = serde_json::from_value(want["train"].clone()).unwrap();
    assert_eq!(serde_json::to_value(&train).unwrap(), want["train"]);
    let rng: tokenize::RngState = serde_json::from_value(want["rng"].clone()).unwrap();
    assert_eq!(serde_json::to_value(&rng).unwrap(), want["rng"]);
    // The codes golden was made by exactly this checkpoint.
    let codes = records::CodeAttrs::open(&golden_dir("action_codes_v1")).unwrap();
    assert_eq!(fact.id(), codes.attrs.tokenizer);
    assert_eq!(codes.attrs.tokenizer_config, want["model"]);
}

/// Every chunk of the newest golden chunk dataset, the fit data of the
/// golden baseline tokenizers.
fn newest_chunks() -> tokenize::OwnedChunks {
    let set = tokenize::ChunkDataset::open(&golden_dir(NEWEST))
        .unwrap()
        .load()
        .unwrap();
    let mut all = tokenize::OwnedChunks::default();
    set.gather(&(0..set.len()).collect::<Vec<_>>(), &mut all);
    all
}

/// The files `names` of `a` and `b` hold the same bytes.
fn assert_same_files(a: &std::path::Path, b: &std::path::Path, names: &[&str]) {
    for f in names {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }
}

#[test]
fn golden_fast_tokenizer_v1_loads_and_todays_fit_writes_the_same_files() {
    use tokenize::ActionTokenizer;
    let name = "fast_tokenizer_v1";
    let want = expected(name);
    let meta = &want["fast"];
    assert_eq!(meta["format"], "fast-tokenizer");
    assert_eq!(meta["version"], 1);
    let dir = golden_dir(name);
    let fast = tokenize::baselines::Fast::load(&dir).unwrap();
    assert_eq!(serde_json::to_value(fast.config()).unwrap(), meta["config"]);
    assert_eq!(fast.min_token(), meta["min_token"].as_i64().unwrap());
    assert_eq!(fast.max_token(), meta["max_token"].as_i64().unwrap());
    assert_eq!(
        serde_json::json!(fast.active_slots()),
        meta["layout"]["active_slots"]
    );
    assert_eq!(meta["layout"]["horizon"], 8);
    assert_eq!(meta["layout"]["slots"], 49);
    assert_eq!(
        fast.vocab_size() as u64,
        want["tokenizer"]["vocab_size"].as_u64().unwrap()
    );
    assert_eq!(fast.code_len(), None);
    // Today's fit on the same golden chunks writes the same bytes.
    let all = newest_chunks();
    let refit = tokenize::baselines::Fast::fit(fast.config(), &all.batch()).unwrap();
    let t = tempfile::tempdir().unwrap();
    refit.save(t.path()).unwrap();
    assert_same_files(t.path(), &dir, &["fast.json", "tokenizer.json"]);
    assert_eq!(refit.id(), fast.id());
    // The frozen tokenizer still encodes the chunks it was fitted on, and
    // decodes them back.
    let codes = fast.encode(&all.batch()).unwrap();
    assert_eq!(codes, refit.encode(&all.batch()).unwrap());
    assert_eq!(codes.len(), all.n);
    let back = fast.decode(&codes, 0).unwrap();
    assert_eq!(back.len(), all.actions.len());
}

#[test]
fn golden_pq_tokenizer_v1_loads_decodes_as_numpy_and_todays_fit_writes_the_same_files() {
    use tokenize::ActionTokenizer;
    let name = "pq_tokenizer_v1";
    let want = expected(name);
    let meta = &want["pq"];
    assert_eq!(meta["format"], "pq-tokenizer");
    assert_eq!(meta["version"], 1);
    let dir = golden_dir(name);
    let pq = tokenize::baselines::Pq::load(&dir).unwrap();
    assert_eq!(serde_json::to_value(pq.config()).unwrap(), meta["config"]);
    assert_eq!(serde_json::json!(pq.groups()), meta["groups"]);
    assert_eq!(
        serde_json::json!(pq.active_slots()),
        meta["layout"]["active_slots"]
    );
    assert_eq!((pq.code_len(), pq.vocab_size()), (Some(4), 16));
    // The frozen files decode to what numpy computes from them.
    let codes: Vec<Vec<u32>> = serde_json::from_value(want["codes"].clone()).unwrap();
    let got = pq.decode(&codes, 0).unwrap();
    let numpy: Vec<f64> = want["decoded"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
        .collect();
    assert_eq!(got.len(), numpy.len());
    for (i, (&g, &n)) in got.iter().zip(&numpy).enumerate() {
        assert!((g as f64 - n).abs() < 1e-5, "value {i}: {g} vs numpy {n}");
    }
    // Today's fit on the same golden chunks writes the same bytes.
    let refit = tokenize::baselines::Pq::fit(pq.config(), &newest_chunks().batch()).unwrap();
    let t = tempfile::tempdir().unwrap();
    refit.save(t.path()).unwrap();
    assert_same_files(t.path(), &dir, &["pq.json", "pq.safetensors"]);
    assert_eq!(refit.id(), pq.id());
}
