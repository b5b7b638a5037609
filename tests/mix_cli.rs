//! The curriculum mixer through the `pipeline` binary on real inputs built
//! the way scripts/demo.sh does, but tiny: a few G1 episodes ingested, a tiny
//! FACT trained and applied, the Qwen demo VQA ingested, embodied VQA made
//! from the G1 task text. The inputs are built once and shared by the tests.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use arrow_array::{Array, RecordBatch, StringArray, UInt64Array};
use common::*;

struct Inputs {
    dir: PathBuf,
    codes: PathBuf,
    vqa: PathBuf,
    embodied: PathBuf,
}

fn ok(o: &std::process::Output) {
    assert!(o.status.success(), "{}", text(o));
}

fn inputs() -> &'static Inputs {
    static CELL: OnceLock<Inputs> = OnceLock::new();
    CELL.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap().keep();
        let cfg = g1_config(&dir, &g1(), 3, 1000);
        let chunks = dir.join("chunks");
        ok(&ingest(&cfg, &chunks, &[]));
        let fact_cfg = dir.join("fact.toml");
        std::fs::write(
            &fact_cfg,
            r#"
validate_every = 0
checkpoint_every = 100
val_max_chunks = 64
log_every = 10
[model]
code_len = 4
code_bits = 8
d_model = 16
heads = 2
enc_layers = 1
dec_layers = 1
mlp_ratio = 2
time_freq_dim = 16
decode_steps = 2
[train]
steps = 3
batch_size = 16
lr = 3e-3
warmup_steps = 1
seed = 7
"#,
        )
        .unwrap();
        let model = dir.join("fact");
        let s = |p: &Path| p.to_str().unwrap().to_string();
        ok(&run(&[
            "train-tokenizer",
            "--config",
            &s(&fact_cfg),
            "--data",
            &s(&chunks),
            "--out",
            &s(&model),
            "--no-progress",
        ]));
        let codes = dir.join("codes");
        ok(&run(&[
            "tokenize",
            "--model",
            &s(&model),
            "--data",
            &s(&chunks),
            "--out",
            &s(&codes),
            "--no-progress",
        ]));
        let vqa_cfg = dir.join("vqa.toml");
        std::fs::write(
            &vqa_cfg,
            format!(
                "data_root = \"{0}/tests/data/vqa\"\n[[files]]\npath = \"{0}/tests/data/vqa/demo/single_images.json\"\nformat = \"llava\"\nsource = \"qwen_demo\"\ncategory = \"general\"\n",
                repo().display()
            ),
        )
        .unwrap();
        let vqa = dir.join("vqa");
        ok(&job_command("ingest-vqa", &vqa_cfg, &vqa, &[]));
        let embodied = dir.join("embodied");
        ok(&run(&[
            "make-embodied-vqa",
            "--chunks",
            &s(&chunks),
            "--out",
            &s(&embodied),
            "--video-root",
            &s(&g1()),
        ]));
        Inputs {
            dir,
            codes,
            vqa,
            embodied,
        }
    })
}

/// A mix config over the shared inputs; `stages` is the TOML of the stages.
fn mix_config(name: &str, seed: u64, stages: &str) -> PathBuf {
    let i = inputs();
    let p = i.dir.join(name);
    std::fs::write(
        &p,
        format!(
            r#"
seed = {seed}
global_batch = 8
steps_per_unit = 5
[tokens]
action_offset = 151665
action_count = 256
[shards]
row_group_rows = 16
[[sources]]
id = "general"
path = "{}"
[[sources]]
id = "embodied"
path = "{}"
[[sources]]
id = "action"
path = "{}"
{stages}
"#,
            i.vqa.display(),
            i.embodied.display(),
            i.codes.display()
        ),
    )
    .unwrap();
    p
}

const STAGES: &str = r#"
[[stage]]
id = 2
steps = 23
[[stage.sources]]
source = "general"
weight = 0.3
[[stage.sources]]
source = "embodied"
weight = 0.2
[[stage.sources]]
source = "action"
weight = 0.5

[[stage]]
id = 3
[[stage.sources]]
source = "embodied"
proportion = 0.25
[[stage.sources]]
source = "action"
repeat = 2
"#;

