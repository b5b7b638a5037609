//! Robot recordings through `pipeline ingest`: the real WX200 ROS 1 bag, and
//! one Franka-style recording written by rosbags' writers in three
//! containers (ROS 1, ROS 2 MCAP + zstd, ROS 2 SQLite), checked against an
//! independent rosbags + numpy reference (tests/python/bag_reference.py).

mod common;

use std::path::{Path, PathBuf};

use common::*;

fn bags() -> PathBuf {
    repo().join("tests/data/bags")
}

/// A committed config with its paths made absolute and some text replaced.
fn config_from(dir: &Path, committed: &str, edits: &[(&str, &str)]) -> PathBuf {
    let mut cfg = std::fs::read_to_string(repo().join("configs").join(committed)).unwrap();
    cfg = cfg.replace("\"../tests/", &format!("\"{}/tests/", repo().display()));
    for (a, b) in edits {
        assert!(cfg.contains(a), "{a:?} not in {committed}");
        cfg = cfg.replace(a, b);
    }
    let p = dir.join(committed);
    std::fs::write(&p, cfg).unwrap();
    p
}

fn manifest(ds: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(ds.join("manifest.json")).unwrap()).unwrap()
}

fn reference(ds: &Path, source: &str, recordings: &[PathBuf]) {
    let o = std::process::Command::new(python())
        .arg(repo().join("tests/python/bag_reference.py"))
        .arg(ds)
        .arg(source)
        .args(recordings)
        .output()
        .expect("reference runs");
    assert!(o.status.success(), "reference disagrees:\n{}", text(&o));
    println!("{}", String::from_utf8_lossy(&o.stdout).trim());
}

