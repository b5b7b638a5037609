//! `pipeline frames`: the video frames a chunk dataset references, decoded
//! by ffmpeg into an `images` dataset, checked frame by frame against PyAV
//! (tests/python/check_frames.py), with a missing video as per-record
//! errors and a rerun that resumes to the same bytes.

mod common;

use std::path::{Path, PathBuf};

use common::*;

fn g1() -> PathBuf {
    repo().join("data/lerobot-v21-unitree-g1")
}

/// G1 episodes 1, 2 (their head-camera videos are published) and 3 (not).
fn chunks(dir: &Path) -> PathBuf {
    let cfg = std::fs::read_to_string(repo().join("configs/demo-g1.toml"))
        .unwrap()
        .replace("\"../data/", &format!("\"{}/data/", repo().display()))
        .replace(
            "embodiment = \"unitree_g1_inspire\"",
            "embodiment = \"unitree_g1_inspire\"\nepisodes = [1, 2, 3]",
        );
    let p = dir.join("g1.toml");
    std::fs::write(&p, cfg).unwrap();
    let out = dir.join("chunks");
    let o = ingest(&p, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    out
}

fn frames(from: &Path, out: &Path) -> std::process::Output {
    run(&[
        "frames",
        "--from",
        from.to_str().unwrap(),
        "--video-root",
        g1().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--ffmpeg",
        ffmpeg().to_str().unwrap(),
        "--no-progress",
    ])
}

#[test]
fn referenced_frames_are_the_frames_pyav_decodes_and_a_missing_video_fails_its_records() {
    let t = tempfile::tempdir().unwrap();
    let chunks = chunks(t.path());
    let out = t.path().join("images");
    let o = frames(&chunks, &out);
    // Episode 3's video is not published: its frames fail by name, exit 2.
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("episode_000003.mp4: frame 0: no such file"),
        "{}",
        text(&o)
    );
    check_frames(&out, &g1(), 448);
    // One image per distinct referenced frame: stride 1, one camera, so one
    // per chunk of episodes 1 and 2; episode 3's all failed.
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    let per_episode = |ep: i64| {
        let q = run(&[
            "query",
            chunks.to_str().unwrap(),
            &format!("SELECT COUNT(*) AS n FROM data WHERE episode_index = {ep}"),
            "--format",
            "jsonl",
        ]);
        assert!(q.status.success(), "{}", text(&q));
        let v: serde_json::Value =
            serde_json::from_str(String::from_utf8_lossy(&q.stdout).trim()).unwrap();
        v["n"].as_u64().unwrap()
    };
    assert_eq!(m["attrs"]["images"], per_episode(1) + per_episode(2));
    assert_eq!(m["attrs"]["skipped"], per_episode(3));
    // A rerun finds every unit done and commits the same bytes.
    let before = std::fs::read(out.join("manifest.json")).unwrap();
    let o = frames(&chunks, &out);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains(" 0 ran, 0 failed"), "{}", text(&o));
    assert_eq!(std::fs::read(out.join("manifest.json")).unwrap(), before);
}

#[test]
fn a_mixed_stream_hands_back_the_extracted_frames() {
    // Embodied questions over the G1 chunks, mixed into a stream; the
    // trainer's reader, given the images dataset, attaches each
    // observation's JPEG (tests/python/check_stream_images.py).
    let t = tempfile::tempdir().unwrap();
    let chunks = chunks(t.path());
    let images = t.path().join("images");
    assert_eq!(frames(&chunks, &images).status.code(), Some(2));
    let vqa = t.path().join("vqa");
    let o = run(&[
        "make-embodied-vqa",
        "--chunks",
        chunks.to_str().unwrap(),
        "--out",
        vqa.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let cfg = t.path().join("mix.toml");
    std::fs::write(
        &cfg,
        format!(
            "seed = 0\nglobal_batch = 4\nsteps_per_unit = 2\n\n[[sources]]\nid = \"embodied\"\n\
             path = \"{}\"\n\n[[stage]]\nid = 2\nname = \"s\"\nsteps = 4\n\n\
             [[stage.sources]]\nsource = \"embodied\"\nweight = 1.0\n",
            vqa.display()
        ),
    )
    .unwrap();
    let mixed = t.path().join("mixed");
    let o = run(&[
        "mix",
        "--stage",
        "2",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        mixed.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let c = std::process::Command::new(python())
        .arg(repo().join("tests/python/check_stream_images.py"))
        .args([&mixed, &images])
        .output()
        .unwrap();
    assert!(c.status.success(), "{}", text(&c));
    println!("{}", String::from_utf8_lossy(&c.stdout).trim());
}

#[test]
fn eriq_benchmark_images_are_the_frames_pyav_decodes() {
    // make-eriq's held-out files name their images by reference; frames
    // takes the folder of ERIQ JSON files as input and extracts every
    // distinct one (episode 3's video is not published: those fail).
    let t = tempfile::tempdir().unwrap();
    let chunks = chunks(t.path());
    let mc = t.path().join("mc");
    let o = run(&[
        "make-eriq",
        "--chunks",
        chunks.to_str().unwrap(),
        "--out",
        mc.to_str().unwrap(),
        "--eval-fraction",
        "0.9",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let mut refs = std::collections::BTreeSet::new();
    let mut records = 0;
    for f in std::fs::read_dir(mc.join("eriq")).unwrap() {
        let f = f.unwrap().path();
        if f.extension().is_some_and(|e| e == "json") {
            let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&f).unwrap()).unwrap();
            for q in v.as_array().unwrap() {
                records += 1;
                for i in q["image"].as_array().unwrap() {
                    refs.insert(i.as_str().unwrap().to_string());
                }
            }
        }
    }
    let out = t.path().join("images");
    let o = frames(&mc.join("eriq"), &out);
    assert!(matches!(o.status.code(), Some(0 | 2)), "{}", text(&o));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    let a = &m["attrs"];
    assert_eq!(
        (&a["source_kind"], &a["source"]["rows"]),
        (&serde_json::json!("eriq"), &serde_json::json!(records))
    );
    let (images, skipped) = (
        a["images"].as_u64().unwrap(),
        a["skipped"].as_u64().unwrap(),
    );
    assert_eq!(images + skipped, refs.len() as u64, "{a}");
    assert!(images > 0, "{a}");
    assert_eq!(o.status.code(), Some(if skipped > 0 { 2 } else { 0 }));
    check_frames(&out, &g1(), 448);
}
