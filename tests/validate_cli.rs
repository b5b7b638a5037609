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