fn mix(cfg: &Path, stage: &str, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut a = vec![
        "mix",
        "--stage",
        stage,
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
    ];
    a.extend_from_slice(extra);
    run(&a)
}

fn read_all(dir: &Path) -> RecordBatch {
    let ds = shards::ShardDataset::open(dir).unwrap();
    let batches: Vec<RecordBatch> = ds.iter().map(|b| b.unwrap()).collect();
    arrow_select::concat::concat_batches(ds.schema(), &batches).unwrap()
}

fn col_u64(b: &RecordBatch, name: &str) -> Vec<u64> {
    b.column_by_name(name)
        .unwrap()
        .as_any()
        .downcast_ref::<UInt64Array>()
        .unwrap()
        .values()
        .to_vec()
}

fn col_str(b: &RecordBatch, name: &str) -> Vec<String> {
    let a = b
        .column_by_name(name)
        .unwrap()
        .as_any()
        .downcast_ref::<StringArray>()
        .unwrap();
    (0..a.len()).map(|i| a.value(i).to_string()).collect()
}

fn rows_of(dir: &Path) -> u64 {
    shards::Manifest::load(dir).unwrap().total_rows
}

#[test]
fn stream_is_identical_for_1_and_2_workers_and_plan_only_matches() {
    let i = inputs();
    let cfg = mix_config("det.toml", 0, STAGES);
    let a = i.dir.join("det-w1");
    let b = i.dir.join("det-w2");
    ok(&mix(&cfg, "2", &a, &["--workers", "1"]));
    ok(&mix(&cfg, "2", &b, &["--workers", "2"]));
    assert_same_dataset(&a, &b);
    let m = shards::Manifest::load(&a).unwrap();
    assert_eq!(m.kind, shards::RecordKind::MixedSamples);
    assert_eq!(m.total_rows, 23 * 8);
    let p = i.dir.join("det-plan");
    ok(&mix(&cfg, "2", &p, &["--plan-only", "--workers", "2"]));
    let (full, plan) = (read_all(&a), read_all(&p));
    assert_eq!(plan.num_columns(), 6);
    for c in ["index", "step", "source_row", "epoch"] {
        assert_eq!(col_u64(&full, c), col_u64(&plan, c), "{c}");
    }
    assert_eq!(col_str(&full, "source"), col_str(&plan, "source"));
    // a different seed gives a different order of the same mixture
    let cfg2 = mix_config("det-seed.toml", 1, STAGES);
    let c = i.dir.join("det-seed");
    ok(&mix(&cfg2, "2", &c, &[]));
    assert_ne!(
        col_u64(&read_all(&c), "source_row"),
        col_u64(&full, "source_row")
    );
    // action samples carry the mapped ids and the observation reference
    let action_ids = full.column_by_name("action_ids").unwrap();
    let list = action_ids
        .as_any()
        .downcast_ref::<arrow_array::ListArray>()
        .unwrap();
    let src = col_str(&full, "source");
    let mut n_action = 0;
    for (k, s) in src.iter().enumerate() {
        let v = list.value(k);
        let v = v
            .as_any()
            .downcast_ref::<arrow_array::UInt32Array>()
            .unwrap();
        if s == "action" {
            n_action += 1;
            assert_eq!(v.len(), 4);
            assert!(v
                .values()
                .iter()
                .all(|&x| (151665..151665 + 256).contains(&x)));
        } else {
            assert_eq!(v.len(), 0);
        }
    }
    assert!(n_action > 0);
}

