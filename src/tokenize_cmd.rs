//! `pipeline train-tokenizer` and `pipeline tokenize`: FACT as a pipeline stage.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;

#[derive(Args)]
pub struct TrainTokenizerArgs {
    /// Training config (TOML); see configs/fact-g1.toml.
    #[arg(long)]
    config: PathBuf,
    /// The action_chunks dataset (overrides `data` in the config).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Output directory (overrides `out` in the config).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override train.steps.
    #[arg(long)]
    steps: Option<usize>,
    /// Threads for candle and the fused kernels (default: RAYON_NUM_THREADS
    /// if set, else 1, the fastest on small shared machines).
    #[arg(long)]
    threads: Option<usize>,
    /// Discard the checkpoints of a run with a different config.
    #[arg(long)]
    force: bool,
    /// No progress bar even on a terminal.
    #[arg(long)]
    no_progress: bool,
    /// `cpu`, or `cuda` / `cuda:N` (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: String,
}

#[derive(Args)]
pub struct TokenizeArgs {
    /// Model folder: a train-tokenizer --out (FACT/VQ) or one of its
    /// checkpoints/step-* directories, or a fit-tokenizer --out (PCA+PQ).
    #[arg(long)]
    model: PathBuf,
    /// The action_chunks dataset to encode.
    #[arg(long)]
    data: PathBuf,
    /// Output action_codes dataset directory.
    #[arg(long)]
    out: PathBuf,
    /// Chunks per encoder call (part of the job config).
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Chunk rows per work unit (part of the job config).
    #[arg(long, default_value_t = 8192)]
    rows_per_unit: u64,
    #[command(flatten)]
    run: crate::RunArgs,
}

/// candle sizes its matmul parallelism from `RAYON_NUM_THREADS` at every
/// call and its elementwise pool at first use; set it before any candle call.
fn set_threads(n: usize) {
    std::env::set_var("RAYON_NUM_THREADS", n.max(1).to_string());
}

pub fn cmd_train_tokenizer(a: &TrainTokenizerArgs) -> Result<ExitCode> {
    match a.threads {
        Some(n) => set_threads(n),
        None if std::env::var_os("RAYON_NUM_THREADS").is_none() => set_threads(1),
        None => {}
    }
    let mut cfg = tokenize::TrainRunConfig::load(&a.config)?;
    if let Some(d) = &a.data {
        cfg.data = Some(d.clone());
    }
    if let Some(o) = &a.out {
        cfg.out = Some(o.clone());
    }
    if let Some(s) = a.steps {
        cfg.train.steps = s;
    }
    let step_delay = match std::env::var("PIPELINE_STEP_DELAY_MS") {
        Ok(v) => Duration::from_millis(
            v.parse()
                .context("PIPELINE_STEP_DELAY_MS must be an integer")?,
        ),
        Err(_) => Duration::ZERO,
    };
    let opts = tokenize::TrainRunOptions {
        force: a.force,
        progress: !a.no_progress,
        step_delay,
        device: tokenize::device_by_name(&a.device)?,
    };
    let outcome = tokenize::train_tokenizer(&cfg, &opts)?;
    let r = &outcome.report;
    if outcome.already_complete {
        println!(
            "{}: already trained ({} steps); nothing to do",
            outcome.out.display(),
            r.steps
        );
    } else {
        println!(
            "trained {} for {} steps ({:.2} epochs, batch {}) in {:.1} s ({:.2} steps/s, {} threads){}",
            r.tokenizer,
            r.steps,
            r.epochs,
            r.batch_size,
            r.wall_s,
            r.steps_per_s,
            r.rayon_threads,
            r.resumed_from_step.map(|s| format!(", resumed from step {s}")).unwrap_or_default()
        );
    }
    if let Some(l) = &r.train_tail {
        println!(
            "  train loss (mean of last {} steps): {:.4} (flow {:.4}, entropy {:.4}, commitment {:.4})",
            l.steps, l.total, l.flow, l.entropy, l.commitment
        );
    }
    let v = &r.validation;
    if let (Some(i), Some(f)) = (&v.initial, &v.last) {
        println!(
            "  validation MSE ({} chunks, mean decode): normalized {:.5} (untrained {:.5}), raw {:.6} (untrained {:.6}); {} codes used, perplexity {:.1}",
            f.chunks, f.mse_norm, i.mse_norm, f.mse_raw, i.mse_raw, f.unique_codes, f.code_perplexity
        );
    }
    println!("  model:  {}", outcome.out.display());
    println!(
        "  report: {}",
        outcome
            .out
            .join(tokenize::train_stage::REPORT_FILE)
            .display()
    );
    Ok(ExitCode::SUCCESS)
}

