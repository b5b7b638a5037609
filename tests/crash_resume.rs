//! Crash-resume fault injection over every job kind: ingest (LeRobot, and a
//! recording whose chunk pass is split into ranges), training, tokenize,
//! mix, pack and the report (its training units and evaluation).
//!
//! Each job is first run uninterrupted (the reference), then crashed many
//! times and resumed: at named crash points inside shard writes, marker and
//! manifest publishes and checkpoint renames (`PIPELINE_CRASH_AT`, see
//! `shards::crash`), and by SIGKILL at seeded random moments. After each
//! resume the outputs must equal the reference byte for byte, and no
//! `.tmp` file may be left anywhere under the output. A size limit on
//! written files (RLIMIT_FSIZE, the "disk is full" case) must fail units
//! cleanly, and the job must complete once the limit is lifted.
//!
//! `PIPELINE_CRASH_CASES` sets the crashes per job kind (default 4 crash
//! points + 2 kills; the benchmark script runs 20 + 20).

mod common;

use std::collections::BTreeMap;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Output, Stdio};
use std::time::{Duration, Instant};

use common::*;

fn cases() -> (usize, usize) {
    match std::env::var("PIPELINE_CRASH_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        Some(n) => (n, n),
        None => (4, 2),
    }
}

/// A small deterministic generator for choosing crash points and kill times.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
}

fn tmp_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in rd.flatten() {
        let p = e.path();
        if p.file_name()
            .is_some_and(|n| n.to_string_lossy().ends_with(".tmp"))
        {
            out.push(p.clone());
        }
        if p.is_dir() {
            out.extend(tmp_files(&p));
        }
    }
    out
}

/// How many times each crash point is reached by a full run of `args`.
fn trace(args: &[String], out: &Path) -> BTreeMap<String, u64> {
    let _ = std::fs::remove_dir_all(out);
    let o = pipeline()
        .args(args)
        .env("PIPELINE_CRASH_TRACE", "1")
        .output()
        .unwrap();
    assert!(o.status.success(), "trace run failed: {}", text(&o));
    let mut hits = BTreeMap::new();
    for line in String::from_utf8_lossy(&o.stderr).lines() {
        if let Some(rest) = line.strip_prefix("crash-point ") {
            let name = rest.split(' ').next().unwrap().to_string();
            *hits.entry(name).or_insert(0) += 1;
        }
    }
    hits
}

struct Tally {
    kind: &'static str,
    crashes: usize,
    kills: usize,
    /// Kill times that came too late (the job had finished, or its outputs
    /// were already complete): drawn again, earlier, and not counted.
    late: usize,
    resumes: usize,
    identical: usize,
}

/// Whether `out` holds the reference outputs; `Err` says what differs.
type Same<'a> = &'a dyn Fn(&Path) -> Result<(), String>;