#[test]
fn exact_per_batch_quotas_and_every_sample_once_per_epoch() {
    let i = inputs();
    let cfg = mix_config("quota.toml", 3, STAGES);
    let out = i.dir.join("quota-s3");
    ok(&mix(&cfg, "3", &out, &[]));
    let all = read_all(&out);
    let (src, row, step, epoch) = (
        col_str(&all, "source"),
        col_u64(&all, "source_row"),
        col_u64(&all, "step"),
        col_u64(&all, "epoch"),
    );
    let n_codes = rows_of(&i.codes);
    let n_emb = rows_of(&i.embodied);
    // stage 3: action repeat = 2, embodied 1/4 of the stage
    let total = (2 * n_codes) as f64 / 0.75;
    let steps = (total / 8.0).floor() as u64;
    assert_eq!(all.num_rows() as u64, steps * 8);
    let f_action = (2 * n_codes) as f64 / total;
    let mut per_step: BTreeMap<u64, u64> = BTreeMap::new();
    let mut seen: BTreeMap<(u64, u64), u64> = BTreeMap::new();
    for k in 0..src.len() {
        if src[k] == "action" {
            *per_step.entry(step[k]).or_default() += 1;
            *seen.entry((epoch[k], row[k])).or_default() += 1;
        } else {
            assert_eq!(src[k], "embodied");
            assert!(row[k] < n_emb);
        }
    }
    let e = 8.0 * f_action;
    let mut cum = 0u64;
    for s in 0..steps {
        let c = per_step.get(&s).copied().unwrap_or(0);
        assert!(
            c == e.floor() as u64 || c == e.ceil() as u64,
            "step {s}: {c} action samples, expected {e}"
        );
        cum += c;
        assert!(((cum as f64) - (s + 1) as f64 * e).abs() < 1.0);
    }
    // epoch 0 complete: every code row exactly once; the second pass (the
    // stage drops less than one batch at its end) never repeats a row
    for r in 0..n_codes {
        assert_eq!(seen.get(&(0, r)), Some(&1), "code row {r} in epoch 0");
    }
    assert!(seen.values().all(|&c| c == 1));
    let second = seen.keys().filter(|k| k.0 == 1).count() as u64;
    assert!(second + 8 > n_codes && second <= n_codes);
    assert!(seen.keys().all(|k| k.0 <= 1));
    // repeats are spread: a row's two copies lie about one epoch apart
    // (counted in action samples), not next to each other
    let mut first_pos: BTreeMap<u64, u64> = BTreeMap::new();
    let (mut gaps, mut n_gaps, mut k_action) = (0u64, 0u64, 0u64);
    for k in 0..src.len() {
        if src[k] == "action" {
            if let Some(p) = first_pos.insert(row[k], k_action) {
                gaps += k_action - p;
                n_gaps += 1;
            }
            k_action += 1;
        }
    }
    assert!(
        n_gaps > 0 && gaps / n_gaps > n_codes / 2,
        "mean repeat gap {}",
        gaps / n_gaps.max(1)
    );
}

/// Quotas against the config, recomputed by `tests/python/mix_quota_reference.py`
/// from the TOML and the source rows (not from the stream's manifest):
/// stage 2's paper weights at B = 64 (19.2 / 12.8 / 32 per batch), a weight
/// schedule, and token weighting.
#[test]
fn quotas_follow_the_config_weights_by_an_independent_computation() {
    let i = inputs();
    let src = |w: [&str; 3]| {
        format!(
            "[[stage.sources]]\nsource = \"general\"\n{}\n[[stage.sources]]\nsource = \"embodied\"\n{}\n[[stage.sources]]\nsource = \"action\"\n{}\n",
            w[0], w[1], w[2]
        )
    };
    let cases = [
        (
            "paper",
            "steps = 25\n",
            src(["weight = 0.3", "weight = 0.2", "weight = 0.5"]),
        ),
        (
            "schedule",
            "steps = 30\n",
            src([
                "schedule = [[0, 0.0], [10, 3.0], [25, 0.5]]",
                "weight = 1.0",
                "schedule = [[5, 2.0], [20, 0.25]]",
            ]),
        ),
        (
            "tokens",
            "steps = 20\nweight_by = \"tokens\"\n",
            src(["weight = 1.0", "weight = 1.0", "weight = 2.0"]),
        ),
    ];
    let mut failed = Vec::new();
    for (name, head, sources) in cases {
        let stage = format!("[[stage]]\nid = 2\n{head}{sources}");
        let cfg = mix_config(&format!("indep-{name}.toml"), 4, &stage);
        let toml = std::fs::read_to_string(&cfg)
            .unwrap()
            .replace("global_batch = 8", "global_batch = 64");
        std::fs::write(&cfg, toml).unwrap();
        let out = i.dir.join(format!("indep-{name}"));
        ok(&mix(&cfg, "2", &out, &[]));
        let o = std::process::Command::new(python())
            .arg(repo().join("tests/python/mix_quota_reference.py"))
            .arg(&out)
            .arg(&cfg)
            .arg("2")
            .output()
            .unwrap();
        let s = String::from_utf8_lossy(&o.stdout).to_string();
        if !o.status.success() || !s.starts_with("ok:") {
            failed.push(format!("{name}: {}", text(&o)));
            continue;
        }
        println!("{name}: {}", s.trim());
        if name == "paper" && !s.contains("general 19.2 / embodied 12.8 / action 32") {
            failed.push(format!("{name}: not the paper's shares: {s}"));
        }
    }
    assert!(failed.is_empty(), "{}", failed.join("\n"));
}