#[test]
fn real_wx200_bag_becomes_chunks_equal_to_the_reference() {
    let t = tempfile::tempdir().unwrap();
    let cfg = config_from(t.path(), "bag-wx200.toml", &[]);
    let out = t.path().join("out");
    let o = ingest(&cfg, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let m = manifest(&out);
    let rows = m["total_rows"].as_u64().unwrap();
    // 106 s at 50 Hz; gaps over 0.25 s cut some steps, never add any.
    assert!((4000..=5301).contains(&rows), "{rows} chunks");
    assert_eq!(m["attrs"]["sources"][0]["type"], "bag");
    let inputs = m["provenance"]["inputs"].as_array().unwrap();
    assert!(
        inputs
            .iter()
            .any(|i| i["path"] == "wx200/waist_diagnostics.bag" && i["bytes"] == 4166220),
        "{inputs:?}"
    );
    let v = run(&["shards", "verify", out.to_str().unwrap()]);
    assert!(v.status.success(), "{}", text(&v));
    reference(&out, "wx200", &[bags().join("ros1/waist_diagnostics.bag")]);
}

fn franka(dir: &Path, file: &str) -> (PathBuf, PathBuf) {
    let cfg = config_from(
        dir,
        "bag-franka.toml",
        &[(
            "files = [\"franka_ros1.bag\"]",
            &format!("files = [\"{file}\"]"),
        )],
    );
    let named = dir.join(format!("{file}.toml"));
    std::fs::rename(&cfg, &named).unwrap();
    let out = dir.join(format!("out-{file}"));
    let o = ingest(&named, &out, &[]);
    assert!(o.status.success(), "{file}: {}", text(&o));
    (out, bags().join("generated").join(file))
}

fn shard_bytes(ds: &Path) -> Vec<(String, Vec<u8>)> {
    dataset_files(ds)
        .into_iter()
        .filter(|(n, _)| n.ends_with(".parquet") || n == "stats.json")
        .collect()
}

#[test]
fn one_recording_in_three_containers_gives_identical_chunks() {
    let t = tempfile::tempdir().unwrap();
    let (ros1, ros1_path) = franka(t.path(), "franka_ros1.bag");
    let (mcap, mcap_path) = franka(t.path(), "franka_mcap_zstd");
    let (db3, db3_path) = franka(t.path(), "franka_db3");
    // Resampled values, statistics and shard bytes do not depend on the
    // container: only the provenance (input files) differs.
    let a = shard_bytes(&ros1);
    assert!(!a.is_empty());
    assert_eq!(a, shard_bytes(&mcap), "ROS 1 vs ROS 2 MCAP");
    assert_eq!(a, shard_bytes(&db3), "ROS 1 vs ROS 2 SQLite");
    // The 0.5 s gap in the arm topic splits the recording in two episodes.
    let m = manifest(&ros1);
    assert_eq!(m["attrs"]["episodes"], 2, "{}", m["attrs"]);
    reference(&ros1, "franka", &[ros1_path]);
    reference(&mcap, "franka", &[mcap_path]);
    reference(&db3, "franka", &[db3_path]);
}

#[test]
fn later_passes_replay_the_kept_episodes_instead_of_the_recording() {
    let t = tempfile::tempdir().unwrap();
    let dir = t.path().join("recordings");
    std::fs::create_dir_all(&dir).unwrap();
    let rec = dir.join("franka_ros1.bag");
    std::fs::copy(bags().join("generated/franka_ros1.bag"), &rec).unwrap();
    let cfg = config_from(
        t.path(),
        "bag-franka.toml",
        &[(
            &format!("\"{}/tests/data/bags/generated\"", repo().display()),
            &format!("{:?}", dir.display().to_string()),
        )],
    );
    let out = t.path().join("out");
    assert!(ingest(&cfg, &out, &[]).status.success());
    let want = shard_bytes(&out);
    let kept = out.join("_jobs/stats/episodes/u000000.bin");
    assert!(kept.exists());
    // Redo only the chunk pass, over a recording whose message bytes are
    // now damaged (a fresh ingest of it fails): it reads the kept
    // episodes, so the chunks are the ones of the intact recording.
    let mut b = std::fs::read(&rec).unwrap();
    let n = b.len();
    for k in (n * 3 / 10..n * 6 / 10).step_by(97) {
        b[k] ^= 0x55;
    }
    std::fs::write(&rec, &b).unwrap();
    let fresh = ingest(&cfg, &t.path().join("fresh"), &[]);
    assert_eq!(fresh.status.code(), Some(2), "{}", text(&fresh));
    let redo_chunks = || {
        std::fs::remove_dir_all(out.join("_jobs/chunks")).unwrap();
        for (name, _) in shard_bytes(&out) {
            if name.ends_with(".parquet") {
                std::fs::remove_file(out.join(name)).unwrap();
            }
        }
        std::fs::remove_file(out.join("manifest.json")).unwrap();
        ingest(&cfg, &out, &[])
    };
    let o = redo_chunks();
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("ingest.chunks: 1 units planned, 0 already done, 1 ran"));
    assert_eq!(shard_bytes(&out), want);
    // A damaged kept file is not trusted: the pass reads the recording
    // (intact again) and says so.
    std::fs::copy(bags().join("generated/franka_ros1.bag"), &rec).unwrap();
    let mut k = std::fs::read(&kept).unwrap();
    let mid = k.len() / 2;
    k[mid] ^= 1;
    std::fs::write(&kept, &k).unwrap();
    let o = redo_chunks();
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("checksum mismatch: reading the source again"),
        "{}",
        text(&o)
    );
    assert_eq!(shard_bytes(&out), want);
}

/// Every record of a dataset in manifest order, and its attrs.
fn records_of(ds: &Path) -> (Vec<arrow_array::RecordBatch>, serde_json::Value) {
    let d = shards::ShardDataset::open(ds).unwrap();
    let rows = d.iter().map(|b| b.unwrap()).collect();
    (rows, manifest(ds)["attrs"].clone())
}

