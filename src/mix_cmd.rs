//! `pipeline mix`, `pipeline mix-cursor` and `pipeline make-embodied-vqa`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Result};
use clap::Args;

#[derive(Args)]
pub struct MixArgs {
    /// Stage id (a `[[stage]]` of the config).
    #[arg(long)]
    stage: u32,
    /// Mix config (TOML); see configs/mix-paper.toml.
    #[arg(long)]
    config: PathBuf,
    /// Output dataset directory (overrides `out` in the config).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write only the ordering (step, slot, source, source_row, epoch).
    #[arg(long)]
    plan_only: bool,
    /// Resume from a cursor file: write the stream from its step on.
    #[arg(long)]
    cursor: Option<PathBuf>,
    #[command(flatten)]
    run: crate::RunArgs,
}

#[derive(Args)]
pub struct PackArgs {
    /// Stage id (a `[[stage]]` of the config).
    #[arg(long)]
    stage: u32,
    /// Mix config with `[pack]` and `[tokens.vlm]`; see configs/mix-paper.toml.
    #[arg(long)]
    config: PathBuf,
    /// Output dataset directory (kind `packed_sequences`).
    #[arg(long)]
    out: PathBuf,
    /// Overrides `[pack] max_len`.
    #[arg(long)]
    max_len: Option<u64>,
    /// Overrides `[pack] world_size`.
    #[arg(long)]
    world_size: Option<u64>,
    /// Token-budget steps of at most N tokens (overrides `[pack] tokens_per_step`).
    #[arg(long)]
    tokens_per_step: Option<u64>,
    /// Best-fit steps, one max_len sequence per rank, from a window of the
    /// next N stream samples (overrides `[pack] fit = "best"`, `lookahead`).
    #[arg(long)]
    best_fit: Option<u64>,
    #[command(flatten)]
    run: crate::RunArgs,
}

#[derive(Args)]
pub struct CountArgs {
    /// The mix config whose sources are counted (every `[[sources]]`).
    #[arg(long)]
    config: PathBuf,
}

#[derive(Args)]
pub struct CursorArgs {
    #[arg(long)]
    stage: u32,
    #[arg(long)]
    config: PathBuf,
    /// The next step to train on.
    #[arg(long)]
    step: u64,
}

#[derive(Args)]
pub struct EmbodiedArgs {
    /// Action-chunk dataset whose task / sub-task text and frames are used.
    #[arg(long)]
    chunks: PathBuf,
    /// Output vqa dataset.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Chunks per episode each template asks about.
    #[arg(long, default_value_t = 2)]
    per_episode: u64,
    /// `source` tag of the records.
    #[arg(long, default_value = "embodied_templates")]
    source: String,
    /// Root of the referenced videos (records then carry their size and xxh3).
    #[arg(long)]
    video_root: Option<PathBuf>,
}

#[derive(Args)]
pub struct EriqArgs {
    /// Action-chunk dataset whose sub-task segments, tasks and frames are used.
    #[arg(long)]
    chunks: PathBuf,
    /// Output folder: train/ (vqa dataset), eriq/ (ERIQ JSON), report.json.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Questions per episode and generator.
    #[arg(long, default_value_t = 2)]
    per_episode: u64,
    /// Share of episodes held out for the ERIQ files (split by episode hash).
    #[arg(long, default_value_t = 0.2)]
    eval_fraction: f64,
    /// Frames shown for questions about a span of the episode.
    #[arg(long, default_value_t = 4)]
    frames: usize,
    /// Camera whose frames are shown (default: each chunk's first).
    #[arg(long)]
    camera: Option<String>,
    /// DATASET=ROOT: the AgiBot World root whose parameters/ calibrate the
    /// cameras of chunk dataset DATASET (a source name); adds trajectory
    /// questions for its episodes. Repeatable.
    #[arg(long = "camera-params", value_parser = dataset_root)]
    camera_params: Vec<(String, PathBuf)>,
    /// WIDTHxHEIGHT of the calibrated camera's images (AgiBot World's color
    /// cameras: 640x480); trajectory points are pixels of this grid, so
    /// frames extracted smaller must scale them.
    #[arg(long, default_value = "640x480", value_parser = image_size)]
    image_size: (u32, u32),
}

fn image_size(s: &str) -> Result<(u32, u32), String> {
    let bad = || format!("expected WIDTHxHEIGHT, got {s:?}");
    let (w, h) = s.split_once('x').ok_or_else(bad)?;
    match (w.parse(), h.parse()) {
        (Ok(w), Ok(h)) if w > 0 && h > 0 => Ok((w, h)),
        _ => Err(bad()),
    }
}

