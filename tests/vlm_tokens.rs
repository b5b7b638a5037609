//! Exact token counts (`[tokens.vlm]`): every sample's `tokens` in the
//! stream against the Hugging Face `tokenizers` package encoding the same
//! sample rendered in Python from the documented layout, with image sizes
//! read by Pillow and the Qwen-VL resize rule written out in Python.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;
use records::KindAttrs;

const SYSTEM: &str = "You are a helpful assistant.";

/// The golden stage (three frozen sources) with exact counting on.
fn exact_config(dir: &Path, offset: u64, frames: bool, weight_by: &str) -> PathBuf {
    let golden = repo().join("tests/data/golden");
    let qwen3 = repo().join("assets/tokenizers/qwen3/tokenizer.json");
    let frame = if frames {
        "frame_size = [480, 640]\n"
    } else {
        ""
    };
    let text = format!(
        r#"seed = 0
global_batch = 8
steps_per_unit = 4

[tokens]
action_offset = {offset}
action_count = 4096
render_text = true

[tokens.vlm]
tokenizer = "{qwen3}"
template = "qwen-vl"
system = "{SYSTEM}"

[[sources]]
id = "general_vqa"
path = "{g}/vqa_v1"
image_root = "{vqa}"

[[sources]]
id = "embodied_vqa"
path = "{g}/vqa_v1_embodied"
{frame}
[[sources]]
id = "action"
path = "{g}/action_codes_v1"
frame_size = [480, 640]

[[stage]]
id = 2
steps = 8
weight_by = "{weight_by}"

[[stage.sources]]
source = "general_vqa"
weight = 0.3

[[stage.sources]]
source = "embodied_vqa"
weight = 0.2

[[stage.sources]]
source = "action"
weight = 0.5
"#,
        qwen3 = qwen3.display(),
        g = golden.display(),
        vqa = repo().join("tests/data/vqa").display(),
    );
    let p = dir.join("mix.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn mix(cfg: &Path, out: &Path) -> std::process::Output {
    run(&[
        "mix",
        "--stage",
        "2",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
    ])
}

fn python_recount(stream: &Path, dir: &Path) -> String {
    let spec = serde_json::json!({
        "tokenizer": repo().join("assets/tokenizers/qwen3/tokenizer.json"),
        "offset": 151669, "count": 4096, "system": SYSTEM, "render_text": true,
        "vision": {"patch_size": 14, "merge_size": 2, "min_pixels": 3136, "max_pixels": 12845056},
        "sources": {
            "general_vqa": {"image_root": repo().join("tests/data/vqa"), "frame_size": null},
            "embodied_vqa": {"image_root": null, "frame_size": [480, 640]},
            "action": {"image_root": null, "frame_size": [480, 640]},
        },
    });
    let spec_path = dir.join("spec.json");
    std::fs::write(&spec_path, spec.to_string()).unwrap();
    let o = Command::new(python())
        .arg(repo().join("tests/python/check_vlm_tokens.py"))
        .arg(stream)
        .arg(&spec_path)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn manifest_attrs(dir: &Path) -> serde_json::Value {
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    m["attrs"].clone()
}

#[test]
fn every_sample_counts_what_the_python_tokenizer_encodes() {
    let t = tempfile::tempdir().unwrap();
    let cfg = exact_config(t.path(), 151_669, true, "samples");
    let out = t.path().join("stream");
    let o = mix(&cfg, &out);
    assert!(o.status.success(), "{}", text(&o));
    let report = python_recount(&out, t.path());
    assert!(
        report.contains("checked 64 samples, max |diff| 0"),
        "{report}"
    );
    let rule = &manifest_attrs(&out)["token_rule"];
    assert_eq!(rule["rule"], "exact");
    assert_eq!(rule["template"], "qwen-vl");
    assert_eq!(rule["system"], SYSTEM);
    // The bundled file's sha256 is in assets/tokenizers/qwen3/README.md;
    // the stream names it by xxh3 of the same bytes.
    let bytes = std::fs::read(repo().join("assets/tokenizers/qwen3/tokenizer.json")).unwrap();
    assert_eq!(rule["tokenizer_xxh3"], shards::xxh3_hex(&bytes));
}

#[test]
fn token_weighting_uses_the_exact_counts() {
    // Shares by tokens divide each weight by the source's mean tokens: the
    // means the stream used must be the exact ones Python recounts.
    let t = tempfile::tempdir().unwrap();
    let cfg = exact_config(t.path(), 151_669, true, "tokens");
    let out = t.path().join("stream");
    let o = mix(&cfg, &out);
    assert!(o.status.success(), "{}", text(&o));
    let report = python_recount(&out, t.path());
    let means: serde_json::Value = serde_json::from_str(
        report
            .lines()
            .find_map(|l| l.strip_prefix("means "))
            .expect("means line"),
    )
    .unwrap();
    let attrs = manifest_attrs(&out);
    let mut compared = 0;
    for s in attrs["sources"].as_array().unwrap() {
        let py = &means[s["id"].as_str().unwrap()];
        // Only a source whose every row is in the stream has its full mean.
        if py[1] == s["rows"] {
            assert_eq!(py[0].as_f64(), s["mean_tokens"].as_f64(), "{}", s["id"]);
            compared += 1;
        }
    }
    assert!(compared >= 2, "{means} vs {}", attrs["sources"]);
}

#[test]
fn missing_image_facts_and_colliding_offsets_are_refused_by_name() {
    let t = tempfile::tempdir().unwrap();
    let cfg = exact_config(t.path(), 151_669, false, "samples");
    let o = mix(&cfg, &t.path().join("a"));
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("source `embodied_vqa`")
            && err.contains("row 0")
            && err.contains("set sources.embodied_vqa.frame_size = [height, width]"),
        "{err}"
    );
    let cfg = exact_config(t.path(), 151_665, true, "samples");
    let o = mix(&cfg, &t.path().join("b"));
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("tokens.action_offset: 151665 collides with the base vocabulary"),
        "{err}"
    );
    assert!(!t.path().join("b/manifest.json").exists());
}

