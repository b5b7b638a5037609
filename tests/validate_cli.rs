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
    assert_eq!(summary["damages"], 13, "{summary}");
    // The damage lerobot-doctor 0.2.0 does not see: it decodes only a
    // video's first frame.
    assert_eq!(summary["doctor_missed"], serde_json::json!(["bad-tail"]));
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