pub fn cmd_tokenize(a: &TokenizeArgs) -> Result<ExitCode> {
    // Units run in parallel (--workers); inside a unit candle runs
    // single-threaded so codes cannot depend on the machine's core count.
    set_threads(1);
    let (exec, opts) = crate::run_options(&a.run)?;
    let cfg = tokenize::CodesConfig {
        rows_per_unit: a.rows_per_unit,
        batch: a.batch,
        ..tokenize::CodesConfig::default()
    };
    let r = tokenize::tokenize_codes(&a.model, &a.data, &a.out, cfg, &exec, &opts)?;
    crate::print_report(&r);
    if r.committed {
        let m = shards::Manifest::load(&a.out)?;
        let bytes: u64 = m.shards.iter().map(|s| s.bytes).sum();
        println!(
            "codes: {} rows (L={}, vocab {}) in {} shards, {:.2} MiB; {} chunks encoded in {:.2} s ({:.0} chunks/s, {} workers)",
            m.total_rows,
            m.attrs.get("code_len").and_then(|v| v.as_u64()).unwrap_or(0),
            m.attrs.get("vocab").and_then(|v| v.as_u64()).unwrap_or(0),
            m.shards.len(),
            bytes as f64 / (1 << 20) as f64,
            r.items,
            r.elapsed_s,
            r.items as f64 / r.elapsed_s.max(1e-9),
            exec.workers
        );
        println!(
            "  manifest: {}",
            a.out.join(shards::MANIFEST_FILE).display()
        );
        println!("  verify:   pipeline shards verify {}", a.out.display());
    }
    Ok(crate::exit_for(std::iter::once(&r)))
}

#[derive(Args)]
pub struct FitTokenizerArgs {
    /// The action_chunks dataset (one embodiment, or several with --union-slots).
    #[arg(long)]
    data: PathBuf,
    /// Output model folder.
    #[arg(long)]
    out: PathBuf,
    /// Tokens per chunk (L).
    #[arg(long, default_value_t = 16)]
    tokens: usize,
    /// Entries of each token's codebook: the vocabulary (K).
    #[arg(long, default_value_t = 4096)]
    codebook: usize,
    /// Principal axes kept (0 = 8 per token).
    #[arg(long, default_value_t = 0)]
    coefficients: usize,
    /// How axes are dealt to tokens: balanced, round_robin or contiguous.
    #[arg(long, default_value = "balanced")]
    deal: String,
    /// Lloyd iterations of each codebook's k-means.
    #[arg(long, default_value_t = 40)]
    iterations: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// One code over the union of every embodiment's slots (a
    /// multi-embodiment dataset) instead of one embodiment's.
    #[arg(long)]
    union_slots: bool,
    /// Episodes held out for validation and test (the FACT checkpoints' split).
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    #[arg(long, default_value_t = 0.1)]
    test_fraction: f64,
}