fn dataset_root(s: &str) -> Result<(String, PathBuf), String> {
    match s.split_once('=') {
        Some((d, r)) if !d.is_empty() && !r.is_empty() => Ok((d.to_string(), r.into())),
        _ => Err(format!("expected DATASET=ROOT, got {s:?}")),
    }
}

pub fn cmd_make_eriq(a: &EriqArgs) -> Result<ExitCode> {
    let r = ingest::make_reasoning(
        &a.chunks,
        &a.out,
        &ingest::ReasoningOptions {
            seed: a.seed,
            per_episode: a.per_episode,
            eval_fraction: a.eval_fraction,
            frames: a.frames,
            camera: a.camera.clone(),
            camera_params: a.camera_params.clone(),
            image_size: a.image_size,
            ..Default::default()
        },
    )?;
    println!(
        "{} episodes ({} held out): {} training records, {} evaluation questions",
        r.episodes,
        r.eval_episodes.len(),
        r.train_records,
        r.eval_records
    );
    for (s, c) in &r.by_subtask {
        let answers: Vec<String> = c.answers.iter().map(|(k, v)| format!("{k} {v}")).collect();
        println!(
            "  {s:<26} train {:>5}  eval {:>4}  answers {}",
            c.train,
            c.eval,
            answers.join(" / ")
        );
    }
    println!("  report: {}", a.out.join("report.json").display());
    Ok(ExitCode::SUCCESS)
}

fn open(config: &std::path::Path, stage: u32) -> Result<(mixer::MixConfig, mixer::Mixer)> {
    let cfg = mixer::MixConfig::load(config)?;
    let m = mixer::Mixer::open(&cfg, stage)?;
    for s in m.sources().iter().filter(|s| s.counted) {
        eprintln!(
            "source {}: no stored token counts under this rule: counted its {} rows (`pipeline count-tokens --config {}` stores them)",
            s.id,
            s.len(),
            config.display()
        );
    }
    Ok((cfg, m))
}

