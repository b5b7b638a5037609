//! HDF5 sources through the `pipeline` binary: AgiBot World (`agibot`) and
//! ALOHA / ARX X7s (`aloha`), on fixtures that tests/fixtures/
//! make_hdf5_fixtures.py builds from the bundled real G1 trajectories and
//! BridgeData JPEGs (see tests/fixtures/README.md), plus damaged variants.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use arrow_array::{
    Array, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, ListArray, RecordBatch,
    StringArray, StructArray,
};
use common::*;

/// The fixtures, built once per test binary into a temporary folder.
fn fixtures() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let t = tempfile::tempdir().unwrap();
        let o = std::process::Command::new(python())
            .arg(repo().join("tests/fixtures/make_hdf5_fixtures.py"))
            .arg(t.path())
            .output()
            .expect("fixture script runs");
        assert!(
            o.status.success() && t.path().join("DONE").exists(),
            "tests/fixtures/make_hdf5_fixtures.py failed (is h5py installed in the venv? \
             run scripts/setup.sh)\n{}",
            text(&o)
        );
        t
    })
    .path()
}

/// A committed config with its fixture paths pointed at the built fixtures.
fn config_from(dir: &Path, committed: &str, extra: &[(&str, &str)]) -> PathBuf {
    let mut cfg = std::fs::read_to_string(repo().join("configs").join(committed)).unwrap();
    cfg = cfg.replace(
        "\"../out/fixtures/hdf5/",
        &format!("\"{}/", fixtures().display()),
    );
    for (a, b) in extra {
        assert!(cfg.contains(a), "{a:?} not in {committed}");
        cfg = cfg.replace(a, b);
    }
    let p = dir.join(committed);
    std::fs::write(&p, cfg).unwrap();
    p
}

fn write_config(dir: &Path, text: &str) -> PathBuf {
    let p = dir.join("cfg.toml");
    std::fs::write(
        &p,
        text.replace("FIXTURES", &fixtures().display().to_string()),
    )
    .unwrap();
    p
}

