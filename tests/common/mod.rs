//! Helpers shared by the CLI integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn g1() -> PathBuf {
    repo().join("data/lerobot-v21-unitree-g1")
}

/// The project venv's Python (numpy, pyarrow, polars, h5py, rosbags, scipy,
/// tokenizers), which the suite's independent references and fixture
/// builders run under.
pub fn python() -> PathBuf {
    let p = std::env::var_os("PIPELINE_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".venv/bin/python"));
    assert!(
        p.exists(),
        "{} not found: the suite's Python references run in the project venv; run \
         scripts/test.sh (it creates the venv) or set PIPELINE_PYTHON",
        p.display()
    );
    p
}

pub fn pipeline() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pipeline"));
    c.env("RUST_LOG", "warn");
    c
}

pub fn run(args: &[&str]) -> Output {
    pipeline().args(args).output().expect("pipeline runs")
}

/// `pipeline ingest --config CFG --out OUT --no-progress EXTRA...`
pub fn ingest(cfg: &Path, out: &Path, extra: &[&str]) -> Output {
    job_command("ingest", cfg, out, extra)
}

/// `pipeline CMD --config CFG --out OUT --no-progress EXTRA...` for any
/// config-driven job subcommand.
pub fn job_command(cmd: &str, cfg: &Path, out: &Path, extra: &[&str]) -> Output {
    job_command_env(cmd, cfg, out, extra, &[])
}

/// [`job_command`] with environment variables set (crash points, delays).
pub fn job_command_env(
    cmd: &str,
    cfg: &Path,
    out: &Path,
    extra: &[&str],
    env: &[(&str, &str)],
) -> Output {
    let mut args = vec![
        cmd,
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
    ];
    args.extend_from_slice(extra);
    pipeline()
        .args(&args)
        .envs(env.iter().copied())
        .output()
        .expect("pipeline runs")
}

/// configs/bag-franka.toml (its recordings under this repo's tests/) with
/// the chunk pass split into units of `frames_per_unit` chunk starts,
/// written to `dir/bag-franka-ranged.toml`.
pub fn ranged_franka_config(dir: &Path, frames_per_unit: u64) -> PathBuf {
    let committed = std::fs::read_to_string(repo().join("configs/bag-franka.toml"))
        .unwrap()
        .replace("\"../tests/", &format!("\"{}/tests/", repo().display()));
    let at = committed.find("[[sources]]").unwrap();
    let ranged = format!(
        "{}[units]\nframes_per_unit = {frames_per_unit}\n\n{}",
        &committed[..at],
        &committed[at..]
    );
    let p = dir.join("bag-franka-ranged.toml");
    std::fs::write(&p, ranged).unwrap();
    p
}

/// `tests/python/check_frames.py IMAGES ROOT MAX_SIDE`: the images dataset
/// against PyAV, h5py, rosbags or the TFRecord reader (whichever each
/// reference needs); fails the test with the script's output.
pub fn check_frames(images: &Path, root: &Path, max_side: u32) {
    let c = std::process::Command::new(python())
        .arg(repo().join("tests/python/check_frames.py"))
        .args([images, root])
        .arg(max_side.to_string())
        .output()
        .unwrap();
    assert!(c.status.success(), "{}", text(&c));
    println!("{}", String::from_utf8_lossy(&c.stdout).trim());
}

pub fn text(o: &Output) -> String {
    format!(
        "status {:?}\nstdout:\n{}\nstderr:\n{}",
        o.status.code(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// A G1 ingest config over `root` with small units so jobs have many of them.
pub fn g1_config(dir: &Path, root: &Path, max_episodes: usize, frames_per_unit: u64) -> PathBuf {
    let cfg = format!(
        r#"
[[sources]]
name = "g1"
type = "lerobot"
path = "{}"
embodiment = "unitree_g1_inspire"
max_episodes = {max_episodes}
slots.action = ["left_arm.0-6", "right_arm.0-6", "left_hand.0-5", "right_hand.0-5"]

[units]
frames_per_unit = {frames_per_unit}

[shards]
row_group_rows = 256
"#,
        root.display()
    );
    let p = dir.join("ingest.toml");
    std::fs::write(&p, cfg).unwrap();
    p
}

/// Every published file of a dataset (job folders excluded), name -> bytes.
pub fn dataset_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().to_string(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    out.sort();
    out
}

pub fn assert_same_dataset(a: &Path, b: &Path) {
    let fa = dataset_files(a);
    let fb = dataset_files(b);
    let names_a: Vec<&String> = fa.iter().map(|f| &f.0).collect();
    let names_b: Vec<&String> = fb.iter().map(|f| &f.0).collect();
    assert_eq!(names_a, names_b, "different file sets");
    for ((n, x), (_, y)) in fa.iter().zip(&fb) {
        assert!(
            x == y,
            "{n} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

/// Copy a dataset directory tree (so a test can damage its copy).
pub fn copy_tree(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let p = e.unwrap().path();
        let t = dst.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_tree(&p, &t);
        } else {
            std::fs::copy(&p, &t).unwrap();
            let mut perm = std::fs::metadata(&t).unwrap().permissions();
            #[allow(clippy::permissions_set_readonly_false)]
            perm.set_readonly(false);
            std::fs::set_permissions(&t, perm).unwrap();
        }
    }
}

/// The ffmpeg `pipeline frames` runs in the suite: `$PIPELINE_FFMPEG`
/// (scripts/env.sh sets it), else the venv's imageio-ffmpeg build.
pub fn ffmpeg() -> PathBuf {
    if let Some(p) = std::env::var_os("PIPELINE_FFMPEG") {
        return PathBuf::from(p);
    }
    let o = std::process::Command::new(python())
        .args([
            "-c",
            "import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())",
        ])
        .output()
        .expect("the venv python runs");
    assert!(o.status.success(), "no ffmpeg: {}", text(&o));
    PathBuf::from(String::from_utf8_lossy(&o.stdout).trim())
}