#[test]
fn python_reader_ranks_resume_and_proportions() {
    let i = inputs();
    let cfg = mix_config("py.toml", 5, STAGES);
    let out = i.dir.join("py-s2");
    ok(&mix(&cfg, "2", &out, &[]));
    let o = std::process::Command::new(python())
        .arg(repo().join("tests/python/mix_check.py"))
        .arg(&out)
        .arg("9")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).starts_with("ok:"),
        "{}",
        text(&o)
    );
}

#[test]
fn cursor_resume_writes_exactly_the_tail() {
    let i = inputs();
    let cfg = mix_config("resume.toml", 2, STAGES);
    let full = i.dir.join("resume-full");
    ok(&mix(&cfg, "2", &full, &[]));
    let o = run(&[
        "mix-cursor",
        "--stage",
        "2",
        "--config",
        cfg.to_str().unwrap(),
        "--step",
        "11",
    ]);
    ok(&o);
    let cursor = i.dir.join("cursor.json");
    std::fs::write(&cursor, &o.stdout).unwrap();
    let tail = i.dir.join("resume-tail");
    ok(&mix(
        &cfg,
        "2",
        &tail,
        &["--cursor", cursor.to_str().unwrap()],
    ));
    let f = read_all(&full);
    let t = read_all(&tail);
    assert_eq!(t.num_rows(), (23 - 11) * 8);
    assert_eq!(f.slice(11 * 8, t.num_rows()), t);

    // a cursor from another config is refused before anything is written
    let other = mix_config("resume-other.toml", 99, STAGES);
    let out = i.dir.join("resume-bad");
    let o = mix(&other, "2", &out, &["--cursor", cursor.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("different mix"), "{}", text(&o));
    assert!(!out.exists());
    // a cursor of another stage too
    let o3 = run(&[
        "mix-cursor",
        "--stage",
        "3",
        "--config",
        cfg.to_str().unwrap(),
        "--step",
        "1",
    ]);
    ok(&o3);
    let c3 = i.dir.join("cursor3.json");
    std::fs::write(&c3, &o3.stdout).unwrap();
    let o = mix(&cfg, "2", &out, &["--cursor", c3.to_str().unwrap()]);
    assert!(text(&o).contains("stage 3"), "{}", text(&o));
    assert!(!out.exists());
}

fn expect_refused(cfg: &Path, stage: &str, name: &str, needle: &str) {
    let out = inputs().dir.join(name);
    let o = mix(cfg, stage, &out, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains(needle),
        "expected {needle:?} in {}",
        text(&o)
    );
    assert!(!out.exists(), "{name}: output written despite the error");
}

fn with_action_source(name: &str, action: &Path, stage_src: &str) -> PathBuf {
    let i = inputs();
    let p = i.dir.join(name);
    std::fs::write(
        &p,
        format!(
            "global_batch = 4\n[tokens]\naction_count = 256\n[[sources]]\nid = \"action\"\npath = \"{}\"\n[[sources]]\nid = \"general\"\npath = \"{}\"\n[[stage]]\nid = 2\nsteps = 3\n{stage_src}",
            action.display(),
            i.vqa.display()
        ),
    )
    .unwrap();
    p
}

const BOTH: &str = "[[stage.sources]]\nsource = \"action\"\nweight = 1.0\n[[stage.sources]]\nsource = \"general\"\nweight = 1.0\n";

#[test]
fn bad_inputs_are_refused_before_any_output() {
    let i = inputs();
    // missing shard file
    let missing = i.dir.join("bad-missing");
    copy_tree(&i.codes, &missing);
    let m = shards::Manifest::load(&missing).unwrap();
    std::fs::remove_file(missing.join(&m.shards[0].file)).unwrap();
    let cfg = with_action_source("bad-missing.toml", &missing, BOTH);
    expect_refused(&cfg, "2", "out-missing", &m.shards[0].file);
    // checksum mismatch
    let flipped = i.dir.join("bad-flipped");
    copy_tree(&i.codes, &flipped);
    let f = flipped.join(&m.shards[0].file);
    let mut bytes = std::fs::read(&f).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&f, bytes).unwrap();
    let cfg = with_action_source("bad-flipped.toml", &flipped, BOTH);
    expect_refused(&cfg, "2", "out-flipped", "checksum mismatch");
    // empty source: a valid manifest with no shards
    let empty = i.dir.join("bad-empty");
    copy_tree(&i.codes, &empty);
    let mut m2 = shards::Manifest::load(&empty).unwrap();
    m2.shards.clear();
    m2.total_rows = 0;
    m2.store(&empty).unwrap();
    let cfg = with_action_source("bad-empty.toml", &empty, BOTH);
    expect_refused(&cfg, "2", "out-empty", "no rows");
    // weights that sum to zero
    let zero = "[[stage.sources]]\nsource = \"action\"\nweight = 0.0\n[[stage.sources]]\nsource = \"general\"\nweight = 0.0\n";
    let cfg = with_action_source("bad-zero.toml", &i.codes, zero);
    expect_refused(&cfg, "2", "out-zero", "sum to zero");
    // a code vocabulary larger than the reserved id range
    let small = i.dir.join("bad-vocab.toml");
    std::fs::write(
        &small,
        std::fs::read_to_string(with_action_source("tmp-vocab.toml", &i.codes, BOTH))
            .unwrap()
            .replace("action_count = 256", "action_count = 100"),
    )
    .unwrap();
    expect_refused(&small, "2", "out-vocab", "does not fit the 100 reserved");
    // a source id that is not defined, an unknown stage, two rules at once
    let cfg = with_action_source(
        "bad-id.toml",
        &i.codes,
        "[[stage.sources]]\nsource = \"nope\"\nweight = 1.0\n",
    );
    expect_refused(&cfg, "2", "out-id", "is not a [[sources]] id");
    let cfg = with_action_source("bad-stage.toml", &i.codes, BOTH);
    expect_refused(&cfg, "7", "out-stage", "no [[stage]] with id 7");
    let cfg = with_action_source(
        "bad-rules.toml",
        &i.codes,
        "[[stage.sources]]\nsource = \"action\"\nweight = 1.0\nrepeat = 2\n",
    );
    expect_refused(&cfg, "2", "out-rules", "exactly one of");
    // a wrong kind of dataset as a source (action chunks)
    let cfg = with_action_source("bad-kind.toml", &i.dir.join("chunks"), BOTH);
    expect_refused(&cfg, "2", "out-kind", "action_chunks");
}