/// Crash `args` (whose output is `out`) at chosen points and random times,
/// resume each time, and check the result with `same(out)`. Every counted
/// kill interrupted a running job: the process died of SIGKILL and its
/// outputs were incomplete (`same` failed) before the resume.
fn crash_and_resume(
    kind: &'static str,
    args: &[String],
    out: &Path,
    seed: u64,
    same: Same,
) -> Tally {
    let (n_points, n_kills) = cases();
    let hits = trace(args, out);
    assert!(!hits.is_empty(), "{kind}: no crash points reached");
    same(out).unwrap_or_else(|e| panic!("{kind}: traced run: {e}"));
    let started = Instant::now();
    let _ = std::fs::remove_dir_all(out);
    let o = pipeline().args(args).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let full = started.elapsed();
    let mut rng = Rng(seed | 1);
    let mut tally = Tally {
        kind,
        crashes: 0,
        kills: 0,
        late: 0,
        resumes: 0,
        identical: 0,
    };
    let points: Vec<(&String, &u64)> = hits.iter().collect();
    let resume_and_check = |tally: &mut Tally, what: &str| {
        let o = pipeline().args(args).output().unwrap();
        assert!(
            o.status.success(),
            "{kind}: resume after {what}: {}",
            text(&o)
        );
        tally.resumes += 1;
        let left = tmp_files(out);
        assert!(left.is_empty(), "{kind}: after {what}: left {left:?}");
        same(out).unwrap_or_else(|e| panic!("{kind}: after {what}: {e}"));
        tally.identical += 1;
    };
    for i in 0..n_points {
        // Every point at least once, then random ones.
        let (name, count) = points[if i < points.len() {
            i
        } else {
            rng.below(points.len() as u64) as usize
        }];
        let k = 1 + rng.below(*count);
        let _ = std::fs::remove_dir_all(out);
        let o = pipeline()
            .args(args)
            .env("PIPELINE_CRASH_AT", format!("{name}:{k}"))
            .output()
            .unwrap();
        assert!(
            !o.status.success(),
            "{kind}: did not crash at {name}:{k}: {}",
            text(&o)
        );
        tally.crashes += 1;
        resume_and_check(&mut tally, &format!("crash at {name}:{k}"));
    }
    let mut window = full.as_micros() as u64 * 9 / 10;
    while tally.kills < n_kills {
        assert!(
            tally.late < 8 * n_kills.max(1),
            "{kind}: {} kill times came after the job had finished; {} of {n_kills} kills landed",
            tally.late,
            tally.kills
        );
        let _ = std::fs::remove_dir_all(out);
        let at = Duration::from_micros(rng.below(window));
        let mut child = pipeline()
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(at);
        let running = child.try_wait().unwrap().is_none();
        if running {
            unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
        }
        let status = child.wait().unwrap();
        if !running || same(out).is_ok() {
            // Too late to interrupt anything: draw an earlier time.
            tally.late += 1;
            window = window / 2 + 1;
            continue;
        }
        assert_eq!(
            status.signal(),
            Some(libc::SIGKILL),
            "{kind}: after {at:?} the job ended with {status:?}, not by the kill"
        );
        tally.kills += 1;
        resume_and_check(&mut tally, &format!("SIGKILL after {at:?}"));
    }
    eprintln!(
        "tally {}: {} crash points + {} kills (each interrupted a running job; {} late draws redone), {} resumes, {} identical outputs",
        tally.kind, tally.crashes, tally.kills, tally.late, tally.resumes, tally.identical
    );
    tally
}

/// A published dataset with the reference's files and bytes (manifest
/// included, so a job that has not committed is not the same).
fn same_dataset(reference: &Path, out: &Path) -> Result<(), String> {
    if !out.join("manifest.json").is_file() {
        return Err(format!("{}: no manifest", out.display()));
    }
    let (a, b) = (dataset_files(reference), dataset_files(out));
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|f| f.0.clone()).collect::<Vec<_>>();
    if names(&a) != names(&b) {
        return Err(format!("files {:?} vs {:?}", names(&b), names(&a)));
    }
    match a.iter().zip(&b).find(|(x, y)| x.1 != y.1) {
        Some((x, _)) => Err(format!("{} differs", x.0)),
        None => Ok(()),
    }
}

