//! `pipeline validate` on the bundled G1 LeRobot dataset against
//! lerobot-doctor (PyPI, 0.2.0) on the same files: every finding both tools
//! have a check for must agree (tests/python/compare_doctor.py).

mod common;

use std::process::Command;

use common::*;

#[test]
fn validate_agrees_with_lerobot_doctor_on_the_g1_dataset() {
    let t = tempfile::tempdir().unwrap();
    let cfg = g1_config(t.path(), &g1(), 1000, 4096);
    let ours = t.path().join("validate.json");
    let md = t.path().join("validate.md");
    let o = run(&[
        "validate",
        "--config",
        cfg.to_str().unwrap(),
        "--json",
        ours.to_str().unwrap(),
        "--markdown",
        md.to_str().unwrap(),
    ]);
    // 98 of the 100 head-camera videos are not published: errors, exit 1.
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let doctor = t.path().join("doctor.json");
    let d = Command::new(python())
        .args(["-m", "lerobot_doctor.cli", "check"])
        .arg(g1())
        .arg("--json")
        .output()
        .unwrap();
    assert_eq!(
        d.status.code(),
        Some(1),
        "lerobot-doctor fails it too: {}",
        text(&d)
    );
    std::fs::write(&doctor, &d.stdout).unwrap();
    let c = Command::new(python())
        .arg(repo().join("tests/python/compare_doctor.py"))
        .arg(&ours)
        .arg(&doctor)
        .output()
        .unwrap();
    assert!(c.status.success(), "{}", text(&c));
    let report = std::fs::read_to_string(&md).unwrap();
    assert!(report.contains("| Error | videos |"), "{report}");
    // The length histogram beside it: 30 bins over 0..max(longest, mean +
    // 3 sd, horizon), bar heights proportional to the bin counts of the
    // lengths in the dataset's own episodes.jsonl.
    assert!(report.contains("![validate-g1-lengths.svg](validate-g1-lengths.svg)"));
    let svg = std::fs::read_to_string(t.path().join("validate-g1-lengths.svg")).unwrap();
    let lens: Vec<f64> = std::fs::read_to_string(g1().join("meta/episodes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["length"]
                .as_f64()
                .unwrap()
        })
        .collect();
    let n = lens.len() as f64;
    let mean = lens.iter().sum::<f64>() / n;
    let sd = (lens.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / n).sqrt();
    let hi = lens
        .iter()
        .cloned()
        .fold(mean + 3.0 * sd, f64::max)
        .max(30.0);
    let mut bins = [0f64; 30];
    for l in &lens {
        bins[((l / hi * 30.0) as usize).min(29)] += 1.0;
    }
    let top = bins.iter().cloned().fold(0.0, f64::max);
    let heights: Vec<f64> = svg
        .lines()
        .filter(|l| l.starts_with("<rect x=") && l.contains("fill=\"#4878a8\""))
        .map(|l| {
            l.split("height=\"")
                .nth(1)
                .unwrap()
                .split('"')
                .next()
                .unwrap()
                .parse()
                .unwrap()
        })
        .collect();
    assert_eq!(heights.len(), 30, "{svg}");
    for (h, c) in heights.iter().zip(bins) {
        assert!(
            (h - c / top * 190.0).abs() < 0.051,
            "{heights:?} vs {bins:?}"
        );
    }
    for field in ["action", "state"] {
        let f = std::fs::read_to_string(t.path().join(format!("validate-g1-{field}.svg"))).unwrap();
        assert_eq!(f.matches(&format!(">{field}[")).count(), 26);
    }
}

/// Both tools on damaged copies (tests/python/doctor_corruptions.py): each
/// damage is caught by `validate`, and every finding lerobot-doctor adds
/// has a `validate` finding of the matching check.
#[test]
fn validate_catches_every_damage_lerobot_doctor_catches_and_more() {
    let t = tempfile::tempdir().unwrap();
    let table = t.path().join("table.md");
    let c = Command::new(python())
        .arg(repo().join("tests/python/doctor_corruptions.py"))
        .arg(g1())
        .arg(t.path())
        .arg(env!("CARGO_BIN_EXE_pipeline"))
        .arg(&table)
        .output()
        .unwrap();
    assert!(c.status.success(), "{}", text(&c));
    let summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&c.stdout).trim()).unwrap();
    assert_eq!(summary["damages"], 14, "{summary}");
    // What lerobot-doctor 0.2.0 does not see: it decodes only a video's
    // first frame, and does not compare the data files' schemas.
    assert_eq!(
        summary["doctor_missed"],
        serde_json::json!(["bad-tail", "schema"])
    );
}