#[test]
fn a_recording_split_into_ranges_gives_the_records_of_one_unit_and_survives_a_crash() {
    let t = tempfile::tempdir().unwrap();
    let one = config_from(t.path(), "bag-franka.toml", &[]);
    // 20 start frames per chunk unit: the recording's two episodes (105
    // frames) become 6 range units.
    let ranged = ranged_franka_config(t.path(), 20);
    let (a, b) = (t.path().join("one"), t.path().join("ranged"));
    assert!(ingest(&one, &a, &[]).status.success());
    let o = ingest(&ranged, &b, &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("ingest.chunks: 6 units planned"),
        "{}",
        text(&o)
    );
    let (ra, aa) = records_of(&a);
    let (rb, ab) = records_of(&b);
    let cat = |r: &[arrow_array::RecordBatch]| {
        arrow_select::concat::concat_batches(&r[0].schema(), r).unwrap()
    };
    assert_eq!(cat(&ra), cat(&rb), "records");
    assert_eq!(aa, ab, "attrs (episodes, frames, read counts)");
    assert_eq!(
        std::fs::read(a.join("stats.json")).unwrap(),
        std::fs::read(b.join("stats.json")).unwrap()
    );
    // Killed while publishing the third range's shard (one worker, so the
    // first two ranges are done), then resumed: the files of the
    // uninterrupted ranged run, byte for byte.
    let c = t.path().join("crashed");
    let crash = [("PIPELINE_CRASH_AT", "shard.before_publish:3")];
    let o = job_command_env("ingest", &ranged, &c, &["--workers", "1"], &crash);
    assert!(!o.status.success(), "the crash point was not reached");
    let o = ingest(&ranged, &c, &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("ingest.chunks: 6 units planned, 2 already done, 4 ran"),
        "{}",
        text(&o)
    );
    assert_eq!(dataset_files(&c), dataset_files(&b));
}

#[test]
fn a_bad_recording_fails_its_unit_and_the_others_are_ingested() {
    let t = tempfile::tempdir().unwrap();
    let dir = t.path().join("recordings");
    std::fs::create_dir_all(&dir).unwrap();
    let good = std::fs::read(bags().join("generated/franka_ros1.bag")).unwrap();
    std::fs::write(dir.join("a_good.bag"), &good).unwrap();
    // Cut mid-way through: the reader must say where, not panic.
    std::fs::write(dir.join("b_truncated.bag"), &good[..good.len() / 2]).unwrap();
    std::fs::write(dir.join("c_good.bag"), &good).unwrap();
    let cfg = config_from(
        t.path(),
        "bag-franka.toml",
        &[
            (
                &format!("\"{}/tests/data/bags/generated\"", repo().display()),
                &format!("{:?}", dir.display().to_string()),
            ),
            ("files = [\"franka_ros1.bag\"]\n", ""),
        ],
    );
    // One unit per recording.
    let mut text_cfg = std::fs::read_to_string(&cfg).unwrap();
    text_cfg.push_str("\n[units]\nframes_per_unit = 1\n");
    std::fs::write(&cfg, text_cfg).unwrap();
    let out = t.path().join("out");
    let o = ingest(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("b_truncated.bag"), "{err}");
    let m = manifest(&out);
    // Both good recordings, each split by the gap in two episodes.
    assert_eq!(m["attrs"]["episodes"], 4, "{}", m["attrs"]);
    let failed = m["attrs"]["failed_units"].to_string();
    assert!(failed.contains("b_truncated.bag"), "{failed}");
}

#[test]
fn a_wrong_serialization_format_is_rejected_by_name() {
    let t = tempfile::tempdir().unwrap();
    let bag = bags().join("rosbag2/rosbag2_tests/resources/mcap/wrong_rmw_test");
    let cfg = t.path().join("wrong.toml");
    std::fs::write(
        &cfg,
        format!(
            r#"
[[sources]]
name = "wrong"
type = "bag"
path = {:?}
embodiment = "test"
fps = 10
instruction = "none"
[sources.bag]
[[sources.bag.action]]
topic = "/test_topic"
field = "int32_value"
slots = ["right_arm.0"]
"#,
            bag.display().to_string()
        ),
    )
    .unwrap();
    let o = ingest(&cfg, &t.path().join("out"), &[]);
    assert_ne!(o.status.code(), Some(0), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("wrong_rmw_test"), "{err}");
    assert!(err.contains("serialization"), "{err}");
}