pub fn cmd_fit_tokenizer(a: &FitTokenizerArgs) -> Result<ExitCode> {
    let deal =
        serde_json::from_value(serde_json::Value::String(a.deal.clone())).with_context(|| {
            format!(
                "--deal must be balanced, round_robin or contiguous, got {:?}",
                a.deal
            )
        })?;
    let cfg = tokenize::FitConfig {
        pq: tokenize::baselines::PqConfig {
            tokens: a.tokens,
            codebook: a.codebook,
            coefficients: a.coefficients,
            deal,
            iterations: a.iterations,
            seed: a.seed,
            union_slots: a.union_slots,
        },
        val_fraction: a.val_fraction,
        test_fraction: a.test_fraction,
    };
    let r = tokenize::fit_tokenizer(&cfg, &a.data, &a.out)?;
    println!(
        "fitted {} on {} chunks ({} training episodes) in {:.1} s; kept axes hold {:.4}% of the variance",
        r.tokenizer,
        r.train_chunks,
        r.train_episodes,
        r.fit_s,
        100.0 * r.variance_kept
    );
    println!("  model: {}", r.out.display());
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
pub struct EvalTokenizerArgs {
    /// Model folder: a train-tokenizer output (FACT or VQ), a fit-tokenizer
    /// output (PCA+PQ), or a FAST / binning folder (report models).
    #[arg(long)]
    model: PathBuf,
    /// The action_chunks dataset to score on.
    #[arg(long)]
    data: PathBuf,
    /// Which episodes: the model's validation or test episodes, or all.
    #[arg(long, default_value = "val")]
    split: tokenize::evaluate::SplitPart,
    /// Override the split the model was trained with (its run.json).
    #[arg(long, requires = "test_fraction")]
    val_fraction: Option<f64>,
    #[arg(long, requires = "val_fraction")]
    test_fraction: Option<f64>,
    /// Score at most this many chunks, spread evenly over the split.
    #[arg(long)]
    max_chunks: Option<usize>,
    /// FACT decode: solver steps (default: the model's decode_steps).
    #[arg(long)]
    decode_steps: Option<usize>,
    /// FACT decode: euler, heun or midpoint (default: the model's).
    #[arg(long)]
    solver: Option<String>,
    /// FACT decode: `mean` (z = 0) or `noise` (seeded; default: the model's).
    #[arg(long)]
    noise: Option<String>,
    /// FACT decode: time-grid shift (1 = uniform; default: the model's).
    #[arg(long)]
    grid_shift: Option<f64>,
    /// Seed of decode noise and of the one-token corruption test.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also write the full result as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Threads for candle (default 1).
    #[arg(long, default_value_t = 1)]
    threads: usize,
}

fn decode_override(
    a: &EvalTokenizerArgs,
    model: &tokenize::FactConfig,
) -> Result<Option<tokenize::DecodeOptions>> {
    if a.decode_steps.is_none() && a.solver.is_none() && a.noise.is_none() && a.grid_shift.is_none()
    {
        return Ok(None);
    }
    let noise = match a.noise.as_deref() {
        None if model.decode_from_mean => tokenize::DecodeNoise::Mean,
        None | Some("noise") => tokenize::DecodeNoise::Seeded(a.seed),
        Some("mean") => tokenize::DecodeNoise::Mean,
        Some(o) => anyhow::bail!("--noise must be mean or noise, got {o:?}"),
    };
    let mut o = tokenize::DecodeOptions::of_model(model, noise);
    if let Some(s) = a.decode_steps {
        anyhow::ensure!(s >= 1, "--decode-steps must be >= 1");
        o.steps = s;
    }
    if let Some(s) = &a.solver {
        o.solver = serde_json::from_value(serde_json::Value::String(s.clone()))
            .with_context(|| format!("--solver must be euler, heun or midpoint, got {s:?}"))?;
    }
    if let Some(g) = a.grid_shift {
        anyhow::ensure!(g > 0.0 && g.is_finite(), "--grid-shift must be positive");
        o.grid_shift = g;
    }
    Ok(Some(o))
}

pub fn cmd_eval_tokenizer(a: &EvalTokenizerArgs) -> Result<ExitCode> {
    set_threads(a.threads);
    let fractions = match (a.val_fraction, a.test_fraction) {
        (Some(v), Some(t)) => Some(tokenize::evaluate::SplitFractions {
            val_fraction: v,
            test_fraction: t,
        }),
        _ => None,
    };
    let decode = match tokenize::evaluate::open_model(&a.model)? {
        tokenize::evaluate::Model::Fact(f) => decode_override(a, f.config())?,
        _ => {
            anyhow::ensure!(
                a.decode_steps.is_none() && a.solver.is_none() && a.noise.is_none(),
                "--decode-steps, --solver and --noise apply to FACT models only"
            );
            None
        }
    };
    let opts = tokenize::evaluate::EvalOptions {
        split: a.split,
        fractions,
        max_chunks: a.max_chunks,
        decode,
        seed: a.seed,
    };
    let r = tokenize::evaluate::eval_tokenizer(&a.model, &a.data, &opts)?;
    print_eval(&r);
    if let Some(p) = &a.json {
        let mut b = serde_json::to_vec_pretty(&r)?;
        b.push(b'\n');
        std::fs::write(p, b).with_context(|| format!("writing {}", p.display()))?;
        println!("  json: {}", p.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn print_eval(r: &tokenize::evaluate::EvalReport) {
    let v = &r.result;
    let e = &v.error;
    println!(
        "{} on {} ({:?} split: {} episodes, {} chunks)",
        v.tokenizer, r.data, r.split, r.episodes, e.chunks
    );
    if let Some(d) = &r.decode {
        println!("  decode: {d}");
    }
    println!(
        "  tokens per chunk: {:.2} mean ({:.0}..{:.0}), vocab {}, {:.0} bits per chunk",
        v.tokens_per_chunk.mean,
        v.tokens_per_chunk.min,
        v.tokens_per_chunk.max,
        v.vocab_size,
        v.bits_per_chunk
    );
    println!(
        "  MSE normalized: mean {:.3e}, median {:.3e}; raw: mean {:.3e}, median {:.3e}",
        e.mse_norm_mean, e.mse_norm_median, e.mse_raw_mean, e.mse_raw_median
    );
    println!(
        "  decode failures: {} ({:.2}%); one-token corruption: {}/{} decoded ({:.1}%)",
        v.decode_failures,
        100.0 * v.decode_failure_rate,
        v.robustness.decoded,
        v.robustness.corrupted,
        100.0 * v.robustness.decoded_fraction
    );
    println!("  per slot (normalized MSE):");
    for d in &v.per_dim {
        println!(
            "    {:<24} {:<18} {:.3e} (raw {:.3e})",
            d.embodiment, d.slot, d.mse_norm, d.mse_raw
        );
    }
}

#[derive(Args)]
pub struct DecodeArgs {
    /// The model that made the codes (train-tokenizer output or checkpoint).
    #[arg(long)]
    model: PathBuf,
    /// The action_codes dataset to decode.
    #[arg(long)]
    codes: PathBuf,
    /// Output decoded_actions dataset directory.
    #[arg(long)]
    out: PathBuf,
    /// Solver steps (default: the model's decode_steps).
    #[arg(long)]
    steps: Option<usize>,
    /// Decode from z = 0 (`mean`) or from seeded noise (`noise`); default: the model's.
    #[arg(long)]
    noise: Option<String>,
    /// Seed of the decode noise (row r uses stream r).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Code rows per work unit (part of the job config).
    #[arg(long, default_value_t = 8192)]
    rows_per_unit: u64,
    #[command(flatten)]
    run: crate::RunArgs,
}

pub fn cmd_decode(a: &DecodeArgs) -> Result<ExitCode> {
    set_threads(1);
    let (exec, opts) = crate::run_options(&a.run)?;
    let mean = match a.noise.as_deref() {
        None => None,
        Some("mean") => Some(true),
        Some("noise") => Some(false),
        Some(o) => anyhow::bail!("--noise must be mean or noise, got {o:?}"),
    };
    let cfg = tokenize::DecodeJobConfig {
        rows_per_unit: a.rows_per_unit,
        steps: a.steps,
        mean,
        seed: a.seed,
        ..tokenize::DecodeJobConfig::default()
    };
    let r = tokenize::decode_codes(&a.model, &a.codes, &a.out, cfg, &exec, &opts)?;
    crate::print_report(&r);
    if r.committed {
        let m = shards::Manifest::load(&a.out)?;
        println!(
            "decoded: {} chunks in {} shards ({:.0} chunks/s, {} workers)",
            m.total_rows,
            m.shards.len(),
            r.items as f64 / r.elapsed_s.max(1e-9),
            exec.workers
        );
        println!(
            "  manifest: {}",
            a.out.join(shards::MANIFEST_FILE).display()
        );
        println!(
            "  inspect:  pipeline shards inspect {} --rows 1",
            a.out.display()
        );
    }
    Ok(crate::exit_for(std::iter::once(&r)))
}
