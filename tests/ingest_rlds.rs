//! Open X-Embodiment RLDS (TFDS on disk) through the `pipeline` binary, on
//! the bundled real BridgeData V2 debug sample, and on damaged copies of it.

mod common;

use std::path::{Path, PathBuf};

use arrow_array::{
    Array, Float64Array, Int64Array, ListArray, RecordBatch, StringArray, StructArray,
};
use common::*;

const TFRECORD: &str = "bridge_dataset-train.tfrecord-00000-of-00001";

fn bridge() -> PathBuf {
    repo().join("tests/data/rlds-bridge-debug/1.0.0")
}

/// Byte range of every record's data, found by walking the TFRecord framing
/// here (u64 length, u32 CRC, data, u32 CRC), independently of the reader.
fn record_spans(bytes: &[u8]) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
        out.push(at + 12..at + 12 + len);
        at += 16 + len;
    }
    assert_eq!(at, bytes.len());
    out
}

/// The number of records dataset_info.json lists for the train split.
fn train_records() -> u64 {
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bridge().join("dataset_info.json")).unwrap())
            .unwrap();
    let split = info["splits"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "train")
        .unwrap();
    split["shardLengths"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l.as_str().unwrap().parse::<u64>().unwrap())
        .sum()
}

fn col<'a, T: 'static>(b: &'a RecordBatch, name: &str) -> &'a T {
    b.column_by_name(name)
        .unwrap()
        .as_any()
        .downcast_ref::<T>()
        .unwrap()
}

/// (episode, start_frame, instruction, [(camera, path, frame_index, timestamp)]) per chunk.
#[allow(clippy::type_complexity)]
fn chunks(dir: &Path) -> Vec<(i64, i64, String, Vec<(String, String, i64, f64)>)> {
    let ds = shards::ShardDataset::open(dir).unwrap();
    let mut out = Vec::new();
    for b in ds.iter() {
        let b = b.unwrap();
        let ep = col::<Int64Array>(&b, "episode_index");
        let st = col::<Int64Array>(&b, "start_frame");
        let ins = col::<StringArray>(&b, "instruction");
        let vid = col::<ListArray>(&b, "video");
        for r in 0..b.num_rows() {
            let v = vid.value(r);
            let v = v.as_any().downcast_ref::<StructArray>().unwrap();
            let cam = v.column(0).as_any().downcast_ref::<StringArray>().unwrap();
            let path = v.column(1).as_any().downcast_ref::<StringArray>().unwrap();
            let fi = v.column(2).as_any().downcast_ref::<Int64Array>().unwrap();
            let ts = v.column(3).as_any().downcast_ref::<Float64Array>().unwrap();
            let streams = (0..v.len())
                .map(|i| {
                    (
                        cam.value(i).to_string(),
                        path.value(i).to_string(),
                        fi.value(i),
                        ts.value(i),
                    )
                })
                .collect();
            out.push((ep.value(r), st.value(r), ins.value(r).to_string(), streams));
        }
    }
    out
}

#[test]
fn rlds_bridge_ingests_with_stats_instructions_and_image_refs() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("bridge");
    let o = ingest(&repo().join("configs/rlds-bridge.toml"), &out, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));

    // 25 records (dataset_info.json) of 10 steps; stride 1: a chunk per step.
    let m = shards::Manifest::load(&out).unwrap();
    assert_eq!(train_records(), 25);
    assert_eq!(m.attrs["episodes"], 25);
    assert_eq!(m.attrs["frames"], 250);
    assert_eq!(m.total_rows, 250);
    assert_eq!(m.attrs["failed_units"].as_array().unwrap().len(), 0);
    let src = &m.attrs["sources"][0];
    assert_eq!(
        (src["type"].as_str(), src["fps"].as_f64()),
        (Some("rlds"), Some(5.0))
    );
    let v = run(&["shards", "verify", out.to_str().unwrap()]);
    assert!(v.status.success(), "{}", text(&v));

    // Provenance: the TFRecord file (hashed whole) and both JSON files.
    let tf_bytes = std::fs::read(bridge().join(TFRECORD)).unwrap();
    let input = |p: &str| m.provenance.inputs.iter().find(|i| i.path == p).cloned();
    let tf = input(&format!("bridge/{TFRECORD}")).expect("tfrecord in provenance");
    assert_eq!(
        (tf.bytes, tf.xxh3),
        (tf_bytes.len() as u64, shards::xxh3_hex(&tf_bytes))
    );
    assert!(input("bridge/dataset_info.json").is_some() && input("bridge/features.json").is_some());

    // Statistics: all 7 action (and state) dimensions, 250 values each.
    let stats = records::StatsFile::load(&out.join("stats.json")).unwrap();
    let e = &stats.embodiments["widowx_bridge"];
    let slots: Vec<&str> = e.action.iter().map(|s| s.slot.as_str()).collect();
    assert_eq!(
        slots,
        [
            "right_gripper.0",
            "right_ee_pos.0",
            "right_ee_pos.1",
            "right_ee_pos.2",
            "right_ee_quat.0",
            "right_ee_quat.1",
            "right_ee_quat.2"
        ]
    );
    assert!(e
        .action
        .iter()
        .all(|s| s.stats.count == 250 && s.stats.min <= s.stats.max));
    assert_eq!(e.state.len(), 7);
    // The gripper action is open/closed: exactly 0 and 1 in this sample.
    assert_eq!((e.action[0].stats.min, e.action[0].stats.max), (0.0, 1.0));

    // Instructions: two read once from the data, and for every episode the
    // chunk's text occurs inside that episode's own record.
    let rows = chunks(&out);
    assert_eq!(rows.len(), 250);
    let spans = record_spans(&tf_bytes);
    assert_eq!(spans.len(), 25);
    let first = |ep: i64| rows.iter().find(|r| r.0 == ep && r.1 == 0).unwrap();
    assert_eq!(first(0).2, "put cup from counter or drying rack into sink");
    assert_eq!(first(1).2, "flip pot upright which is in sink");
    for ep in 0..25i64 {
        let text = first(ep).2.as_bytes();
        let rec = &tf_bytes[spans[ep as usize].clone()];
        assert!(
            rec.windows(text.len()).any(|w| w == text),
            "episode {ep}: {:?} not in its record",
            first(ep).2
        );
        // One instruction per episode here: every chunk agrees.
        assert!(rows
            .iter()
            .filter(|r| r.0 == ep)
            .all(|r| r.2 == first(ep).2));
    }
    let distinct: std::collections::BTreeSet<&str> = rows.iter().map(|r| r.2.as_str()).collect();
    assert_eq!(distinct.len(), 4, "{distinct:?}");

    // Images are referenced as <file>#<record>#<camera>, frame_index = step.
    let r = rows.iter().find(|r| r.0 == 3 && r.1 == 4).unwrap();
    let cams: Vec<&str> = r.3.iter().map(|v| v.0.as_str()).collect();
    assert_eq!(
        cams,
        [
            "steps/observation/image_0",
            "steps/observation/image_1",
            "steps/observation/image_2",
            "steps/observation/image_3"
        ]
    );
    let (_, path, frame, ts) = &r.3[0];
    assert_eq!(
        (path.as_str(), *frame),
        (
            format!("{TFRECORD}#3#steps/observation/image_0").as_str(),
            4
        )
    );
    assert!((ts - 0.8).abs() < 1e-9, "{ts}");
}

