//! `pipeline export lerobot` against what our code did not write: the
//! bundled LeRobot datasets (SO-101 v3.0, Unitree G1 v2.1 with its two
//! published videos) and ALOHA / ARX HDF5 files written by h5py. Each
//! export is checked by lerobot-doctor (no FAIL) and by
//! tests/python/check_export.py (pyarrow, numpy, h5py: frames against the
//! raw source, stats against numpy, LeRobot-rule windows against the
//! chunk rows). A source file changed after ingest must fail the export,
//! naming the file, and leave nothing at the output.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::*;

fn write(dir: &Path, name: &str, body: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, body).unwrap();
    p
}

/// Ingest `cfg` into `dir/chunks`.
fn ingest_to(dir: &Path, cfg: &Path) -> PathBuf {
    let out = dir.join("chunks");
    let o = ingest(cfg, &out, &[]);
    assert!(o.status.success(), "ingest failed\n{}", text(&o));
    out
}

fn export(from: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "export",
        "lerobot",
        "--from",
        from.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run(&args)
}

fn export_ok(from: &Path, out: &Path) -> String {
    let o = export(from, out, &[]);
    assert!(o.status.success(), "export failed\n{}", text(&o));
    text(&o)
}

fn venv_bin(name: &str) -> PathBuf {
    python().parent().unwrap().join(name)
}

/// lerobot-doctor's verdicts (`check --json`); panics on any FAIL.
fn doctor(dataset: &Path) -> serde_json::Value {
    let o = Command::new(venv_bin("lerobot-doctor"))
        .args(["check", dataset.to_str().unwrap(), "--json"])
        .output()
        .expect("lerobot-doctor runs");
    let report: serde_json::Value = serde_json::from_slice(&o.stdout)
        .unwrap_or_else(|e| panic!("doctor JSON: {e}\n{}", text(&o)));
    let fails: Vec<&serde_json::Value> = report["checks"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["severity"] == "FAIL")
        .collect();
    assert!(fails.is_empty(), "lerobot-doctor FAIL: {fails:#?}");
    eprintln!(
        "doctor {}: {}",
        dataset.display(),
        serde_json::to_string(&report["summary"]).unwrap()
    );
    report
}

fn doctor_check<'a>(report: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    report["checks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .unwrap_or_else(|| panic!("no doctor check {name}"))
}