#[test]
fn embodied_vqa_is_deterministic_and_answers_with_the_task_text() {
    let i = inputs();
    let again = i.dir.join("embodied-again");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    ok(&run(&[
        "make-embodied-vqa",
        "--chunks",
        &s(&i.dir.join("chunks")),
        "--out",
        &s(&again),
        "--video-root",
        &s(&g1()),
    ]));
    assert_same_dataset(&i.embodied, &again);
    let b = read_all(&i.embodied);
    let cats = col_str(&b, "category");
    assert!(cats.iter().all(|c| c == "embodied"));
    // 3 episodes x 2 templates (task, progress) x 2 chunks; G1 has no sub-tasks
    assert_eq!(b.num_rows(), 12);
    let ids = col_str(&b, "id");
    assert_eq!(ids.iter().filter(|x| x.ends_with(":task")).count(), 6);
    let conv = b
        .column_by_name("conversation")
        .unwrap()
        .as_any()
        .downcast_ref::<arrow_array::ListArray>()
        .unwrap();
    let task = std::fs::read_to_string(g1().join("meta/tasks.jsonl")).unwrap();
    for (k, id) in ids.iter().enumerate() {
        if id.ends_with(":task") {
            let t = conv.value(k);
            let t = t
                .as_any()
                .downcast_ref::<arrow_array::StructArray>()
                .unwrap();
            let text = t
                .column_by_name("text")
                .unwrap()
                .as_any()
                .downcast_ref::<StringArray>()
                .unwrap();
            assert!(text.value(0).starts_with("<image>"));
            assert!(
                task.contains(text.value(1)),
                "answer {:?} is not the task",
                text.value(1)
            );
        }
    }
    let o = run(&["shards", "verify", &s(&i.embodied)]);
    ok(&o);
    // another seed chooses other chunks
    let other = i.dir.join("embodied-seed");
    ok(&run(&[
        "make-embodied-vqa",
        "--chunks",
        &s(&i.dir.join("chunks")),
        "--out",
        &s(&other),
        "--seed",
        "5",
    ]));
    assert_ne!(col_str(&read_all(&other), "id"), ids);
}