/// `validate PATH --type T`: one dataset, no config, its widths from its
/// own metadata; the findings are those of the same dataset under a config.
#[test]
fn a_dataset_is_validated_without_a_config() {
    let t = tempfile::tempdir().unwrap();
    let cfg = g1_config(t.path(), &g1(), 1000, 4096);
    let (a, b) = (t.path().join("a.json"), t.path().join("b.json"));
    let o = run(&[
        "validate",
        "--config",
        cfg.to_str().unwrap(),
        "--json",
        a.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let o = run(&[
        "validate",
        g1().to_str().unwrap(),
        "--type",
        "lerobot",
        "--json",
        b.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let read = |p: &std::path::Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let (a, b) = (read(&a), read(&b));
    let strip = |v: &serde_json::Value| -> Vec<serde_json::Value> {
        v["findings"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| {
                let mut f = f.clone();
                f.as_object_mut().unwrap().remove("source");
                f
            })
            .collect()
    };
    assert_eq!(strip(&a), strip(&b));
    assert_eq!(b["sources"][0]["action_dim"], 26);
    // A recording needs its topic map.
    let o = run(&["validate", g1().to_str().unwrap(), "--type", "bag"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("--config"), "{}", text(&o));
}

/// The damages of the LeRobot comparison, in the other formats
/// (tests/python/damage_formats.py): an ALOHA HDF5 folder, an RLDS folder,
/// a ROS 1 bag.
#[test]
fn damaged_hdf5_rlds_and_bag_copies_are_caught() {
    let t = tempfile::tempdir().unwrap();
    let fixtures = t.path().join("fixtures");
    let o = Command::new(python())
        .arg(repo().join("tests/fixtures/make_hdf5_fixtures.py"))
        .arg(&fixtures)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let damaged = t.path().join("damaged");
    let o = Command::new(python())
        .arg(repo().join("tests/python/damage_formats.py"))
        .arg(fixtures.join("aloha"))
        .arg(repo().join("tests/data/rlds-bridge-debug/1.0.0"))
        .arg(repo().join("tests/data/bags/generated/franka_ros1.bag"))
        .arg(&damaged)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let made: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let dup = made["duplicate"].as_i64().unwrap();
    let findings = |args: &[&str]| -> Vec<serde_json::Value> {
        let j = t.path().join("v.json");
        let mut a: Vec<&str> = vec!["validate"];
        a.extend(args);
        a.extend(["--json", j.to_str().unwrap()]);
        let o = run(&a);
        assert_eq!(o.status.code(), Some(1), "errors exit 1: {}", text(&o));
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&j).unwrap()).unwrap();
        v["findings"].as_array().unwrap().clone()
    };
    let has = |fs: &[serde_json::Value], check: &str, pred: &dyn Fn(&serde_json::Value) -> bool| {
        fs.iter().any(|f| f["check"] == check && pred(f))
    };

    let aloha = damaged.join("aloha");
    let fs = findings(&[aloha.to_str().unwrap(), "--type", "aloha"]);
    assert!(
        has(&fs, "read", &|f| f["episode"] == 1
            && f["frame"] == 10
            && f["message"].as_str().unwrap().contains("value 4 is NaN")),
        "{fs:#?}"
    );
    assert!(
        has(&fs, "duplicates", &|f| f["episodes"]
            == serde_json::json!([0, dup])),
        "{fs:#?}"
    );
    assert!(
        has(&fs, "stuck", &|f| f["dimension"] == "action[5]"),
        "{fs:#?}"
    );
    assert!(
        has(&fs, "clipped", &|f| f["dimension"] == "action[6]"),
        "{fs:#?}"
    );

    let rlds = damaged.join("rlds");
    let fs = findings(&[rlds.to_str().unwrap(), "--type", "rlds", "--fps", "5"]);
    assert!(
        has(&fs, "read", &|f| f["episode"] == 5
            && f["message"]
                .as_str()
                .unwrap()
                .contains("record 5 (episode 5): data CRC mismatch")),
        "{fs:#?}"
    );

    // The bag through its config: cut short, it reads as no topic at all;
    // the intact one shows its dropped-message gap on the joint topic.
    let cfg = std::fs::read_to_string(repo().join("configs/bag-franka.toml")).unwrap();
    let bag_cfg = t.path().join("bag.toml");
    std::fs::write(
        &bag_cfg,
        cfg.replace(
            "path = \"../tests/data/bags/generated\"",
            &format!("path = \"{}\"", damaged.display()),
        )
        .replace("files = [\"franka_ros1.bag\"]", "files = [\"bag.bag\"]"),
    )
    .unwrap();
    let fs = findings(&["--config", bag_cfg.to_str().unwrap()]);
    assert!(
        has(&fs, "read", &|f| f["file"]
            .as_str()
            .unwrap()
            .ends_with("bag.bag")),
        "{fs:#?}"
    );
    let j = t.path().join("intact.json");
    let o = run(&[
        "validate",
        "--config",
        repo().join("configs/bag-franka.toml").to_str().unwrap(),
        "--json",
        j.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&j).unwrap()).unwrap();
    let fs = v["findings"].as_array().unwrap();
    assert!(
        has(fs, "temporal", &|f| f["dimension"]
            == "/franka/joint_states"
            && f["severity"] == "warning"),
        "{fs:#?}"
    );
}