#[test]
fn a_sorting_warning_is_printed_once_per_topic_and_recording() {
    // /franka/joint_states is mapped twice (action and state) and read by
    // both passes; its 2 out-of-order stamps are one fact about the file.
    let t = tempfile::tempdir().unwrap();
    let cfg = config_from(
        t.path(),
        "bag-franka.toml",
        &[(
            "slots = [\"right_ee_quat.0-3\"]\ninterp = \"quat\"\n",
            "slots = [\"right_ee_quat.0-3\"]\ninterp = \"quat\"\n\n[[sources.bag.state]]\n\
             topic = \"/franka/joint_states\"\nfield = \"position\"\nindices = [0, 1, 2, 3, 4, 5, 6]\n\
             slots = [\"right_arm.0-6\"]\n",
        )],
    );
    let o = ingest(&cfg, &t.path().join("out"), &[]);
    assert!(o.status.success(), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    let w = "topic /franka/joint_states: 2 messages out of time order (sorted)";
    assert_eq!(err.matches(w).count(), 1, "{err}");
}

#[test]
fn camera_topics_become_frame_references_equal_to_rosbags() {
    let t = tempfile::tempdir().unwrap();
    let script = repo().join("tests/python/camera_bag.py");
    let w = std::process::Command::new(python())
        .arg(&script)
        .args(["write", t.path().to_str().unwrap()])
        .output()
        .unwrap();
    assert!(w.status.success(), "{}", text(&w));
    let cfg = t.path().join("cam.toml");
    let toml = format!(
        r#"
[[sources]]
name = "cam"
type = "bag"
path = "{}"
embodiment = "franka_panda"
fps = 50.0
instruction = "look"
[sources.bag]
cameras = ["/camera/image_raw/compressed"]
[[sources.bag.action]]
topic = "/arm/joint_states"
field = "position"
names = ["j0", "j1", "j2"]
slots = ["right_arm.0-2"]
[chunk]
horizon = 10
"#,
        t.path().display()
    );
    std::fs::write(&cfg, toml).unwrap();
    let out = t.path().join("out");
    let o = ingest(&cfg, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let c = std::process::Command::new(python())
        .arg(&script)
        .args(["check", out.to_str().unwrap()])
        .arg(t.path().join("cam_bag"))
        .output()
        .unwrap();
    assert!(c.status.success(), "{}", text(&c));
    println!("{}", String::from_utf8_lossy(&c.stdout).trim());
    // The referenced messages decode to the images rosbags reads.
    let images = t.path().join("images");
    let ff = ffmpeg();
    let o = run(&[
        "frames",
        "--from",
        out.to_str().unwrap(),
        "--video-root",
        t.path().to_str().unwrap(),
        "--out",
        images.to_str().unwrap(),
        "--ffmpeg",
        ff.to_str().unwrap(),
        "--no-progress",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    check_frames(&images, t.path(), 448);
    // Exported to LeRobot, the camera topic becomes a video, one frame per
    // exported frame, each the image rosbags reads for that moment.
    let lerobot = t.path().join("lerobot");
    let o = run(&[
        "export",
        "lerobot",
        "--from",
        out.to_str().unwrap(),
        "--out",
        lerobot.to_str().unwrap(),
        "--ffmpeg",
        ff.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let c = std::process::Command::new(python())
        .arg(&script)
        .args(["export", lerobot.to_str().unwrap()])
        .arg(t.path().join("cam_bag"))
        .output()
        .unwrap();
    assert!(c.status.success(), "{}", text(&c));
    println!("{}", String::from_utf8_lossy(&c.stdout).trim());
    // A camera topic the recording lacks is named with the topics it has.
    let bad = t.path().join("bad.toml");
    let cfg_text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(
        &bad,
        cfg_text.replace("/camera/image_raw/compressed", "/cam/none"),
    )
    .unwrap();
    let o = ingest(&bad, &t.path().join("bad-out"), &[]);
    assert!(!o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("topic /cam/none is not in the recording"),
        "{}",
        text(&o)
    );
}