/// `pipeline count-tokens`: every source's token counts under the config's
/// rule, stored in the source's `_tokens/` for later mixes to read.
pub fn cmd_count_tokens(a: &CountArgs) -> Result<ExitCode> {
    let cfg = mixer::MixConfig::load(&a.config)?;
    let counter = mixer::open_counter(&cfg)?;
    for def in &cfg.sources {
        let t0 = std::time::Instant::now();
        let src = mixer::load_counted(def, &cfg.tokens, counter.as_deref())?;
        let rule = src.rule.clone().expect("a mix source has a rule");
        let path = mixer::store_counts(&src, &rule)?;
        println!(
            "{}: {} rows, {} tokens ({}, {:.2} s) -> {}",
            def.id,
            src.len(),
            src.token_sum(),
            if src.counted {
                "counted"
            } else {
                "already stored"
            },
            t0.elapsed().as_secs_f64(),
            path.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub fn cmd_mix(a: &MixArgs) -> Result<ExitCode> {
    let (cfg, mx) = open(&a.config, a.stage)?;
    let out = match (&a.out, &cfg.out) {
        (Some(o), _) | (None, Some(o)) => o.clone(),
        (None, None) => bail!(
            "no output directory: pass --out or set `out` in {}",
            a.config.display()
        ),
    };
    let start_step = match &a.cursor {
        Some(p) => {
            let c = mixer::Cursor::load(p)?;
            mx.resume_step(&c, &p.display().to_string())?
        }
        None => 0,
    };
    let (exec, opts) = crate::run_options(&a.run)?;
    let r = mixer::write_stream(
        &mx,
        &out,
        mixer::WriteOptions {
            plan_only: a.plan_only,
            start_step,
            steps_per_unit: cfg.steps_per_unit,
            shards: cfg.shards.clone(),
        },
        &exec,
        &opts,
    )?;
    crate::print_report(&r);
    if r.committed {
        println!(
            "stage {}: {} steps x {} = {} samples from step {start_step}, stream hash {}",
            mx.stage(),
            mx.steps(),
            mx.global_batch(),
            mx.len(),
            mx.config_hash()
        );
        let rule = if cfg.tokens.vlm.is_some() {
            "exact"
        } else {
            "estimated"
        };
        println!("  tokens per sample: {rule}");
        println!(
            "  {:<16} {:>10} {:>9} {:>9} {:>5} {:>5} {:>9} {:>8} {:>10}",
            "source", "rows", "fraction", "expected", "min", "max", "total", "epochs", "mean tok"
        );
        for (q, p) in mx.quota_summary().iter().zip(mx.plans()) {
            let f = |k: &str| q[k].as_f64().unwrap_or(0.0);
            let src = mx.sources().iter().find(|s| s.id == p.id);
            println!(
                "  {:<16} {:>10} {:>9.4} {:>9.3} {:>5} {:>5} {:>9} {:>8.3} {:>10.1}",
                p.id,
                src.map(|s| s.len()).unwrap_or(0),
                p.fraction,
                f("expected_per_batch"),
                f("min_per_batch"),
                f("max_per_batch"),
                f("total"),
                f("epochs"),
                src.map(|s| s.mean_tokens()).unwrap_or(0.0)
            );
        }
        let show = mx.steps().min(4);
        for s in 0..show {
            let c = mx.batch_counts(s);
            let parts: Vec<String> = mx
                .plans()
                .iter()
                .zip(&c)
                .map(|(p, n)| format!("{}={n}", p.id))
                .collect();
            println!("  step {s}: {}", parts.join(" "));
        }
        println!("  manifest: {}", out.join(shards::MANIFEST_FILE).display());
    }
    Ok(crate::exit_for(std::iter::once(&r)))
}

pub fn cmd_pack(a: &PackArgs) -> Result<ExitCode> {
    let (mut cfg, mx) = open(&a.config, a.stage)?;
    if let Some(p) = cfg.pack.as_mut() {
        p.max_len = a.max_len.unwrap_or(p.max_len);
        p.world_size = a.world_size.unwrap_or(p.world_size);
        p.tokens_per_step = a.tokens_per_step.or(p.tokens_per_step);
        if let Some(n) = a.best_fit {
            p.fit = mixer::FitRule::Best;
            p.lookahead = n;
        }
    }
    cfg.validate()?;
    let (exec, opts) = crate::run_options(&a.run)?;
    let r = mixer::write_packed(&mx, &cfg, &a.out, &exec, &opts)?;
    crate::print_report(&r);
    if r.committed {
        let o = <records::PackAttrs as records::KindAttrs>::open(&a.out)?;
        let p = &o.attrs;
        println!(
            "stage {}: {} samples -> {} sequences of <= {} tokens over {} rank(s): {} tokens, padding {:.2}% (labels: {})",
            p.stage,
            p.samples,
            p.packs,
            p.max_len,
            p.world_size,
            p.tokens,
            100.0 * p.padding_fraction,
            p.labels
        );
        println!(
            "  manifest: {}",
            a.out.join(shards::MANIFEST_FILE).display()
        );
    }
    Ok(crate::exit_for(std::iter::once(&r)))
}

pub fn cmd_mix_cursor(a: &CursorArgs) -> Result<ExitCode> {
    let (_, mx) = open(&a.config, a.stage)?;
    if a.step > mx.steps() {
        bail!("step {} is past the stage's {} steps", a.step, mx.steps());
    }
    println!("{}", serde_json::to_string_pretty(&mx.cursor(a.step))?);
    Ok(ExitCode::SUCCESS)
}

pub fn cmd_make_embodied_vqa(a: &EmbodiedArgs) -> Result<ExitCode> {
    let r = ingest::make_embodied_vqa(
        &a.chunks,
        &a.out,
        &ingest::EmbodiedOptions {
            seed: a.seed,
            per_episode: a.per_episode,
            source_tag: a.source.clone(),
            video_root: a.video_root.clone(),
            ..Default::default()
        },
    )?;
    println!(
        "embodied vqa: {} records from {} episodes ({})",
        r.records,
        r.episodes,
        r.by_template
            .iter()
            .map(|(k, v)| format!("{k}: {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!(
        "  manifest: {}",
        a.out.join(shards::MANIFEST_FILE).display()
    );
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
pub struct VlmTokenizerArgs {
    /// The VLM's Hugging Face tokenizer.json (e.g. assets/tokenizers/qwen3/tokenizer.json).
    #[arg(long)]
    base: PathBuf,
    /// Mix config whose `[tokens]` action_offset / action_count the stream uses.
    #[arg(long)]
    config: PathBuf,
    /// The tokenizer.json to write (base + `<act_0>..`).
    #[arg(long)]
    out: PathBuf,
}

pub fn cmd_vlm_tokenizer(a: &VlmTokenizerArgs) -> Result<ExitCode> {
    let cfg = mixer::MixConfig::load(&a.config)?;
    let t = &cfg.tokens;
    let v = mixer::export_action_vocab(&a.base, t.action_offset, t.action_count, &a.out)?;
    println!(
        "{}: {} base ids + {} action tokens {}..{} at ids {}..{}",
        a.out.display(),
        v.base_ids,
        v.count,
        mixer::action_token(0),
        mixer::action_token(v.count - 1),
        v.offset,
        v.offset + v.count - 1
    );
    Ok(ExitCode::SUCCESS)
}