/// Actions, state, instructions and statistics against an independent
/// reader (`tests/python/rlds_reference.py`: TFRecord framing and
/// `tf.train.Example` decoding written in Python, numpy for the rest).
#[test]
fn actions_and_state_match_an_independent_tfrecord_reader() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("bridge");
    let o = ingest(&repo().join("configs/rlds-bridge.toml"), &out, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let o = std::process::Command::new(python())
        .arg(repo().join("tests/python/rlds_reference.py"))
        .arg(&out)
        .arg(bridge())
        .arg("bridge")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.starts_with("ok: 25 records (250 steps)"), "{}", text(&o));
    println!("{}", s.trim());
}

#[test]
fn bridge_instructions_become_task_level_multiple_choice_questions() {
    // No sub-task annotations: action understanding asks for the task among
    // the other episodes' instructions; progress and success at task level.
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("bridge");
    let o = ingest(&repo().join("configs/rlds-bridge.toml"), &out, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let mc = t.path().join("mc");
    let o = run(&[
        "make-eriq",
        "--chunks",
        out.to_str().unwrap(),
        "--out",
        mc.to_str().unwrap(),
        "--seed",
        "3",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let c = std::process::Command::new(python())
        .arg(repo().join("tests/python/check_eriq_gen.py"))
        .args([&out, &mc])
        .output()
        .unwrap();
    assert!(c.status.success(), "{}", text(&c));
    let s = String::from_utf8_lossy(&c.stdout);
    assert!(s.contains("QA_ACTION_UNDERSTANDING/4"), "{s}");
    println!("{}", s.trim());
}

/// `pipeline frames` of the chunk dataset `chunks`, its files under `root`.
fn frames(chunks: &Path, root: &Path, out: &Path) -> std::process::Output {
    let arg = |p: &Path| p.to_str().unwrap().to_string();
    let ff = arg(&ffmpeg());
    run(&[
        "frames",
        "--from",
        &arg(chunks),
        "--video-root",
        &arg(root),
        "--out",
        &arg(out),
        "--ffmpeg",
        &ff,
        "--no-progress",
    ])
}

fn manifest_json(ds: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(ds.join("manifest.json")).unwrap()).unwrap()
}

#[test]
fn embedded_images_become_frames_equal_to_the_records_own_jpegs() {
    // Each camera has its own reference (<file>#<record>#<camera>), so
    // `frames` decodes every camera's image of every step (the chunks
    // reference 4 cameras x 250 steps); the images are checked against an
    // independent TFRecord reader and Pillow.
    let t = tempfile::tempdir().unwrap();
    let chunks = t.path().join("bridge");
    let o = ingest(&repo().join("configs/rlds-bridge.toml"), &chunks, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let images = t.path().join("images");
    let o = frames(&chunks, &bridge(), &images);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let m = manifest_json(&images);
    assert_eq!(
        (&m["attrs"]["not_video"], &m["attrs"]["skipped"]),
        (&serde_json::json!(0), &serde_json::json!(0)),
        "{}",
        m["attrs"]
    );
    assert_eq!(
        m["attrs"]["images"],
        serde_json::json!(1000),
        "{}",
        m["attrs"]
    );
    check_frames(&images, &bridge(), 448);
    // The same references into a file cut in the middle of record 20: the
    // 20 records before it land, each image of the 5 after fails by name.
    let root = damaged(t.path(), |b, spans| b.truncate(spans[20].start + 10));
    let cut = t.path().join("cut");
    let o = frames(&chunks, &root, &cut);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let m = manifest_json(&cut);
    assert_eq!(
        (&m["attrs"]["images"], &m["attrs"]["skipped"]),
        (&serde_json::json!(800), &serde_json::json!(200)),
        "{}",
        m["attrs"]
    );
    let first = m["attrs"]["bad_records"][0].as_str().unwrap();
    assert!(
        first.starts_with(&format!(
            "{TFRECORD}#20#steps/observation/image_0: frame 0: record 20"
        )) && first.contains("unreadable after record 20"),
        "{first}"
    );
}

/// A config over `root` with one episode per unit; `extra` goes into the
/// source table.
fn unit_config(dir: &Path, root: &Path, extra: &str) -> PathBuf {
    let cfg = format!(
        r#"
[[sources]]
name = "bridge"
type = "rlds"
path = "{}"
embodiment = "widowx_bridge"
split = "train"
fps = 5
slots.action = ["right_ee_pos.0-2", "right_ee_quat.0-2", "right_gripper.0"]
{extra}

[units]
frames_per_unit = 1
"#,
        root.display()
    );
    let p = dir.join("rlds.toml");
    std::fs::write(&p, cfg).unwrap();
    p
}

#[test]
fn default_feature_names_and_worker_count_give_the_same_bytes() {
    // No [sources.columns]: "action", "observation.state" and
    // "language_instruction" resolve to the steps/ features.
    let t = tempfile::tempdir().unwrap();
    let cfg = unit_config(t.path(), &bridge(), "");
    let (a, b) = (t.path().join("w1"), t.path().join("w2"));
    let oa = ingest(&cfg, &a, &["--workers", "1"]);
    assert_eq!(oa.status.code(), Some(0), "{}", text(&oa));
    let ob = ingest(&cfg, &b, &["--workers", "2"]);
    assert_eq!(ob.status.code(), Some(0), "{}", text(&ob));
    assert_same_dataset(&a, &b);
    let m = shards::Manifest::load(&a).unwrap();
    assert_eq!(
        (m.attrs["episodes"].as_u64(), m.total_rows),
        (Some(25), 250)
    );
    assert_eq!(
        m.attrs["sources"][0]["state_feature"],
        "steps/observation/state"
    );
    let stats = records::StatsFile::load(&a.join("stats.json")).unwrap();
    assert_eq!(stats.embodiments["widowx_bridge"].state.len(), 7);
    assert_eq!(
        chunks(&a)[0].2,
        "put cup from counter or drying rack into sink"
    );
}

#[test]
fn missing_fps_is_a_config_error() {
    let t = tempfile::tempdir().unwrap();
    let cfg = unit_config(t.path(), &bridge(), "");
    let text_cfg = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("fps = 5\n", "");
    std::fs::write(&cfg, text_cfg).unwrap();
    let o = ingest(&cfg, &t.path().join("o"), &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("sources[0].fps") && e.contains("control rate"),
        "{e}"
    );
}

/// A writable copy of the sample, damaged by `damage(file bytes, record spans)`.
fn damaged(dir: &Path, damage: impl Fn(&mut Vec<u8>, &[std::ops::Range<usize>])) -> PathBuf {
    let root = dir.join("bridge");
    copy_tree(&bridge(), &root);
    let p = root.join(TFRECORD);
    let mut b = std::fs::read(&p).unwrap();
    let spans = record_spans(&b);
    damage(&mut b, &spans);
    std::fs::write(&p, b).unwrap();
    root
}

fn failed_lines(o: &std::process::Output) -> Vec<String> {
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .filter(|l| l.contains("FAILED"))
        .map(String::from)
        .collect()
}

/// Partial run: exit 2, the expected episodes landed and verify, the failed
/// units are listed in the manifest.
fn assert_partial(o: &std::process::Output, out: &Path, landed: u64, failed_units: usize) {
    assert_eq!(
        o.status.code(),
        Some(2),
        "partial failure exit code\n{}",
        text(o)
    );
    let m = shards::Manifest::load(out).unwrap();
    assert_eq!(m.attrs["episodes"].as_u64(), Some(landed), "{}", text(o));
    assert_eq!(m.total_rows, landed * 10);
    assert_eq!(
        m.attrs["failed_units"].as_array().unwrap().len(),
        failed_units,
        "{:#}",
        m.attrs["failed_units"]
    );
    let v = run(&["shards", "verify", out.to_str().unwrap()]);
    assert!(v.status.success(), "{}", text(&v));
}

#[test]
fn flipped_data_byte_fails_only_that_record() {
    let t = tempfile::tempdir().unwrap();
    // A byte in the middle of record 5 (inside an image).
    let root = damaged(t.path(), |b, spans| {
        let mid = (spans[5].start + spans[5].end) / 2;
        b[mid] ^= 0x10;
    });
    let out = t.path().join("out");
    let o = ingest(&unit_config(t.path(), &root, ""), &out, &[]);
    assert_partial(&o, &out, 24, 1);
    let lines = failed_lines(&o);
    // Once in the statistics pass, once in the chunk pass.
    assert_eq!(lines.len(), 2, "{lines:?}");
    for l in &lines {
        assert!(
            l.contains(TFRECORD)
                && l.contains("record 5 (episode 5)")
                && l.contains("data CRC mismatch"),
            "{l}"
        );
    }
    assert!(!chunks(&out).iter().any(|r| r.0 == 5));

    // Repaired: the plan is unchanged (the framing was intact), so only the
    // failed unit runs again, and the episode lands.
    std::fs::copy(bridge().join(TFRECORD), root.join(TFRECORD)).unwrap();
    let o = ingest(&unit_config(t.path(), &root, ""), &out, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("24 already done, 1 ran"),
        "{}",
        text(&o)
    );
    assert_eq!(shards::Manifest::load(&out).unwrap().attrs["episodes"], 25);
}

#[test]
fn length_past_the_end_of_the_file_fails_the_rest_of_that_file() {
    let t = tempfile::tempdir().unwrap();
    // Record 20 claims 1 TiB, with a valid length CRC so that the size check
    // (not the CRC) must catch it before anything is allocated.
    let root = damaged(t.path(), |b, spans| {
        let at = spans[20].start - 12;
        let len = (1u64 << 40).to_le_bytes();
        b[at..at + 8].copy_from_slice(&len);
        b[at + 8..at + 12]
            .copy_from_slice(&ingest::formats::tfrecord::masked_crc32c(&len).to_le_bytes());
    });
    let out = t.path().join("out");
    let o = ingest(&unit_config(t.path(), &root, ""), &out, &[]);
    // Records 20-24 cannot be located (0 planned frames each, so they share
    // one unit); episodes 0-19 land.
    assert_partial(&o, &out, 20, 1);
    let lines = failed_lines(&o);
    assert!(!lines.is_empty());
    for l in &lines {
        assert!(
            l.contains("episodes 20-24")
                && l.contains(TFRECORD)
                && l.contains("record 20 (episode 20)")
                && l.contains("claims 1099511627776 data bytes but only"),
            "{l}"
        );
    }

    // A later record of the damaged file says why it cannot be found.
    let out2 = t.path().join("out2");
    let o = ingest(
        &unit_config(t.path(), &root, "episodes = [2, 22]"),
        &out2,
        &[],
    );
    assert_partial(&o, &out2, 1, 1);
    let lines = failed_lines(&o);
    assert!(
        lines.iter().all(|l| l.contains("record 22 (episode 22)")
            && l.contains("cannot be located: the framing of the file is broken at record 20")),
        "{lines:?}"
    );
}

#[test]
fn truncated_file_fails_the_cut_record_and_the_ones_after() {
    let t = tempfile::tempdir().unwrap();
    // Cut in the middle of record 22's data.
    let root = damaged(t.path(), |b, spans| {
        let mid = (spans[22].start + spans[22].end) / 2;
        b.truncate(mid);
    });
    let out = t.path().join("out");
    let o = ingest(&unit_config(t.path(), &root, ""), &out, &[]);
    assert_partial(&o, &out, 22, 1);
    let lines = failed_lines(&o);
    assert!(!lines.is_empty());
    for l in &lines {
        assert!(
            l.contains("episodes 22-24")
                && l.contains("record 22 (episode 22)")
                && l.contains("truncated file"),
            "{l}"
        );
    }
    let eps: std::collections::BTreeSet<i64> = chunks(&out).iter().map(|r| r.0).collect();
    assert_eq!(eps, (0..22).collect());

    // Repaired: the lost records' step counts are now known, which changes
    // the plan; the runner refuses until --force, then everything lands.
    std::fs::copy(bridge().join(TFRECORD), root.join(TFRECORD)).unwrap();
    let cfg = unit_config(t.path(), &root, "");
    let o = ingest(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--force"),
        "{}",
        text(&o)
    );
    let o = ingest(&cfg, &out, &["--force"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert_eq!(shards::Manifest::load(&out).unwrap().attrs["episodes"], 25);
}