#[test]
fn a_resume_at_another_world_size_reads_the_uninterrupted_stream() {
    // The golden stage-2 stream (8 steps of 8): steps 0..3 on 2 ranks, 3..
    // on 4, and the reverse, through the Python reader, against every row
    // of the shards read with pyarrow.
    let o = std::process::Command::new(python())
        .arg(repo().join("tests/python/check_world_resume.py"))
        .arg(repo().join("tests/data/golden/mixed_samples_v1"))
        .arg("3")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains(r#""2->4": 64, "4->2": 64"#), "{s}");
}

/// `pipeline count-tokens` stores each source's counts beside its shards;
/// a later mix reads them instead of counting (and writes the same
/// stream); counts under another rule, or damaged ones, are counted again.
#[test]
fn stored_token_counts_are_read_and_checked() {
    let t = tempfile::tempdir().unwrap();
    let golden = repo().join("tests/data/golden");
    for d in ["vqa_v1", "vqa_v1_embodied", "action_codes_v1"] {
        copy_tree(&golden.join(d), &t.path().join(d));
    }
    let cfg = t.path().join("mix.toml");
    std::fs::copy(golden.join("golden-mix.toml"), &cfg).unwrap();
    let mix = |out: &str, cfg: &Path| {
        let out = t.path().join(out);
        let o = run(&[
            "mix",
            "--stage",
            "2",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", text(&o));
        (out, String::from_utf8_lossy(&o.stderr).to_string())
    };
    let (counted, log) = mix("counted", &cfg);
    assert_eq!(log.matches("no stored token counts").count(), 3, "{log}");
    let o = run(&["count-tokens", "--config", cfg.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    for d in ["vqa_v1", "vqa_v1_embodied", "action_codes_v1"] {
        let c = Command::new(python())
            .arg(repo().join("tests/python/check_stored_counts.py"))
            .arg(t.path().join(d))
            .args(["4", "256"])
            .output()
            .unwrap();
        assert!(c.status.success(), "{d}: {}", text(&c));
    }
    let (stored, log) = mix("stored", &cfg);
    assert!(!log.contains("no stored token counts"), "{log}");
    assert_same_dataset(&counted, &stored);
    // Another rule: counted again, and a damaged file is not trusted.
    let other = t.path().join("other.toml");
    let text3 = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("chars_per_token = 4", "chars_per_token = 3");
    std::fs::write(&other, text3).unwrap();
    let (_, log) = mix("other", &other);
    assert_eq!(log.matches("no stored token counts").count(), 3, "{log}");
    let dir = t.path().join("action_codes_v1/_tokens");
    let u32s: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "u32"))
        .collect();
    assert_eq!(u32s.len(), 1, "{u32s:?}");
    let mut b = std::fs::read(&u32s[0]).unwrap();
    b[0] ^= 1;
    std::fs::write(&u32s[0], b).unwrap();
    let (again, log) = mix("again", &cfg);
    assert_eq!(log.matches("no stored token counts").count(), 1, "{log}");
    assert!(log.contains("source action:"), "{log}");
    assert_same_dataset(&counted, &again);
}