/// tests/python/check_export.py; returns its summary line.
fn check_export(export: &Path, chunks: &Path, source: &str, kind: &str) -> serde_json::Value {
    let o = Command::new(python())
        .arg(repo().join("tests/python/check_export.py"))
        .args([export, chunks])
        .args([source, kind])
        .output()
        .expect("check_export.py runs");
    assert!(o.status.success(), "check_export.py failed\n{}", text(&o));
    eprintln!(
        "check_export {source}: {}",
        String::from_utf8_lossy(&o.stdout)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

fn so101_config(dir: &Path, root: &Path) -> PathBuf {
    let body = format!(
        "[[sources]]\nname = \"so101\"\ntype = \"lerobot\"\npath = \"{}\"\n\
         embodiment = \"so101_follower\"\nmissing_videos = \"expected\"\n\
         slots.action = [\"right_arm.0-4\", \"right_gripper.0\"]\n\n[chunk]\nhorizon = 16\nstride = 1\n",
        root.display()
    );
    write(dir, "so101.toml", &body)
}

/// Every file under `dir`, relative, with its bytes.
fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn so101_export_passes_doctor_and_equals_its_source() {
    let t = tempfile::tempdir().unwrap();
    let root = repo().join("data/lerobot-v30-so101");
    let chunks = ingest_to(t.path(), &so101_config(t.path(), &root));
    let out = t.path().join("so101-lerobot");
    export_ok(&chunks, &out);
    let report = doctor(&out);
    assert_eq!(report["total_frames"], 1492);
    let r = check_export(
        &out,
        &chunks,
        "so101",
        &format!("lerobot:{}", root.display()),
    );
    assert_eq!(
        (r["frames"].as_u64(), r["episodes"].as_u64()),
        (Some(1492), Some(4))
    );
    // Same bytes again, whatever the thread count; an existing output
    // needs --force.
    let again = t.path().join("again");
    let o = pipeline()
        .env("RAYON_NUM_THREADS", "1")
        .args(["export", "lerobot", "--from", chunks.to_str().unwrap()])
        .args(["--out", again.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(tree(&out) == tree(&again), "two exports differ");
    let o = export(&chunks, &out, &[]);
    assert!(
        !o.status.success() && text(&o).contains("--force"),
        "{}",
        text(&o)
    );
}

#[test]
fn so101_unified_names_are_the_mapped_slots() {
    let t = tempfile::tempdir().unwrap();
    let root = repo().join("data/lerobot-v30-so101");
    let chunks = ingest_to(t.path(), &so101_config(t.path(), &root));
    let out = t.path().join("unified");
    let o = export(&chunks, &out, &["--names", "unified"]);
    assert!(o.status.success(), "{}", text(&o));
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
    let names = &info["features"]["action"]["names"];
    let want = [
        "right_arm.0",
        "right_arm.1",
        "right_arm.2",
        "right_arm.3",
        "right_arm.4",
        "right_gripper.0",
    ];
    assert_eq!(names, &serde_json::json!(want));
}

fn g1_config(dir: &Path, select: &str) -> PathBuf {
    let body = format!(
        "[[sources]]\nname = \"g1\"\ntype = \"lerobot\"\npath = \"{}\"\n\
         embodiment = \"unitree_g1_inspire\"\nmissing_videos = \"expected\"\n{select}\n\
         slots.action = [\"left_arm.0-6\", \"right_arm.0-6\", \"left_hand.0-5\", \"right_hand.0-5\"]\n\n\
         [chunk]\nhorizon = 30\nstride = 2\n",
        g1().display()
    );
    write(dir, "g1.toml", &body)
}

#[test]
fn g1_episodes_with_videos_keep_their_camera() {
    let t = tempfile::tempdir().unwrap();
    let chunks = ingest_to(t.path(), &g1_config(t.path(), "episodes = [1, 2]"));
    let out = t.path().join("g1-lerobot");
    export_ok(&chunks, &out);
    let key = "observation.images.cam_high";
    for (i, ep) in [1, 2].iter().enumerate() {
        let src = g1().join(format!("videos/chunk-000/{key}/episode_{ep:06}.mp4"));
        let dst = out.join(format!("videos/{key}/chunk-000/file-{i:03}.mp4"));
        assert_eq!(std::fs::read(src).unwrap(), std::fs::read(dst).unwrap());
    }
    let report = doctor(&out);
    let videos = doctor_check(&report, "Video Integrity");
    assert_eq!(videos["severity"], "PASS", "{videos:#}");
    let r = check_export(&out, &chunks, "g1", &format!("lerobot:{}", g1().display()));
    assert_eq!(r["episodes"].as_u64(), Some(2));
}

#[test]
fn g1_camera_missing_for_some_episodes_is_left_out_with_a_warning() {
    let t = tempfile::tempdir().unwrap();
    let chunks = ingest_to(t.path(), &g1_config(t.path(), "max_episodes = 3"));
    let out = t.path().join("g1-lerobot");
    let log = export_ok(&chunks, &out);
    assert!(
        log.contains("video files missing for 1 of 3 exported episodes"),
        "{log}"
    );
    assert!(!out.join("videos").exists());
    let info = std::fs::read_to_string(out.join("meta/info.json")).unwrap();
    assert!(!info.contains("\"video\""), "{info}");
    doctor(&out);
    check_export(&out, &chunks, "g1", &format!("lerobot:{}", g1().display()));
}

/// The h5py-written HDF5 fixtures (tests/fixtures/make_hdf5_fixtures.py)
/// under `dir/fixtures`, and the text of `configs/<config>` pointing at them.
fn fixture_config(dir: &Path, config: &str) -> (PathBuf, String) {
    let fx = dir.join("fixtures");
    let o = Command::new(python())
        .arg(repo().join("tests/fixtures/make_hdf5_fixtures.py"))
        .arg(&fx)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let cfg = std::fs::read_to_string(repo().join("configs").join(config))
        .unwrap()
        .replace("\"../out/fixtures/hdf5/", &format!("\"{}/", fx.display()));
    (fx, cfg)
}

/// ALOHA and ARX X7s HDF5 files written by h5py
/// (tests/fixtures/make_hdf5_fixtures.py), ingested with
/// configs/aloha-fixture.toml: two sources, so two LeRobot datasets.
#[test]
fn aloha_and_arx_hdf5_export_one_dataset_per_source() {
    let t = tempfile::tempdir().unwrap();
    let (fx, cfg) = fixture_config(t.path(), "aloha-fixture.toml");
    let chunks = ingest_to(t.path(), &write(t.path(), "aloha.toml", &cfg));
    let out = t.path().join("hdf5-lerobot");
    export_ok(&chunks, &out);
    let report = doctor(&out.join("aloha"));
    assert_eq!(doctor_check(&report, "Video Integrity")["severity"], "PASS");
    doctor(&out.join("arx_x7s"));
    // The cameras' image rows, encoded: PyAV decodes each episode's file to
    // its frames, each the HDF5 row Pillow decodes (lossy, same picture).
    let o = Command::new(python())
        .arg(repo().join("tests/python/check_encoded_video.py"))
        .arg(out.join("aloha"))
        .arg(fx.join("aloha"))
        .arg("observation.images.cam_high")
        .arg("/observations/images/cam_high")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    println!("{}", String::from_utf8_lossy(&o.stdout).trim());
    let aloha = format!("aloha:{}", fx.join("aloha").display());
    let r = check_export(&out.join("aloha"), &chunks, "aloha", &aloha);
    assert!(r["frames"].as_u64().unwrap() > 0);
    let arx = format!("arx:{}:3", fx.join("arx-x7s").display());
    check_export(&out.join("arx_x7s"), &chunks, "arx_x7s", &arx);
}

#[test]
fn a_source_file_changed_after_ingest_fails_naming_it() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path().join("so101-copy");
    let src = repo().join("data/lerobot-v30-so101");
    for (rel, bytes) in tree(&src) {
        let p = root.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    }
    let chunks = ingest_to(t.path(), &so101_config(t.path(), &root));
    let data = root.join("data/chunk-000/file-000.parquet");
    let mut bytes = std::fs::read(&data).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&data, &bytes).unwrap();
    let out = t.path().join("out");
    let o = export(&chunks, &out, &[]);
    let msg = text(&o);
    assert_eq!(o.status.code(), Some(1), "{msg}");
    assert!(msg.contains("data/chunk-000/file-000.parquet"), "{msg}");
    assert!(msg.contains("changed since the dataset was made"), "{msg}");
    assert!(!out.exists(), "a failed export left {}", out.display());
    assert!(!t.path().join("out.tmp-export").exists());
}

#[test]
fn a_ros_bag_and_agibot_world_export_pass_doctor() {
    let t = tempfile::tempdir().unwrap();
    // The Franka recording: frames against rosbags + numpy's resampling.
    let cfg = std::fs::read_to_string(repo().join("configs/bag-franka.toml"))
        .unwrap()
        .replace(
            "\"../tests/data/bags/generated\"",
            &format!("\"{}/tests/data/bags/generated\"", repo().display()),
        );
    let chunks = ingest_to(t.path(), &write(t.path(), "bag.toml", &cfg));
    let out = t.path().join("bag-lerobot");
    export_ok(&chunks, &out);
    doctor(&out);
    let rec = repo().join("tests/data/bags/generated/franka_ros1.bag");
    let r = check_export(&out, &chunks, "franka", &format!("bag:{}", rec.display()));
    assert_eq!(r["episodes"], 2, "{r}");

    // AgiBot World: its fixture videos are stand-in files ffmpeg cannot
    // read, so the cameras are left out with a warning.
    let (_, cfg) = fixture_config(t.path(), "agibot-fixture.toml");
    let dir = t.path().join("agibot");
    std::fs::create_dir_all(&dir).unwrap();
    let chunks = ingest_to(&dir, &write(&dir, "agibot.toml", &cfg));
    let out = t.path().join("agibot-lerobot");
    let log = export_ok(&chunks, &out);
    assert!(log.contains("cannot read"), "{log}");
    let mut exported = 0;
    for e in std::fs::read_dir(&out).unwrap() {
        doctor(&e.unwrap().path());
        exported += 1;
    }
    assert!(exported >= 2, "one LeRobot dataset per AgiBot source");
}
