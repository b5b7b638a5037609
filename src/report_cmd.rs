//! `pipeline report recon`: the tokenizer reconstruction comparison.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Args, Subcommand};

#[derive(Subcommand)]
pub enum ReportCmd {
    /// Train (or reuse) FACT and VQ-MSE at each code length, fit FAST/FAST+
    /// and binning, and compare their reconstruction on held-out episodes.
    Recon(ReconArgs),
}

#[derive(Args)]
pub struct ReconArgs {
    /// Report config (TOML); see configs/report-g1.toml.
    #[arg(long)]
    config: PathBuf,
    /// Output directory (overrides `out` in the config).
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    run: crate::RunArgs,
}

pub fn cmd_report(c: &ReportCmd) -> Result<ExitCode> {
    match c {
        ReportCmd::Recon(a) => cmd_recon(a),
    }
}

fn cmd_recon(a: &ReconArgs) -> Result<ExitCode> {
    // Training units and scoring run in parallel (--workers); inside each,
    // candle runs single-threaded so results do not depend on the core count.
    std::env::set_var("RAYON_NUM_THREADS", "1");
    let mut cfg = tokenize::report::ReportConfig::load(&a.config)?;
    if let Some(o) = &a.out {
        cfg.out = Some(o.clone());
    }
    let (exec, run) = crate::run_options(&a.run)?;
    let workers = match a.run.workers {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n,
    };
    let opts = tokenize::report::ReportOptions {
        executor: &exec,
        run,
        workers,
    };
    let outcome = tokenize::report::recon_report(&cfg, &opts)?;
    let mut code = 0u8;
    if let Some(r) = &outcome.train_job {
        crate::print_report(r);
        if !r.failed.is_empty() {
            code = 2;
        }
    }
    let rep = &outcome.report;
    println!(
        "{:<16} {:>14} {:>10} {:>12} {:>12} {:>9} {:>9}",
        "tokenizer", "tokens/chunk", "bits", "mse_norm", "mse_raw", "failures", "robust"
    );
    for r in &rep.results {
        println!(
            "{:<16} {:>14.1} {:>10.0} {:>12.4e} {:>12.4e} {:>9} {:>8.1}%",
            r.name,
            r.tokens_per_chunk.mean,
            r.bits_per_chunk,
            r.error.mse_norm_mean,
            r.error.mse_raw_mean,
            r.decode_failures,
            100.0 * r.robustness.decoded_fraction
        );
    }
    for s in &rep.skipped {
        println!("  not evaluated: {s}");
    }
    println!(
        "  report: {}",
        outcome.out.join(tokenize::report::REPORT_MD).display()
    );
    println!(
        "  json:   {}",
        outcome.out.join(tokenize::report::REPORT_JSON).display()
    );
    Ok(ExitCode::from(code))
}