fn col<'a, T: 'static>(b: &'a RecordBatch, name: &str) -> &'a T {
    b.column_by_name(name)
        .unwrap()
        .as_any()
        .downcast_ref::<T>()
        .unwrap()
}

#[derive(Debug, Clone)]
struct Row {
    dataset: String,
    episode: i64,
    start: i64,
    instruction: String,
    subtask: Option<String>,
    skill: Option<String>,
    /// H x 49, normalized
    actions: Vec<f32>,
    action_mask: Vec<bool>,
    state: Vec<f32>,
    /// (camera, path, frame_index)
    video: Vec<(String, String, i64)>,
}

fn rows(dir: &Path) -> Vec<Row> {
    let ds = shards::ShardDataset::open(dir).unwrap();
    let mut out = Vec::new();
    for b in ds.iter() {
        let b = b.unwrap();
        let dset = col::<StringArray>(&b, "dataset");
        let ep = col::<Int64Array>(&b, "episode_index");
        let st = col::<Int64Array>(&b, "start_frame");
        let ins = col::<StringArray>(&b, "instruction");
        let sub = col::<StringArray>(&b, "subtask");
        let skill = col::<StringArray>(&b, "skill");
        let acts = col::<FixedSizeListArray>(&b, "actions");
        let amask = col::<FixedSizeListArray>(&b, "action_mask");
        let state = col::<FixedSizeListArray>(&b, "state");
        let vid = col::<ListArray>(&b, "video");
        let f32s = |l: &FixedSizeListArray, r: usize| -> Vec<f32> {
            let v = l.value(r);
            v.as_any()
                .downcast_ref::<Float32Array>()
                .unwrap()
                .values()
                .to_vec()
        };
        for r in 0..b.num_rows() {
            let v = vid.value(r);
            let v = v.as_any().downcast_ref::<StructArray>().unwrap();
            let cam = v.column(0).as_any().downcast_ref::<StringArray>().unwrap();
            let path = v.column(1).as_any().downcast_ref::<StringArray>().unwrap();
            let fi = v.column(2).as_any().downcast_ref::<Int64Array>().unwrap();
            let m = amask.value(r);
            let m = m.as_any().downcast_ref::<BooleanArray>().unwrap();
            out.push(Row {
                dataset: dset.value(r).to_string(),
                episode: ep.value(r),
                start: st.value(r),
                instruction: ins.value(r).to_string(),
                subtask: (!sub.is_null(r)).then(|| sub.value(r).to_string()),
                skill: (!skill.is_null(r)).then(|| skill.value(r).to_string()),
                actions: f32s(acts, r),
                action_mask: (0..m.len()).map(|i| m.value(i)).collect(),
                state: f32s(state, r),
                video: (0..v.len())
                    .map(|i| {
                        (
                            cam.value(i).to_string(),
                            path.value(i).to_string(),
                            fi.value(i),
                        )
                    })
                    .collect(),
            });
        }
    }
    out
}

fn slot(name: &str) -> usize {
    records::slots::slot_index(name).unwrap()
}

/// Raw value of a normalized one (FORMAT.md inverse).
fn denorm(stats: &records::StatsFile, emb: &str, field: &str, name: &str, y: f32) -> f64 {
    let e = &stats.embodiments[emb];
    let list = if field == "action" {
        &e.action
    } else {
        &e.state
    };
    let s = &list.iter().find(|s| s.slot == name).unwrap().stats;
    (y as f64 + 1.0) / 2.0 * (s.q99 - s.q01) + s.q01
}

fn failed_lines(o: &std::process::Output) -> Vec<String> {
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .filter(|l| l.contains("FAILED"))
        .map(String::from)
        .collect()
}

/// Runs tests/python/check_hdf5_chunks.py (h5py + numpy, from the config
/// alone) on an ingested dataset and returns its report.
fn python_check(cfg: &Path, out: &Path) -> String {
    let o = std::process::Command::new(python())
        .arg(repo().join("tests/python/check_hdf5_chunks.py"))
        .arg(cfg)
        .arg(out)
        .output()
        .expect("python runs");
    assert!(o.status.success(), "independent check failed\n{}", text(&o));
    let report = String::from_utf8_lossy(&o.stdout).to_string();
    println!("{report}");
    report
}

#[test]
fn agibot_fixture_ingests_subtasks_held_commands_and_provenance() {
    let t = tempfile::tempdir().unwrap();
    let cfg = config_from(t.path(), "agibot-fixture.toml", &[]);
    let out = t.path().join("o");
    let o = ingest(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let v = run(&["shards", "verify", out.to_str().unwrap()]);
    assert!(v.status.success(), "{}", text(&v));

    // Beta: 1990 + 640 frames; aligned: 554; sparse: G1 episodes 0-2
    // (479 + 393 + 343 frames); hands: G1 episodes 3-4; stride 1.
    let m = shards::Manifest::load(&out).unwrap();
    assert_eq!(m.attrs["episodes"], 8);
    let frames = m.attrs["frames"].as_u64().unwrap();
    assert_eq!(m.total_rows, frames);
    let srcs = m.attrs["sources"].as_array().unwrap();
    let names: Vec<&str> = srcs.iter().map(|s| s["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        [
            "agibot_beta",
            "agibot_aligned",
            "agibot_sparse",
            "agibot_hands"
        ]
    );
    assert_eq!(
        (srcs[0]["frames"].as_u64(), srcs[1]["frames"].as_u64()),
        (Some(1990 + 640), Some(554))
    );
    assert_eq!(srcs[2]["frames"], 479 + 393 + 343);
    assert_eq!(
        (srcs[2]["type"].as_str(), srcs[2]["gripper_unit"].as_str()),
        (Some("agibot"), Some("closure 0-1"))
    );
    assert_eq!(srcs[3]["quat_order"], "wxyz");
    // The wxyz source routes each file's w (component 0) to *_ee_quat.3.
    let hand_state: Vec<&str> = srcs[3]["state_slots"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap())
        .collect();
    assert_eq!(
        &hand_state[26..30],
        [
            "left_ee_quat.3",
            "left_ee_quat.0",
            "left_ee_quat.1",
            "left_ee_quat.2"
        ]
    );

    // Provenance: each HDF5 file and camera parameter file read, and the
    // task JSONs; the skipped task (999, not downloaded) is absent.
    let inputs: Vec<&str> = m
        .provenance
        .inputs
        .iter()
        .map(|i| i.path.as_str())
        .collect();
    let h5 = "agibot_sparse/proprio_stats/327/648641/proprio_stats.h5";
    assert!(inputs.contains(&h5), "{inputs:?}");
    let bytes =
        std::fs::read(fixtures().join("agibot-sparse/proprio_stats/327/648641/proprio_stats.h5"))
            .unwrap();
    let rec = m.provenance.inputs.iter().find(|i| i.path == h5).unwrap();
    assert_eq!(
        (rec.bytes, rec.xxh3.as_str()),
        (bytes.len() as u64, shards::xxh3_hex(&bytes).as_str())
    );
    assert!(
        inputs.contains(&"agibot_sparse/parameters/327/648641/camera/head_intrinsic_params.json")
    );
    // Beta ships them one folder deeper.
    assert!(inputs.contains(
        &"agibot_beta/parameters/327/651217/parameters/camera/head_extrinsic_params_aligned.json"
    ));
    assert!(inputs.contains(&"agibot_sparse/task_info/task_327.json"));
    assert!(inputs.contains(&"agibot_hands/task_info/task_351.json"));
    assert!(inputs.contains(&"agibot_beta/proprio_stats/327/651217/proprio_stats.h5"));
    assert!(!inputs.iter().any(|p| p.contains("999")));

    let rows = rows(&out);
    let at = |ep: i64, s: i64| {
        rows.iter()
            .find(|r| r.episode == ep && r.start == s)
            .unwrap()
    };
    assert!(rows
        .iter()
        .all(|r| r.dataset != "agibot_sparse" || (648640..=648642).contains(&r.episode)));
    // Sub-tasks: thirds of the episode, text and skill at each chunk's first frame.
    let n = 479i64;
    assert_eq!(
        at(648640, 0).subtask.as_deref(),
        Some("Reach for the yellow bottle.")
    );
    assert_eq!(at(648640, 0).skill.as_deref(), Some("Reach"));
    assert_eq!(at(648640, n / 3 - 1).skill.as_deref(), Some("Reach"));
    assert_eq!(
        at(648640, n / 3).subtask.as_deref(),
        Some("Grasp the yellow bottle.")
    );
    assert_eq!(at(648640, n / 3).skill.as_deref(), Some("Pick"));
    assert_eq!(at(648640, n - 1).skill.as_deref(), Some("Lift"));
    let task = "Pick up the yellow bottle on the table.";
    assert_eq!(at(648640, 5).instruction, task);
    // scene_text = true on the hands source.
    assert_eq!(
        at(700100, 0).instruction,
        format!("{task}\nA yellow bottle stands on a white table in front of the robot.")
    );
    // One video stream per mp4, frame index = frame.
    let v = &at(648641, 40).video;
    let cams: Vec<&str> = v.iter().map(|x| x.0.as_str()).collect();
    assert_eq!(cams, ["hand_left_color", "hand_right_color", "head_color"]);
    assert_eq!(
        (v[2].1.as_str(), v[2].2),
        ("observations/327/648641/videos/head_color.mp4", 40)
    );

    // Held commands: episode 648641 has joint commands at frames 2, 5, 8, ...
    // Frames 0-4 all hold command 0 (sent at frame 2; frames 0-1 precede
    // the first command), frame 5 holds the next one.
    const S: usize = 49;
    let c = at(648641, 0);
    let arm = |step: usize| -> Vec<f32> { (0..14).map(|k| c.actions[step * S + k]).collect() };
    for step in 1..5 {
        assert_eq!(arm(step), arm(0), "step {step}");
    }
    assert_ne!(arm(5), arm(4));
    assert_eq!(arm(6), arm(5));
    assert_eq!(arm(7), arm(5));
    // The short gripper index holds values over runs of frames.
    let grip: Vec<f32> = (0..30)
        .map(|s| c.actions[s * S + slot("left_gripper.0")])
        .collect();
    let changes = grip.windows(2).filter(|w| w[0] != w[1]).count();
    assert!(changes < 29, "{grip:?}");

    // Statistics: the unified quaternion w (slot .3) is the large component
    // in both sources, whatever order the file stored it in.
    let stats = records::StatsFile::load(&out.join("stats.json")).unwrap();
    for emb in ["agibot_g1_gripper", "agibot_g1_hands"] {
        let e = &stats.embodiments[emb];
        let q = |n: &str| e.state.iter().find(|s| s.slot == n).unwrap().stats.mean;
        assert!(
            q("left_ee_quat.3") > q("left_ee_quat.0").abs() && q("left_ee_quat.3") > 0.5,
            "{emb}: w {} x {}",
            q("left_ee_quat.3"),
            q("left_ee_quat.0")
        );
    }
    let hands = &stats.embodiments["agibot_g1_hands"];
    assert_eq!(hands.action.len(), 26);

    // Every chunk of every variant against h5py + numpy (hold rule included).
    let report = python_check(&cfg, &out);
    assert_eq!(report.matches("match h5py/numpy").count(), 4, "{report}");

    // Same bytes with 2 workers.
    let out2 = t.path().join("o2");
    let o = ingest(&cfg, &out2, &["--workers", "2"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert_same_dataset(&out, &out2);
}

#[test]
fn agibot_released_layouts_hold_commands_drop_entries_past_the_end_and_measure_the_rate() {
    let t = tempfile::tempdir().unwrap();
    let cfg = config_from(t.path(), "agibot-fixture.toml", &[]);
    let out = t.path().join("o");
    let o = ingest(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let m = shards::Manifest::load(&out).unwrap();
    let src = |name: &str| -> serde_json::Value {
        m.attrs["sources"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == name)
            .unwrap()
            .clone()
    };
    // Beta: 1990 frames, 1925 joint commands (frames 24..1989); the second
    // file 640 frames, 617 commands. Held rows = frames without a command.
    let beta = src("agibot_beta");
    let held = &beta["read_counts"]["held_rows"];
    assert_eq!(held["action/joint/position"], (1990 - 1925) + (640 - 617));
    for k in [
        "action/left_effector/position",
        "action/right_effector/position",
        "action/head/position",
        "action/waist/position",
        "action/robot/velocity",
    ] {
        assert_eq!(held[k], 0, "{k}: full-length index");
    }
    assert!(beta["read_counts"].get("index_past_end").is_none());
    // No rate in the files: the median of the jittered 25-38 ms steps.
    let rate = &beta["rate"];
    assert_eq!(rate["from"], "timestamps (median step)");
    assert_eq!(
        (rate["min_step_s"].as_f64(), rate["max_step_s"].as_f64()),
        (Some(0.025), Some(0.038))
    );
    assert_eq!(rate["steps"], 1989 + 639);
    let hz = beta["fps"].as_f64().unwrap();
    assert!((29.0..31.0).contains(&hz), "{hz}");
    assert_eq!(rate["hz"].as_f64(), Some(hz));
    // Aligned: index 17..570 for 554 rows: 17 entries past the end dropped,
    // frames 0-16 held.
    let aligned = src("agibot_aligned");
    assert_eq!(
        aligned["read_counts"]["index_past_end"]["action/joint/index"],
        17
    );
    assert_eq!(
        aligned["read_counts"]["held_rows"]["action/joint/position"],
        17
    );
    let err = String::from_utf8_lossy(&o.stderr);
    let warning = "17 entries of action/joint/index are at or past the episode's 554 frames";
    assert_eq!(err.matches(warning).count(), 1, "once, not per pass\n{err}");
    assert!(err.contains("agibot-aligned/proprio_stats/390/672010/proprio_stats.h5"));

    // Beta episode 651217, first chunk: frames 0-23 precede the first joint
    // command (frame 24) and take it; the rows of those frames are zeros.
    let rows = rows(&out);
    let c = rows
        .iter()
        .find(|r| r.dataset == "agibot_beta" && r.episode == 651217 && r.start == 0)
        .unwrap();
    const S: usize = 49;
    let arm = |step: usize| -> Vec<f32> { (0..14).map(|k| c.actions[step * S + k]).collect() };
    for step in 0..24 {
        assert_eq!(arm(step), arm(24), "step {step}");
    }
    assert_ne!(arm(25), arm(24));
    // The values themselves, against h5py + numpy for every chunk.
    python_check(&cfg, &out);
}

#[test]
fn agibot_effector_forms_stand_in_for_each_other() {
    // Default tables name the combined action/effector/position: on the
    // Beta files they read the separate left/right groups; and an entry for
    // the left/right groups reads the halves of the sparse files' (N,2).
    let t = tempfile::tempdir().unwrap();
    let cfg = write_config(
        t.path(),
        r#"
[[sources]]
name = "beta_defaults"
type = "agibot"
path = "FIXTURES/agibot-beta"
embodiment = "g1"

[[sources]]
name = "sparse_split"
type = "agibot"
path = "FIXTURES/agibot-sparse"
embodiment = "g1"
agibot.tasks = [327]
agibot.action = [
  { key = "action/joint/position", slots = ["left_arm.0-6", "right_arm.0-6"] },
  { key = "action/left_effector/position", slots = ["left_gripper.0"] },
  { key = "action/right_effector/position", slots = ["right_gripper.0"] },
]
agibot.state = [{ key = "state/left_effector/position", slots = ["left_gripper.0"] }]
"#,
    );
    let out = t.path().join("o");
    let o = ingest(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let m = shards::Manifest::load(&out).unwrap();
    let srcs = m.attrs["sources"].as_array().unwrap();
    let held0 = srcs[0]["read_counts"]["held_rows"].as_object().unwrap();
    assert!(
        held0.contains_key("action/left_effector/position"),
        "{held0:?}"
    );
    assert!(!held0.contains_key("action/effector/position"), "{held0:?}");
    let held1 = srcs[1]["read_counts"]["held_rows"].as_object().unwrap();
    assert!(held1.contains_key("action/effector/position"), "{held1:?}");
    let report = python_check(&cfg, &out);
    assert_eq!(report.matches("match h5py/numpy").count(), 2, "{report}");
}

#[test]
fn a_ten_joint_hand_robot_writes_slot_table_v2_and_tokenize_reads_it() {
    let t = tempfile::tempdir().unwrap();
    let cfg = config_from(t.path(), "hands10-fixture.toml", &[]);
    let out = t.path().join("o");
    let o = ingest(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let m = shards::Manifest::load(&out).unwrap();
    assert_eq!(
        (m.attrs["slot_table"].as_str(), m.attrs["slots"].as_u64()),
        (Some("v2"), Some(85))
    );
    let names: Vec<&str> = m.attrs["slot_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    // v1's 49 slots keep their indices; the hands continue after them.
    assert_eq!(names[16], "left_hand.0");
    assert_eq!(names[21], "left_hand.5");
    assert_eq!(names[48], "base.2");
    assert_eq!((names[49], names[52]), ("left_hand.6", "left_hand.9"));
    assert_eq!((names[67], names[84]), ("right_hand.6", "right_hand.23"));
    let stats = records::StatsFile::load(&out.join("stats.json")).unwrap();
    assert_eq!(stats.slot_table, "v2");
    assert_eq!(stats.embodiments["bimanual_hands10"].action.len(), 34);
    // Values against h5py + numpy, with the v2 table from FORMAT.md.
    python_check(&cfg, &out);

    // tokenize reads v2 chunks: a two-step model, then codes.
    let fact = t.path().join("fact.toml");
    std::fs::write(
        &fact,
        format!(
            "data = \"{}\"\nout = \"{}\"\nval_fraction = 0.5\nval_max_chunks = 8\n\
             [model]\ncode_len = 2\ncode_bits = 4\nd_model = 16\nheads = 2\nenc_layers = 1\n\
             dec_layers = 1\ntime_freq_dim = 16\n[train]\nsteps = 2\nbatch_size = 4\n\
             warmup_steps = 1\n",
            out.display(),
            t.path().join("model").display()
        ),
    )
    .unwrap();
    let o = run(&[
        "train-tokenizer",
        "--config",
        fact.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let codes = t.path().join("codes");
    let model = t.path().join("model");
    let o = run(&[
        "tokenize",
        "--model",
        model.to_str().unwrap(),
        "--data",
        out.to_str().unwrap(),
        "--out",
        codes.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let c = shards::Manifest::load(&codes).unwrap();
    assert_eq!(
        (c.attrs["slot_table"].as_str(), c.attrs["slots"].as_u64()),
        (Some("v2"), Some(85))
    );
    assert_eq!(c.total_rows, m.total_rows);
}

#[test]
fn more_input_dimensions_than_slots_name_the_dimensions() {
    let t = tempfile::tempdir().unwrap();
    // A 30-joint hand: v2 has 24 per hand.
    let cfg = config_from(
        t.path(),
        "hands10-fixture.toml",
        &[(
            r#"action = ["left_arm.0-6", "left_hand.0-9", "right_arm.0-6", "right_hand.0-9"]"#,
            r#"action = ["left_arm.0-6", "left_hand.0-29"]"#,
        )],
    );
    let o = ingest(&cfg, &t.path().join("o"), &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("sources[0].slots.action")
            && e.contains("left_hand has 24 slots (left_hand.0-23)")
            && e.contains("input dimensions 31-36 (left_hand.24-29) have no slot"),
        "{e}"
    );
    // 34 values per frame, 26 slots mapped: the 8 extra dimensions are named.
    let cfg = config_from(
        t.path(),
        "hands10-fixture.toml",
        &[(
            r#"action = ["left_arm.0-6", "left_hand.0-9", "right_arm.0-6", "right_hand.0-9"]"#,
            r#"action = ["left_arm.0-6", "left_hand.0-5", "right_arm.0-6", "right_hand.0-5"]"#,
        )],
    );
    let o = ingest(&cfg, &t.path().join("o2"), &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("give 34 values per frame but sources.hands10.slots.action maps 26")
            && out.contains("input dimensions 26-33 have no slot"),
        "{out}"
    );
}

#[test]
fn aloha_and_x7s_fixtures_ingest_with_image_refs_and_future_state_actions() {
    let t = tempfile::tempdir().unwrap();
    let cfg = config_from(t.path(), "aloha-fixture.toml", &[]);
    let out = t.path().join("o");
    let o = ingest(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    // future_state: no "action equals state" warning.
    assert!(
        !String::from_utf8_lossy(&o.stderr).contains("equals"),
        "{}",
        text(&o)
    );
    let m = shards::Manifest::load(&out).unwrap();
    // ALOHA: float64 raw images, float32 padded JPEG + compress_len with
    // over-long image arrays, float64 padded JPEG without compress_len;
    // X7s: two 16-D episodes.
    assert_eq!(m.attrs["episodes"], 5);
    assert_eq!(m.attrs["failed_units"].as_array().unwrap().len(), 0);
    let srcs = m.attrs["sources"].as_array().unwrap();
    assert_eq!(
        (srcs[0]["fps"].as_f64(), srcs[1]["fps"].as_f64()),
        (Some(50.0), Some(60.0))
    );
    assert_eq!(srcs[1]["action_source"], "future_state");
    assert_eq!(srcs[1]["codebase_version"], "arx_x7s");

    let rows = rows(&out);
    let at = |d: &str, ep: i64, s: i64| {
        rows.iter()
            .find(|r| r.dataset == d && r.episode == ep && r.start == s)
            .unwrap()
    };
    // Image references: <file>#/observations/images/<cam>, frame index = step.
    for ep in 0..3 {
        let r = at("aloha", ep, 17);
        let cams: Vec<&str> = r.video.iter().map(|v| v.0.as_str()).collect();
        assert_eq!(
            cams,
            ["cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist"]
        );
        assert_eq!(
            (r.video[0].1.as_str(), r.video[0].2),
            (
                format!("episode_{ep}.hdf5#/observations/images/cam_high").as_str(),
                17
            )
        );
    }
    // Over-long image arrays are trimmed: chunks only for qpos frames.
    let last = rows
        .iter()
        .filter(|r| r.dataset == "aloha" && r.episode == 1)
        .map(|r| r.start)
        .max()
        .unwrap();
    let g1_len = |ep: usize| -> i64 {
        let l = std::fs::read_to_string(g1().join("meta/episodes.jsonl")).unwrap();
        let v: serde_json::Value = serde_json::from_str(l.lines().nth(ep).unwrap()).unwrap();
        v["length"].as_i64().unwrap()
    };
    assert_eq!(last, g1_len(11) - 1);
    // /base_action appended: base.0 and base.2 are in the action mask.
    let r = at("aloha", 0, 0);
    assert!(r.action_mask[slot("base.0")] && r.action_mask[slot("base.2")]);
    assert!(!r.action_mask[slot("base.1")] && !r.action_mask[slot("left_arm.6")]);

    // X7s future state, k = 3: the action at frame t is the state at t + 3
    // (in raw units), and the last 3 frames hold the final state.
    let stats = records::StatsFile::load(&out.join("stats.json")).unwrap();
    let x = |s: i64| at("arx_x7s", 0, s);
    for name in ["left_arm.2", "right_gripper.0", "right_arm.6"] {
        let k = slot(name);
        for s in [0i64, 10, 50] {
            let a = denorm(&stats, "arx_x7s", "action", name, x(s).actions[k]);
            let st = denorm(&stats, "arx_x7s", "state", name, x(s + 3).state[k]);
            assert!(
                (a - st).abs() < 1e-3 * (1.0 + st.abs()),
                "{name} t={s}: {a} vs {st}"
            );
        }
    }
    let n = g1_len(13);
    let tail = x(n - 4);
    const S: usize = 49;
    let k = slot("left_arm.2");
    assert_eq!(tail.actions[k], tail.actions[S + k]);
    assert_eq!(tail.actions[S + k], tail.actions[3 * S + k]);

    // Every chunk of both variants against h5py + numpy.
    let report = python_check(&cfg, &out);
    assert_eq!(report.matches("match h5py/numpy").count(), 2, "{report}");
}

#[test]
fn aloha_action_copied_from_state_warns_in_recorded_mode() {
    let t = tempfile::tempdir().unwrap();
    let cfg = write_config(
        t.path(),
        r#"
[[sources]]
name = "x7s"
type = "aloha"
path = "FIXTURES/arx-x7s"
embodiment = "arx_x7s"
instruction = "pick"
aloha.variant = "arx_x7s"
slots.action = ["left_arm.0-6", "left_gripper.0", "right_arm.0-6", "right_gripper.0"]
"#,
    );
    let o = ingest(&cfg, &t.path().join("o"), &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("/action equals /observations/qpos") && e.contains("future_state"),
        "{}",
        text(&o)
    );
    assert_eq!(e.matches("equals").count(), 1, "once per source\n{e}");
}

/// Run a bad-fixture config (one episode per unit) and check the partial
/// result: exit 2, `landed` episodes committed, and each failed episode's
/// FAILED lines containing all of its expected fragments.
fn assert_partial<S: AsRef<str>>(
    cfg: &Path,
    out: &Path,
    landed: u64,
    expect: &BTreeMap<i64, Vec<S>>,
) -> std::process::Output {
    let o = ingest(cfg, out, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let m = shards::Manifest::load(out).unwrap();
    assert_eq!(m.attrs["episodes"].as_u64(), Some(landed), "{}", text(&o));
    assert_eq!(
        m.attrs["failed_units"].as_array().unwrap().len(),
        expect.len(),
        "{:#}",
        m.attrs["failed_units"]
    );
    let v = run(&["shards", "verify", out.to_str().unwrap()]);
    assert!(v.status.success(), "{}", text(&v));
    let lines = failed_lines(&o);
    for (ep, frags) in expect {
        let mine: Vec<&String> = lines
            .iter()
            .filter(|l| l.contains(&format!("episode {ep}")) && l.contains(&format!(" {ep}-{ep}")))
            .collect();
        assert_eq!(mine.len(), 2, "episode {ep}: one line per pass\n{lines:#?}");
        // The chunk pass does not re-read a unit whose statistics failed.
        assert!(
            mine[1].contains("skipped: statistics for this unit failed (see ")
                && mine[1].contains("_jobs/stats/failed/")
                && !mine[1].contains("no statistics for embodiment"),
            "{}",
            mine[1]
        );
        for l in mine {
            for f in frags {
                let f = f.as_ref();
                assert!(l.contains(f), "episode {ep}: {f:?} not in\n{l}");
            }
        }
    }
    assert!(
        !String::from_utf8_lossy(&o.stderr).contains("panicked"),
        "{}",
        text(&o)
    );
    o
}

#[test]
fn agibot_damaged_files_fail_only_their_units() {
    let t = tempfile::tempdir().unwrap();
    let cfg = write_config(
        t.path(),
        r#"
[[sources]]
name = "bad"
type = "agibot"
path = "FIXTURES/agibot-bad"
embodiment = "agibot_g1"

[units]
frames_per_unit = 1
"#,
    );
    // The file of each episode, then the fragments its error must contain.
    let f = |ep: i64, more: &[&str]| -> Vec<String> {
        std::iter::once(format!("proprio_stats/400/{ep}/proprio_stats.h5"))
            .chain(more.iter().map(|m| m.to_string()))
            .collect()
    };
    let expect: BTreeMap<i64, Vec<String>> = [
        (2001, f(2001, &["not a readable HDF5 file", "truncated"])),
        (
            2002,
            f(
                2002,
                &[
                    "state/joint/position is missing or empty",
                    "agibot.state[0]",
                ],
            ),
        ),
        (
            2003,
            f(
                2003,
                &[
                    "action/joint/position has shape (90,13) (13 values per frame)",
                    "maps 14",
                ],
            ),
        ),
        (
            2004,
            f(
                2004,
                &["frame 7", "state/joint/position row 7 value 3 is NaN"],
            ),
        ),
        (
            2006,
            f(
                2006,
                &[
                    "state/joint/position: shape (1099511627776,14)",
                    "but the file has only",
                ],
            ),
        ),
        (2007, f(2007, &["cannot read the file"])),
        (
            2008,
            vec![
                "task_400.json".to_string(),
                "label_info.action_config[1].end_frame".to_string(),
            ],
        ),
        (2009, f(2009, &["state/end/position is missing or empty"])),
        (
            2010,
            f(
                2010,
                &["action/joint/index is not non-decreasing ([10] = 22 then [11] = 20)"],
            ),
        ),
        (
            2011,
            f(
                2011,
                &[
                    "action/joint/index has 44 entries but the dataset it indexes has 45 rows",
                    "one row per entry (44) or one per frame (90)",
                ],
            ),
        ),
    ]
    .into_iter()
    .collect();
    // 2000 is good; 2005's last action/effector/index entry is 95 for 90
    // frames: dropped with a warning and counted, the episode lands.
    let out = t.path().join("o");
    let o = assert_partial(&cfg, &out, 2, &expect);
    let err = String::from_utf8_lossy(&o.stderr);
    let warning =
        "episode 2005: 1 entries of action/effector/index are at or past the episode's 90 frames";
    assert_eq!(err.matches(warning).count(), 1, "{err}");
    let m = shards::Manifest::load(&out).unwrap();
    assert_eq!(
        m.attrs["sources"][0]["read_counts"]["index_past_end"]["action/effector/index"],
        1
    );
    python_check(&cfg, &out);
}

#[test]
fn aloha_damaged_files_fail_only_their_units() {
    let t = tempfile::tempdir().unwrap();
    let cfg = write_config(
        t.path(),
        r#"
[[sources]]
name = "bad"
type = "aloha"
path = "FIXTURES/aloha-bad"
embodiment = "aloha"
instruction = "pick"
aloha.cameras = ["cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist"]
slots.action = ["left_arm.0-5", "left_gripper.0", "right_arm.0-5", "right_gripper.0"]

[units]
frames_per_unit = 1
"#,
    );
    let expect: BTreeMap<i64, Vec<&str>> = [
        (
            1,
            vec!["episode_1.hdf5", "not a readable HDF5 file", "truncated"],
        ),
        (2, vec!["episode_2.hdf5", "/action is missing or empty"]),
        (
            3,
            vec![
                "episode_3.hdf5",
                "/observations/qpos (60,13) give 13 values per frame",
                "slots.state maps 14",
            ],
        ),
        (
            4,
            vec!["episode_4.hdf5", "frame 9", "/action value 2 is NaN"],
        ),
        (
            5,
            vec![
                "episode_5.hdf5",
                "/observations/images/cam_low has 40 images for 60 frames",
            ],
        ),
        (
            6,
            vec![
                "episode_6.hdf5",
                "/action: shape (1099511627776,14)",
                "but the file has only",
            ],
        ),
        (
            7,
            vec![
                "episode_7.hdf5",
                "/compress_len[1, 4] = 10000000",
                "not a byte count",
            ],
        ),
        (8, vec!["episode_8.hdf5", "not a readable HDF5 file"]),
    ]
    .into_iter()
    .collect();
    assert_partial(&cfg, &t.path().join("o"), 1, &expect);
}

#[test]
fn hdf5_config_errors_name_the_field() {
    let t = tempfile::tempdir().unwrap();
    let check = |text_cfg: &str, want: &[&str]| {
        let cfg = write_config(t.path(), text_cfg);
        let o = ingest(&cfg, &t.path().join("o"), &[]);
        assert_eq!(o.status.code(), Some(1), "{}", text(&o));
        let e = String::from_utf8_lossy(&o.stderr);
        for w in want {
            assert!(e.contains(w), "{w:?} not in {e}");
        }
    };
    check(
        r#"
[[sources]]
name = "a"
type = "aloha"
path = "FIXTURES/aloha"
embodiment = "aloha"
slots.action = ["left_arm.0-5", "left_gripper.0", "right_arm.0-5", "right_gripper.0"]
"#,
        &["sources[0].instruction", "no task text"],
    );
    check(
        r#"
[[sources]]
name = "a"
type = "agibot"
path = "FIXTURES/agibot-sparse"
embodiment = "g1"
slots.action = ["left_arm.0-6"]
"#,
        &["sources[0].slots", "key tables"],
    );
    check(
        r#"
[[sources]]
name = "a"
type = "agibot"
path = "FIXTURES/agibot-sparse"
embodiment = "g1"
agibot.tasks = [12345]
"#,
        &["sources.a.agibot.tasks", "task 12345"],
    );
}

/// `pipeline eval eriq --json` of the generated benchmark with predictions
/// `(id, answer)`; returns (correct, total) overall.
fn score_eriq(dir: &Path, bench: &Path, preds: &[(String, String)], name: &str) -> (u64, u64) {
    let arr: Vec<serde_json::Value> = preds
        .iter()
        .map(|(id, p)| serde_json::json!({"id": id, "prediction": p}))
        .collect();
    let p = dir.join(name);
    std::fs::write(&p, serde_json::to_vec(&arr).unwrap()).unwrap();
    let json = dir.join(format!("{name}.score.json"));
    let o = run(&[
        "eval",
        "eriq",
        "--benchmark",
        bench.to_str().unwrap(),
        "--predictions",
        p.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let o = &s["overall"];
    (o["correct"].as_u64().unwrap(), o["total"].as_u64().unwrap())
}

#[test]
fn agibot_segments_become_multiple_choice_questions_true_to_the_annotations() {
    let t = tempfile::tempdir().unwrap();
    let cfg = config_from(t.path(), "agibot-fixture.toml", &[]);
    let chunks = t.path().join("chunks");
    let o = ingest(&cfg, &chunks, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let out = t.path().join("mc");
    let o = run(&[
        "make-eriq",
        "--chunks",
        chunks.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--camera",
        "head_color",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let c = std::process::Command::new(python())
        .arg(repo().join("tests/python/check_eriq_gen.py"))
        .args([&chunks, &out])
        .arg("head_color")
        .output()
        .unwrap();
    assert!(c.status.success(), "{}", text(&c));
    println!("{}", String::from_utf8_lossy(&c.stdout).trim());
    // Scored by `pipeline eval eriq` through the mixture file: the truth
    // scores every question, a constant letter its share, "Yes" its half.
    let bench = out.join("eriq/subtasks.yaml");
    let mut truth = Vec::new();
    for f in std::fs::read_dir(out.join("eriq")).unwrap() {
        let f = f.unwrap().path();
        if f.extension().is_some_and(|e| e == "json") {
            let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&f).unwrap()).unwrap();
            for q in v.as_array().unwrap() {
                truth.push((
                    q["id"].as_str().unwrap().to_string(),
                    q["gt_answer"].as_str().unwrap().to_string(),
                ));
            }
        }
    }
    let n = truth.len() as u64;
    assert!(n >= 8, "{n} questions held out");
    assert_eq!(score_eriq(t.path(), &bench, &truth, "oracle.json"), (n, n));
    for answer in ["A", "Yes"] {
        let share = truth.iter().filter(|(_, a)| a == answer).count() as u64;
        let constant: Vec<_> = truth
            .iter()
            .map(|(id, _)| (id.clone(), answer.into()))
            .collect();
        assert_eq!(
            score_eriq(t.path(), &bench, &constant, "constant.json"),
            (share, n),
            "{answer}"
        );
    }
    // An unknown camera is a config error naming the cameras there are.
    let o = run(&[
        "make-eriq",
        "--chunks",
        chunks.to_str().unwrap(),
        "--out",
        t.path().join("bad").to_str().unwrap(),
        "--camera",
        "nose",
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("head_color"), "{}", text(&o));
}

#[test]
fn agibot_calibration_gives_trajectory_questions_equal_to_opencv() {
    let t = tempfile::tempdir().unwrap();
    let cfg = config_from(t.path(), "agibot-fixture.toml", &[]);
    let chunks = t.path().join("chunks");
    let o = ingest(&cfg, &chunks, &[]);
    assert!(o.status.success(), "{}", text(&o));
    // Beta's nested parameters/camera with one head pose per frame, and the
    // flat camera/ folder with one pose (tests/fixtures/README.md).
    let roots: Vec<String> = [
        ("agibot_beta", "agibot-beta"),
        ("agibot_aligned", "agibot-aligned"),
        ("agibot_sparse", "agibot-sparse"),
    ]
    .iter()
    .map(|(d, r)| format!("{d}={}", fixtures().join(r).display()))
    .collect();
    let make = |out: &Path, roots: &[String]| {
        let mut args = vec![
            "make-eriq".to_string(),
            "--chunks".into(),
            chunks.display().to_string(),
            "--out".into(),
            out.display().to_string(),
            "--camera".into(),
            "head_color".into(),
            "--eval-fraction".into(),
            "0.9".into(),
        ];
        for r in roots {
            args.extend(["--camera-params".to_string(), r.clone()]);
        }
        run(&args.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let out = t.path().join("mc");
    let o = make(&out, &roots);
    assert!(o.status.success(), "{}", text(&o));
    let c = std::process::Command::new(python())
        .arg(repo().join("tests/python/check_eriq_gen.py"))
        .args([&chunks, &out])
        .arg("head_color")
        .args(&roots)
        .output()
        .unwrap();
    assert!(c.status.success(), "{}", text(&c));
    let counts: serde_json::Value = serde_json::from_slice(&c.stdout).unwrap();
    let held = counts["eval"]["QA_TRAJ_UNDERSTANDING"]
        .as_u64()
        .unwrap_or(0);
    assert!(held >= 6, "{held} trajectory questions checked: {counts}");
    // A dataset the chunks do not have is named with the ones they have.
    let o = make(&t.path().join("bad"), &["nosuch=/x".into()]);
    assert!(!o.status.success());
    assert!(text(&o).contains("agibot_beta"), "{}", text(&o));
    // A broken calibration file fails by name and entry.
    // (A root with only this episode's files: the others have none and
    // are not asked about.)
    let broken = t.path().join("broken");
    let cam = "parameters/327/648640/camera";
    std::fs::create_dir_all(broken.join(cam)).unwrap();
    std::fs::copy(
        fixtures()
            .join("agibot-sparse")
            .join(cam)
            .join("head_intrinsic_params.json"),
        broken.join(cam).join("head_intrinsic_params.json"),
    )
    .unwrap();
    let ext = broken.join(cam).join("head_extrinsic_params_aligned.json");
    std::fs::write(
        &ext,
        r#"{"extrinsic": {"rotation_matrix": [[1, 0, 0]], "translation_vector": [0, 0, 0]}}"#,
    )
    .unwrap();
    let o = make(
        &t.path().join("bad2"),
        &[format!("agibot_sparse={}", broken.display())],
    );
    assert!(!o.status.success());
    let e = text(&o);
    assert!(
        e.contains("head_extrinsic_params_aligned.json")
            && e.contains("extrinsic entry 0: rotation_matrix"),
        "{e}"
    );
}

#[test]
fn aloha_image_rows_become_images_equal_to_h5py_and_pillow() {
    let t = tempfile::tempdir().unwrap();
    let cfg = config_from(t.path(), "aloha-fixture.toml", &[]);
    let chunks = t.path().join("chunks");
    let o = ingest(&cfg, &chunks, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let root = fixtures().join("aloha");
    let frames = |extra: &[&str], out: &Path| {
        let mut a = vec![
            "frames",
            "--from",
            chunks.to_str().unwrap(),
            "--video-root",
            root.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--no-progress",
        ];
        a.extend_from_slice(extra);
        let ff = ffmpeg();
        let mut a: Vec<String> = a.into_iter().map(String::from).collect();
        a.extend(["--ffmpeg".to_string(), ff.display().to_string()]);
        run(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    // Two sources, two roots: which one must be said.
    let o = frames(&[], &t.path().join("both"));
    assert!(!o.status.success());
    assert!(
        text(&o).contains("2 sources (aloha, arx_x7s)"),
        "{}",
        text(&o)
    );
    // Raw (episode 0) and JPEG rows with and without compress_len (1, 2).
    let out = t.path().join("images");
    let o = frames(&["--dataset", "aloha"], &out);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    check_frames(&out, &root, 448);
}