/// The named files of `out` equal the reference's.
fn same_files(reference: &Path, out: &Path, files: &[&str]) -> Result<(), String> {
    for f in files {
        let a = std::fs::read(reference.join(f)).unwrap();
        if std::fs::read(out.join(f)).ok() != Some(a) {
            return Err(format!("{f} differs"));
        }
    }
    Ok(())
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

fn ingest_args(cfg: &Path, out: &Path) -> Vec<String> {
    strings(&[
        "ingest",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
        "--workers",
        "2",
    ])
}

#[test]
fn every_job_kind_survives_crashes_anywhere() {
    let t = tempfile::tempdir().unwrap();
    let cfg = g1_config(t.path(), &g1(), 6, 700);
    let reference = t.path().join("ref-chunks");
    let o = ingest(&cfg, &reference, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let out = t.path().join("chunks");
    let args = ingest_args(&cfg, &out);
    crash_and_resume("ingest", &args, &out, 11, &|o| same_dataset(&reference, o));

    // A recording whose chunk pass is split into ranges (its episodes kept
    // between the passes): the franka bag at 20 chunk starts per unit.
    let bag_cfg = ranged_franka_config(t.path(), 20);
    let bag_ref = t.path().join("ref-bag");
    let o = ingest(&bag_cfg, &bag_ref, &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("ingest.chunks: 6 units planned"),
        "{}",
        text(&o)
    );
    let bag = t.path().join("bag");
    let args = ingest_args(&bag_cfg, &bag);
    crash_and_resume("ingest (recording ranges)", &args, &bag, 23, &|o| {
        same_dataset(&bag_ref, o)
    });

    // Training: a tiny FACT with frequent checkpoints.
    let fact = t.path().join("fact.toml");
    std::fs::write(
        &fact,
        "checkpoint_every = 5\nvalidate_every = 0\nval_max_chunks = 64\nlog_every = 10\n\
         [model]\ncode_len = 4\ncode_bits = 6\nd_model = 16\nheads = 2\nenc_layers = 1\n\
         dec_layers = 1\nmlp_ratio = 2\ntime_freq_dim = 16\ndecode_steps = 2\n\
         [train]\nsteps = 20\nbatch_size = 16\nlr = 3e-3\nwarmup_steps = 2\nseed = 3\n",
    )
    .unwrap();
    let train = |out: &Path| {
        strings(&[
            "train-tokenizer",
            "--config",
            fact.to_str().unwrap(),
            "--data",
            reference.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--no-progress",
        ])
    };
    let model_ref = t.path().join("ref-fact");
    let o = pipeline().args(train(&model_ref)).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let model = t.path().join("fact");
    crash_and_resume("train-tokenizer", &train(&model), &model, 13, &|o| {
        same_files(
            &model_ref,
            o,
            &["model.safetensors", "optimizer.safetensors", "config.json"],
        )
    });

    // Encoding into code shards.
    let tok = |out: &Path| {
        strings(&[
            "tokenize",
            "--model",
            model_ref.to_str().unwrap(),
            "--data",
            reference.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--rows-per-unit",
            "400",
            "--workers",
            "2",
            "--no-progress",
        ])
    };
    let codes_ref = t.path().join("ref-codes");
    let o = pipeline().args(tok(&codes_ref)).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let codes = t.path().join("codes");
    crash_and_resume("tokenize", &tok(&codes), &codes, 17, &|o| {
        same_dataset(&codes_ref, o)
    });

    // Mixing the codes with general VQA into a stage stream.
    let vqa_cfg = t.path().join("vqa.toml");
    std::fs::write(
        &vqa_cfg,
        format!(
            "data_root = \"{0}/tests/data/vqa\"\n[[files]]\npath = \"{0}/tests/data/vqa/demo/single_images.json\"\nformat = \"llava\"\nsource = \"qwen_demo\"\ncategory = \"general\"\n",
            repo().display()
        ),
    )
    .unwrap();
    let vqa = t.path().join("vqa");
    let o = job_command("ingest-vqa", &vqa_cfg, &vqa, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let mix_cfg = t.path().join("mix.toml");
    std::fs::write(
        &mix_cfg,
        format!(
            "seed = 5\nglobal_batch = 8\nsteps_per_unit = 4\n[tokens]\naction_offset = 151665\n\
             action_count = 256\n[shards]\nrow_group_rows = 16\n[[sources]]\nid = \"general\"\n\
             path = \"{}\"\n[[sources]]\nid = \"action\"\npath = \"{}\"\n[[stage]]\nid = 2\n\
             steps = 40\n[[stage.sources]]\nsource = \"general\"\nweight = 0.25\n\
             [[stage.sources]]\nsource = \"action\"\nweight = 0.75\n",
            vqa.display(),
            codes_ref.display()
        ),
    )
    .unwrap();
    let mix = |out: &Path| {
        strings(&[
            "mix",
            "--stage",
            "2",
            "--config",
            mix_cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--workers",
            "2",
            "--no-progress",
        ])
    };
    let mix_ref = t.path().join("ref-mix");
    let o = pipeline().args(mix(&mix_ref)).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let stream = t.path().join("mix");
    crash_and_resume("mix", &mix(&stream), &stream, 19, &|o| {
        same_dataset(&mix_ref, o)
    });

    // Packing the same stage with the VLM's tokenizer.
    let pack_cfg = t.path().join("pack.toml");
    std::fs::write(
        &pack_cfg,
        format!(
            "seed = 5\nglobal_batch = 8\nsteps_per_unit = 4\n[tokens]\naction_offset = 151669\n\
             action_count = 256\n[tokens.vlm]\ntokenizer = \"{}\"\ntemplate = \"qwen-vl\"\n\
             [pack]\nmax_len = 1024\nworld_size = 2\n[shards]\nrow_group_rows = 16\n\
             [[sources]]\nid = \"general\"\npath = \"{}\"\nimage_root = \"{}/tests/data/vqa\"\n\
             [[sources]]\nid = \"action\"\npath = \"{}\"\nframe_size = [480, 640]\n\
             [[stage]]\nid = 2\nsteps = 40\n[[stage.sources]]\nsource = \"general\"\n\
             weight = 0.25\n[[stage.sources]]\nsource = \"action\"\nweight = 0.75\n",
            repo()
                .join("assets/tokenizers/qwen3/tokenizer.json")
                .display(),
            vqa.display(),
            repo().display(),
            codes_ref.display()
        ),
    )
    .unwrap();
    let pack = |out: &Path| {
        strings(&[
            "pack",
            "--stage",
            "2",
            "--config",
            pack_cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--workers",
            "2",
            "--no-progress",
        ])
    };
    let pack_ref = t.path().join("ref-pack");
    let o = pipeline().args(pack(&pack_ref)).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let packed = t.path().join("pack");
    crash_and_resume("pack", &pack(&packed), &packed, 29, &|o| {
        same_dataset(&pack_ref, o)
    });

    // The report's training units (FACT and VQ) and its evaluation.
    let mut rep = std::fs::read_to_string(repo().join("configs/report-demo.toml")).unwrap();
    for (a, b) in [
        (
            "data = \"../out/demo-g1\"",
            format!("data = {:?}", reference.display().to_string()),
        ),
        ("out = \"../out/report-demo\"\n", String::new()),
        ("code_lens = [2, 4]", "code_lens = [2]".to_string()),
        ("scales = [5.0, 200.0]", "scales = [5.0]".to_string()),
        (
            "\"fact-L4\", \"vq-L4\"",
            "\"fact-L2\", \"vq-L2\"".to_string(),
        ),
    ] {
        assert!(rep.contains(a), "{a} not in configs/report-demo.toml");
        rep = rep.replace(a, &b);
    }
    let rep_cfg = t.path().join("report.toml");
    std::fs::write(&rep_cfg, rep).unwrap();
    let report = |out: &Path| {
        strings(&[
            "report",
            "recon",
            "--config",
            rep_cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--workers",
            "2",
            "--no-progress",
        ])
    };
    let rep_ref = t.path().join("ref-report");
    let o = pipeline().args(report(&rep_ref)).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let rep_out = t.path().join("report");
    crash_and_resume("report", &report(&rep_out), &rep_out, 23, &|o| {
        same_files(
            &rep_ref,
            o,
            &[
                "report.json",
                "models/fact-L2/model.safetensors",
                "models/vq-L2/model.safetensors",
            ],
        )
    });
}

/// Runs `args` with written files limited to `limit` bytes (EFBIG instead
/// of SIGXFSZ), the way a full disk fails writes.
fn run_with_file_limit(args: &[String], limit: u64) -> Output {
    let mut c = pipeline();
    c.args(args);
    unsafe {
        c.pre_exec(move || {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            let r = libc::rlimit {
                rlim_cur: limit,
                rlim_max: libc::RLIM_INFINITY,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &r) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    c.output().unwrap()
}

#[test]
fn a_full_disk_fails_units_cleanly_and_the_job_completes_later() {
    let t = tempfile::tempdir().unwrap();
    let cfg = g1_config(t.path(), &g1(), 6, 700);
    let reference = t.path().join("ref");
    let o = ingest(&cfg, &reference, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let out = t.path().join("out");
    let args = ingest_args(&cfg, &out);
    // Shards are larger than 64 KiB; markers and manifests are smaller.
    let o = run_with_file_limit(&args, 64 * 1024);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.to_lowercase().contains("file too large"), "{err}");
    assert!(tmp_files(&out).is_empty(), "{:?}", tmp_files(&out));
    let o = pipeline().args(&args).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert_same_dataset(&reference, &out);
}