fn pack(cfg: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "pack",
        "--stage",
        "2",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
    ];
    args.extend(extra);
    run(&args)
}

/// The exact-count config with a `[pack]` table (plus `extra` lines).
fn pack_config(dir: &Path, max_len: u64, world_size: u64, extra: &str) -> PathBuf {
    let p = exact_config(dir, 151_669, true, "samples");
    let mut text = std::fs::read_to_string(&p).unwrap();
    text.push_str(&format!(
        "\n[pack]\nmax_len = {max_len}\nworld_size = {world_size}\n{extra}"
    ));
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn packed_sequences_are_the_python_tokenization_of_each_ranks_slots() {
    let t = tempfile::tempdir().unwrap();
    let cfg = pack_config(t.path(), 2048, 2, "");
    let stream = t.path().join("stream");
    let o = mix(&cfg, &stream);
    assert!(o.status.success(), "{}", text(&o));
    let packed = t.path().join("packed");
    let o = pack(&cfg, &packed, &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("stage 2: 64 samples -> "),
        "{}",
        text(&o)
    );
    check_packed(&stream, &packed, t.path());
    // Hugging Face `datasets` reads it unchanged.
    let cache = t.path().join("hf-cache");
    let o = Command::new(python())
        .arg(repo().join("tests/python/hf_datasets_read.py"))
        .arg(&cache)
        .arg(&packed)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("packed: kind packed_sequences,"),
        "{}",
        text(&o)
    );
}

