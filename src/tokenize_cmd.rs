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
}

#[derive(Args)]
pub struct TokenizeArgs {
    /// FACT checkpoint directory: a train-tokenizer --out, or one of its
    /// checkpoints/step-* directories.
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
        outcome.out.join(tokenize::train_run::REPORT_FILE).display()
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