/// tests/python/check_packed.py over a stream and its packing.
fn check_packed(stream: &Path, packed: &Path, dir: &Path) {
    python_recount(stream, dir);
    let o = Command::new(python())
        .arg(repo().join("tests/python/check_packed.py"))
        .arg(stream)
        .arg(packed)
        .arg(dir.join("spec.json"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("64 samples, padding"),
        "{}",
        text(&o)
    );
}

#[test]
fn token_budget_steps_group_the_stream_within_the_budget() {
    // The golden stage is 41,289 tokens in 8 steps of 8 samples; 4,000
    // tokens per step over 4 ranks make more, shorter steps, each sample to
    // the least-loaded rank.
    let t = tempfile::tempdir().unwrap();
    let cfg = pack_config(t.path(), 2048, 4, "tokens_per_step = 4000\n");
    let stream = t.path().join("stream");
    let o = mix(&cfg, &stream);
    assert!(o.status.success(), "{}", text(&o));
    let packed = t.path().join("packed");
    let o = pack(&cfg, &packed, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let attrs = manifest_attrs(&packed);
    assert_eq!(attrs["batching"]["mode"], "tokens");
    assert!(attrs["steps"].as_u64().unwrap() > 8, "{attrs}");
    check_packed(&stream, &packed, t.path());
    // A budget below one sample is refused by name.
    let small = pack_config(t.path(), 2048, 4, "tokens_per_step = 500\n");
    let o = pack(&small, &t.path().join("small"), &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("pack.tokens_per_step: 500 is below stream sample"),
        "{}",
        text(&o)
    );
}

#[test]
fn packing_gives_the_same_bytes_for_any_worker_count() {
    let t = tempfile::tempdir().unwrap();
    let cfg = pack_config(t.path(), 1024, 4, "tokens_per_step = 6000\n");
    let (a, b) = (t.path().join("a"), t.path().join("b"));
    let o = pack(&cfg, &a, &["--workers", "1"]);
    assert!(o.status.success(), "{}", text(&o));
    let o = pack(&cfg, &b, &["--workers", "2"]);
    assert!(o.status.success(), "{}", text(&o));
    assert_same_dataset(&a, &b);
}

#[test]
fn oversize_samples_source_outputs_and_missing_tables_are_refused_by_name() {
    let t = tempfile::tempdir().unwrap();
    // Action samples are 834 tokens (two 480x640 frames of 391 + text).
    let cfg = pack_config(t.path(), 600, 1, "");
    let out = t.path().join("p");
    let o = pack(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let all = text(&o);
    assert!(
        all.contains("source `action`")
            && all.contains("stream sample")
            && all.contains("tokens do not fit pack.max_len 600"),
        "{all}"
    );
    // Packing into a source folder is refused before anything is cleared.
    let src = t.path().join("codes");
    copy_tree(&repo().join("tests/data/golden/action_codes_v1"), &src);
    let golden_codes = repo().join("tests/data/golden/action_codes_v1");
    let text_cfg = std::fs::read_to_string(&cfg).unwrap().replace(
        &golden_codes.display().to_string(),
        &src.display().to_string(),
    );
    std::fs::write(&cfg, text_cfg).unwrap();
    let o = pack(&cfg, &src, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("the packed dataset must not be written into source `action`"),
        "{}",
        text(&o)
    );
    assert_same_dataset(&golden_codes, &src);
    // Without [pack] or [tokens.vlm] the command says what to add.
    let plain = exact_config(t.path(), 151_669, true, "samples");
    let o = pack(&plain, &t.path().join("q"), &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("pack: add a [pack] table"),
        "{}",
        text(&o)
    );
}

/// The models' own `preprocessor_config.json` values (Qwen2-VL-7B-Instruct,
/// Qwen3-VL-2B-Instruct), written out for the Python reference.
fn preset_values(preset: &str) -> serde_json::Value {
    match preset {
        "qwen2-vl" => {
            serde_json::json!({"patch_size": 14, "merge_size": 2, "min_pixels": 3136, "max_pixels": 12845056})
        }
        "qwen3-vl" => {
            serde_json::json!({"patch_size": 16, "merge_size": 2, "min_pixels": 65536, "max_pixels": 16777216})
        }
        _ => unreachable!(),
    }
}

/// Embodied VQA over one G1 episode whose frames were extracted by
/// `pipeline frames` at `--max-side 448` (448x336) and at full size
/// (640x480): (vqa dataset, frames at 448, full-size frames).
fn g1_embodied_with_frames(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let emb = dir.join("emb");
    let o = run(&[
        "make-embodied-vqa",
        "--chunks",
        repo()
            .join("tests/data/golden/frames_input_v1")
            .to_str()
            .unwrap(),
        "--out",
        emb.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let frames = |side: &str| {
        let out = dir.join(format!("frames-{side}"));
        let o = run(&[
            "frames",
            "--from",
            emb.to_str().unwrap(),
            "--video-root",
            g1().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--max-side",
            side,
            "--ffmpeg",
            ffmpeg().to_str().unwrap(),
            "--no-progress",
        ]);
        assert!(o.status.success(), "{}", text(&o));
        out
    };
    (emb.clone(), frames("448"), frames("0"))
}

fn frames_mix_config(dir: &Path, emb: &Path, source_extra: &str, preset: &str) -> PathBuf {
    let text = format!(
        r#"seed = 0
global_batch = 4
steps_per_unit = 2

[tokens]
action_offset = 151669
action_count = 4096

[tokens.vlm]
tokenizer = "{qwen3}"
template = "qwen-vl"
system = "{SYSTEM}"
vision = "{preset}"

[pack]
max_len = 1024
world_size = 2
label_newline = true

[[sources]]
id = "embodied_vqa"
path = "{emb}"
{source_extra}

[[stage]]
id = 2
steps = 2

[[stage.sources]]
source = "embodied_vqa"
weight = 1.0
"#,
        qwen3 = repo()
            .join("assets/tokenizers/qwen3/tokenizer.json")
            .display(),
        emb = emb.display(),
    );
    let p = dir.join(format!("mix-{preset}.toml"));
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn frames_are_counted_at_the_size_the_trainer_gets_under_each_models_preset() {
    let t = tempfile::tempdir().unwrap();
    let (emb, small, full) = g1_embodied_with_frames(t.path());
    for preset in ["qwen2-vl", "qwen3-vl"] {
        for (frames, side) in [(&small, "448"), (&full, "full")] {
            let extra = format!("images = \"{}\"", frames.display());
            let cfg = frames_mix_config(t.path(), &emb, &extra, preset);
            let stream = t.path().join(format!("stream-{preset}-{side}"));
            let o = mix(&cfg, &stream);
            assert!(o.status.success(), "{}", text(&o));
            let rule = &manifest_attrs(&stream)["token_rule"];
            assert_eq!(rule["vision_preset"], preset);
            assert_eq!(rule["vision"], preset_values(preset));
            assert_eq!(rule["vocab_size"], 151_669 + 4096);
            // Hugging Face's image processor on the decoded stored frames.
            let spec = serde_json::json!({
                "tokenizer": repo().join("assets/tokenizers/qwen3/tokenizer.json"),
                "offset": 151669, "count": 4096, "system": SYSTEM, "render_text": true,
                "vision": preset_values(preset), "processor": "hf",
                "sources": {"embodied_vqa": {"image_root": null, "frame_size": null, "images": frames}},
            });
            let spec_path = t.path().join(format!("spec-{preset}-{side}.json"));
            std::fs::write(&spec_path, spec.to_string()).unwrap();
            let py = |script: &str, args: &[&Path]| {
                let o = Command::new(python())
                    .arg(repo().join("tests/python").join(script))
                    .args(args)
                    .output()
                    .unwrap();
                assert!(o.status.success(), "{preset} {side} {script}: {}", text(&o));
                String::from_utf8_lossy(&o.stdout).into_owned()
            };
            let report = py("check_vlm_tokens.py", &[&stream, &spec_path]);
            assert!(
                report.contains("checked 8 samples, max |diff| 0"),
                "{report}"
            );
            // The packed ids and labels (Qwen's: the `\n` after <|im_end|> trains).
            let packed = t.path().join(format!("packed-{preset}-{side}"));
            let o = pack(&cfg, &packed, &[]);
            assert!(o.status.success(), "{}", text(&o));
            let report = py("check_packed.py", &[&stream, &packed, &spec_path]);
            assert!(report.contains("8 samples"), "{report}");
        }
    }
}

#[test]
fn a_declared_frame_size_that_the_stored_frames_do_not_have_is_refused() {
    let t = tempfile::tempdir().unwrap();
    let (emb, small, full) = g1_embodied_with_frames(t.path());
    let declared = "frame_size = [480, 640]\n";
    let extra = format!("{declared}images = \"{}\"", small.display());
    let cfg = frames_mix_config(t.path(), &emb, &extra, "qwen2-vl");
    let o = mix(&cfg, &t.path().join("refused"));
    assert!(!o.status.success());
    let msg = text(&o);
    assert!(
        msg.contains("sources.embodied_vqa.frame_size")
            && msg.contains("640x480")
            && msg.contains("448x336"),
        "{msg}"
    );
    assert!(!t.path().join("refused/manifest.json").exists());
    // Full-size frames agree with the declaration: 391 tokens per frame.
    let extra = format!("{declared}images = \"{}\"", full.display());
    let cfg = frames_mix_config(t.path(), &emb, &extra, "qwen2-vl");
    let o = mix(&cfg, &t.path().join("agrees"));
    assert!(o.status.success(), "{}", text(&o));
    // Without the declaration the 448x336 frames count 192 tokens, not the
    // full frame's 391 (Qwen2-VL: 24 x 32 / 4 and 34 x 46 / 4 merged
    // patches): one frame per sample, 199 fewer tokens each.
    let extra = format!("images = \"{}\"", small.display());
    let cfg = frames_mix_config(t.path(), &emb, &extra, "qwen2-vl");
    let o = mix(&cfg, &t.path().join("small"));
    assert!(o.status.success(), "{}", text(&o));
    let tokens = |d: &str| {
        let m = records::MixAttrs::open(&t.path().join(d)).unwrap();
        m.attrs.sources[0]["mean_tokens"].as_f64().unwrap()
    };
    assert_eq!(tokens("agrees") - tokens("small"), 199.0);
}

#[test]
fn best_fit_steps_pack_every_sample_once_and_pad_less() {
    // The golden stage's samples (834-token action samples, VQA of ~100 to
    // 600) on 4 ranks of 2,048: the stream's steps leave most sequences
    // part-empty; best fit from a 16-sample window fills them.
    let t = tempfile::tempdir().unwrap();
    let (next_dir, best_dir) = (t.path().join("next"), t.path().join("best"));
    std::fs::create_dir_all(&next_dir).unwrap();
    std::fs::create_dir_all(&best_dir).unwrap();
    let next = pack_config(&next_dir, 2048, 4, "");
    let best = pack_config(&best_dir, 2048, 4, "fit = \"best\"\nlookahead = 16\n");
    let stream = t.path().join("stream");
    let o = mix(&best, &stream);
    assert!(o.status.success(), "{}", text(&o));
    let padding = |cfg: &Path, out: &Path, workers: &str| {
        let o = pack(cfg, out, &["--workers", workers]);
        assert!(o.status.success(), "{}", text(&o));
        let m = records::PackAttrs::open(out).unwrap();
        (m.attrs.padding_fraction, m.attrs.batching.clone())
    };
    let (p_next, _) = padding(&next, &t.path().join("packed-next"), "2");
    let packed = t.path().join("packed-best");
    let (p_best, batching) = padding(&best, &packed, "2");
    assert_eq!(
        batching,
        serde_json::json!({"mode": "best_fit", "lookahead": 16})
    );
    // Every sample once, each rank exactly the plan the Python script
    // recomputes from the stream's token counts, ids and labels as
    // tokenized in Python.
    check_packed(&stream, &packed, &best_dir);
    assert!(
        p_best < 0.5 * p_next,
        "best fit {p_best} vs next fit {p_next}"
    );
    // One worker or two: the same bytes.
    let one = t.path().join("packed-best-1");
    padding(&best, &one, "1");
    assert_same_dataset(&packed, &one);
}
