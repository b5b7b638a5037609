//! `pipeline`: the command line over the library crates. It parses flags,
//! sets up logging, calls one library entry point per subcommand and maps the
//! outcome to an exit code: 0 success, 1 error, 2 finished with failed units.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};

mod bag_cmd;
mod eval_cmd;
mod export_cmd;
mod inspect;
mod mix_cmd;
mod query_cmd;
mod report_cmd;
mod slurm_cmd;
mod tokenize_cmd;
mod validate_cmd;
mod vqa_cmd;

#[derive(Parser)]
#[command(
    name = "pipeline",
    version,
    about = "Robot data pipeline: ingest, tokenize, mix"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Convert robot datasets into normalized action-chunk shards.
    Ingest(IngestArgs),
    /// Compute per-embodiment normalization statistics only.
    Stats(IngestArgs),
    /// Check an ingest config's sources without ingesting: unreadable
    /// episodes, gaps, constant, stuck and clipped dimensions, jumps,
    /// duplicates, drift, missing videos (exit 1 on errors).
    Validate(validate_cmd::ValidateArgs),
    /// Convert VQA conversation files (LLaVA, ShareGPT, ERIQ) into vqa shards.
    IngestVqa(vqa_cmd::IngestVqaArgs),
    /// Decode the video frames a vqa or chunk dataset references into an
    /// images dataset (JPEG, keyed by the reference), with ffmpeg.
    Frames(vqa_cmd::FramesArgs),
    /// Robot recordings (ROS 1/2 bags, MCAP): topics, and decoded messages.
    Bag {
        #[command(subcommand)]
        cmd: bag_cmd::BagCmd,
    },
    /// Job folders.
    Jobs {
        #[command(subcommand)]
        cmd: JobsCmd,
    },
    /// Shard datasets.
    Shards {
        #[command(subcommand)]
        cmd: ShardsCmd,
    },
    /// Train the FACT action tokenizer on an action-chunk dataset (resumable).
    TrainTokenizer(tokenize_cmd::TrainTokenizerArgs),
    /// Encode an action-chunk dataset into action-code shards with a FACT
    /// checkpoint or a PCA+PQ model.
    Tokenize(tokenize_cmd::TokenizeArgs),
    /// Fit the classical tokenizer (PCA + product quantization) on an
    /// action-chunk dataset's training episodes.
    FitTokenizer(tokenize_cmd::FitTokenizerArgs),
    /// Score a trained tokenizer (FACT, VQ, FAST, binning, PCA+PQ) on a chunk
    /// dataset's validation or test episodes.
    EvalTokenizer(tokenize_cmd::EvalTokenizerArgs),
    /// Decode action-code shards back to action chunks (normalized and robot units).
    Decode(tokenize_cmd::DecodeArgs),
    /// Tokenizer reports (`report recon`: FACT vs VQ vs FAST vs binning).
    Report {
        #[command(subcommand)]
        cmd: report_cmd::ReportCmd,
    },
    /// Write a curriculum stage's mixed training stream (resumable job).
    Mix(mix_cmd::MixArgs),
    /// Print the resume cursor of a stage at a step.
    MixCursor(mix_cmd::CursorArgs),
    /// Count every mix source's tokens under the config's rule and store
    /// them beside its shards, for later mixes to read instead of counting.
    CountTokens(mix_cmd::CountArgs),
    /// Tokenize a stage's samples with the VLM's tokenizer and pack them
    /// into sequences of at most `[pack] max_len` tokens (input_ids,
    /// labels, position_ids, sample boundaries), per rank and step.
    Pack(mix_cmd::PackArgs),
    /// Write the VLM's tokenizer.json with the stream's action tokens added
    /// at the mix config's ids (refused if they collide with the base).
    VlmTokenizer(mix_cmd::VlmTokenizerArgs),
    /// Build template embodied VQA (vqa shards) from an action-chunk dataset.
    MakeEmbodiedVqa(mix_cmd::EmbodiedArgs),
    /// Multiple-choice embodied reasoning questions from an action-chunk
    /// dataset's annotations: training vqa shards and held-out ERIQ files.
    MakeEriq(mix_cmd::EriqArgs),
    /// SQL over a shard dataset, scanned lazily (polars): counts per
    /// embodiment / task / episode, episode lengths, code usage.
    Query(query_cmd::QueryArgs),
    /// Export an action-chunk dataset's episodes to another format
    /// (`export lerobot`: LeRobot v3.0, one dataset per source).
    Export {
        #[command(subcommand)]
        cmd: export_cmd::ExportCmd,
    },
    /// Score a model's answers on reasoning benchmarks (`eval eriq`).
    Eval {
        #[command(subcommand)]
        cmd: eval_cmd::EvalCmd,
    },
}

#[derive(Args, Clone)]
struct RunArgs {
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    workers: usize,
    /// Stop and do not commit once more than this many units failed
    /// (default: no limit; failed units are reported and the rest committed).
    #[arg(long)]
    max_failures: Option<usize>,
    /// Discard earlier progress and outputs if the config or inputs changed.
    #[arg(long)]
    force: bool,
    /// No progress bar even on a terminal.
    #[arg(long)]
    no_progress: bool,
    #[command(flatten)]
    exec: slurm_cmd::ExecutorArgs,
}

#[derive(Args)]
struct IngestArgs {
    /// Ingest config (TOML); see configs/ingest.example.toml.
    #[arg(long)]
    config: PathBuf,
    /// Output dataset directory (overrides `out` in the config).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override chunk.horizon.
    #[arg(long)]
    horizon: Option<usize>,
    /// Override chunk.stride.
    #[arg(long)]
    stride: Option<usize>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Subcommand)]
enum JobsCmd {
    /// Planned, done and failed units of the jobs in a dataset or job folder.
    Status { dir: PathBuf },
    /// Run one task of a job folder's worker plan (started by --executor slurm,
    /// or by a Kubernetes Indexed Job for --executor external).
    Worker(slurm_cmd::WorkerArgs),
}

#[derive(Subcommand)]
enum ShardsCmd {
    /// Check every shard's size and checksum against the manifest.
    Verify { dir: PathBuf },
    /// Print the manifest summary, schema and the first rows.
    Inspect {
        dir: PathBuf,
        /// Rows to print.
        #[arg(long, default_value_t = 2)]
        rows: usize,
    },
}

fn run_options(a: &RunArgs) -> Result<(slurm_cmd::CliExecutor, jobs::RunOptions)> {
    let delay = match std::env::var("PIPELINE_UNIT_DELAY_MS") {
        Ok(v) => Duration::from_millis(
            v.parse()
                .context("PIPELINE_UNIT_DELAY_MS must be an integer")?,
        ),
        Err(_) => Duration::ZERO,
    };
    Ok((
        slurm_cmd::executor(a.workers, &a.exec)?,
        jobs::RunOptions {
            max_failures: a.max_failures,
            force: a.force,
            progress: !a.no_progress,
            unit_delay: delay,
            tool: format!("pipeline {}", env!("CARGO_PKG_VERSION")),
        },
    ))
}

fn load_plan(a: &IngestArgs) -> Result<ingest::IngestPlan> {
    let mut cfg = ingest::IngestConfig::load(&a.config)?;
    if let Some(h) = a.horizon {
        cfg.chunk.horizon = h;
    }
    if let Some(s) = a.stride {
        cfg.chunk.stride = s;
    }
    cfg.validate()?;
    let out = match (&a.out, &cfg.out) {
        (Some(o), _) | (None, Some(o)) => o.clone(),
        (None, None) => bail!(
            "no output directory: pass --out or set `out` in {}",
            a.config.display()
        ),
    };
    Ok(ingest::IngestPlan::open(cfg, &out)?)
}

fn print_report(r: &jobs::JobReport) {
    println!(
        "{}: {} units planned, {} already done, {} ran, {} failed{}; {} rows from {} items in {:.2} s",
        r.kind,
        r.planned,
        r.skipped,
        r.ran,
        r.failed.len(),
        if r.not_run > 0 {
            format!(", {} not run (failure budget exhausted)", r.not_run)
        } else {
            String::new()
        },
        r.rows,
        r.items,
        r.elapsed_s
    );
    if let Some(q) = &r.queued {
        println!("  queued: {q}");
    }
    for f in &r.failed {
        println!("  FAILED {f}");
    }
}

fn exit_for<'a>(reports: impl Iterator<Item = &'a jobs::JobReport>) -> ExitCode {
    let mut code = 0u8;
    for r in reports {
        if !r.committed && !r.submitted() {
            return ExitCode::from(1);
        }
        if !r.failed.is_empty() {
            code = 2;
        }
    }
    ExitCode::from(code)
}

fn cmd_ingest(a: &IngestArgs) -> Result<ExitCode> {
    let start = std::time::Instant::now();
    let plan = load_plan(a)?;
    let (exec, opts) = run_options(&a.run)?;
    let outcome = ingest::ingest(&plan, &exec, &opts)?;
    for r in outcome.reports() {
        print_report(r);
    }
    let code = exit_for(outcome.reports());
    if let Some(c) = outcome.chunks.as_ref().filter(|c| c.committed) {
        let m = shards::Manifest::load(&plan.out)?;
        let bytes: u64 = m.shards.iter().map(|s| s.bytes).sum();
        let frames = m.attrs.get("frames").and_then(|v| v.as_u64()).unwrap_or(0);
        let secs = start.elapsed().as_secs_f64();
        println!(
            "dataset: {} episodes, {frames} frames -> {} chunks (H={}) in {} shards, {:.1} MiB, {secs:.2} s wall ({:.0} frames/s)",
            m.attrs.get("episodes").and_then(|v| v.as_u64()).unwrap_or(0),
            m.total_rows,
            m.attrs.get("horizon").and_then(|v| v.as_u64()).unwrap_or(0),
            m.shards.len(),
            bytes as f64 / (1 << 20) as f64,
            frames as f64 / secs.max(1e-9)
        );
        println!(
            "  manifest: {}",
            plan.out.join(shards::MANIFEST_FILE).display()
        );
        println!(
            "  stats:    {}",
            plan.out.join(records::STATS_FILE).display()
        );
        println!("  inspect:  pipeline shards inspect {}", plan.out.display());
        println!("  verify:   pipeline shards verify {}", plan.out.display());
        if !c.failed.is_empty() {
            println!(
                "  {} units failed: their episodes are missing; see pipeline jobs status {}",
                c.failed.len(),
                plan.out.display()
            );
        }
    }
    Ok(code)
}

fn cmd_stats(a: &IngestArgs) -> Result<ExitCode> {
    let plan = load_plan(a)?;
    let (exec, opts) = run_options(&a.run)?;
    let outcome = ingest::compute_stats(&plan, &exec, &opts)?;
    outcome.reports().for_each(print_report);
    if outcome.stats_committed() {
        let path = plan.out.join(records::STATS_FILE);
        let stats = records::StatsFile::load(&path)?;
        for (emb, e) in &stats.embodiments {
            for (field, list) in [("action", &e.action), ("state", &e.state)] {
                if list.is_empty() {
                    continue;
                }
                println!("{emb} {field}:");
                println!(
                    "  {:<18} {:>8} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10}",
                    "slot", "count", "mean", "std", "min", "q01", "q99", "max"
                );
                for s in list {
                    let d = &s.stats;
                    println!(
                        "  {:<18} {:>8} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>10.4}",
                        s.slot, d.count, d.mean, d.std, d.min, d.q01, d.q99, d.max
                    );
                }
            }
        }
        println!("stats: {}", path.display());
    }
    Ok(exit_for(outcome.reports()))
}

/// Job folders under a dataset (`DIR/_jobs/*`) or DIR itself.
fn job_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    if dir.join(jobs::JOB_FILE).exists() {
        return Ok(vec![dir.to_path_buf()]);
    }
    let root = dir.join(records::JOBS_DIR);
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir(&root) {
        for e in entries {
            let p = e?.path();
            if p.join(jobs::JOB_FILE).exists() {
                out.push(p);
            }
        }
    }
    out.sort();
    if out.is_empty() {
        bail!(
            "{}: no job folders found (expected {} or {}/*/{})",
            dir.display(),
            jobs::JOB_FILE,
            root.display(),
            jobs::JOB_FILE
        );
    }
    Ok(out)
}

fn cmd_jobs_status(dir: &Path) -> Result<ExitCode> {
    let mut code = 0u8;
    for d in job_dirs(dir)? {
        let st = jobs::status(&d)?;
        println!(
            "{} ({}): {} planned, {} done, {} failed, {} pending; {} rows",
            st.kind,
            d.display(),
            st.planned,
            st.done,
            st.failed.len(),
            st.pending,
            st.rows
        );
        for f in &st.failed {
            println!("  FAILED {f}");
        }
        if !st.failed.is_empty() || st.pending > 0 {
            code = 2;
        }
    }
    Ok(ExitCode::from(code))
}

fn cmd_verify(dir: &Path) -> Result<ExitCode> {
    let ds = shards::ShardDataset::open(dir)?;
    let r = ds.verify();
    for f in &r.failures {
        println!("BAD {f}");
    }
    println!(
        "{}: {} of {} shards ok, {:.1} MiB checked, {} rows",
        dir.display(),
        r.shards_ok,
        ds.manifest().shards.len(),
        r.bytes_checked as f64 / (1 << 20) as f64,
        ds.len()
    );
    Ok(if r.ok() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

/// Shard writing allocates a few MiB per row group and column and frees
/// them again; glibc's defaults serve each from a fresh `mmap` (or trim it
/// back to the kernel) and every page then faults in zeroed, about a
/// quarter of a chunk pass's time. Keeping allocations under 32 MiB in the
/// heap and trimming only past 512 MiB reuses them instead; peak memory is
/// what it was (bench/recording_rss.sh), freed memory just stays mapped.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn reuse_large_allocations() {
    // SAFETY: mallopt only sets allocator parameters; it is called before
    // any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn reuse_large_allocations() {}

fn main() -> ExitCode {
    reuse_large_allocations();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    let cli = Cli::parse();
    let res = match &cli.cmd {
        Cmd::Ingest(a) => cmd_ingest(a),
        Cmd::Stats(a) => cmd_stats(a),
        Cmd::Validate(a) => validate_cmd::cmd_validate(a),
        Cmd::IngestVqa(a) => vqa_cmd::cmd_ingest_vqa(a),
        Cmd::Frames(a) => vqa_cmd::cmd_frames(a),
        Cmd::Jobs {
            cmd: JobsCmd::Status { dir },
        } => cmd_jobs_status(dir),
        Cmd::Jobs {
            cmd: JobsCmd::Worker(a),
        } => slurm_cmd::cmd_worker(a),
        Cmd::Shards {
            cmd: ShardsCmd::Verify { dir },
        } => cmd_verify(dir),
        Cmd::Shards {
            cmd: ShardsCmd::Inspect { dir, rows },
        } => inspect::inspect(dir, *rows),
        Cmd::TrainTokenizer(a) => tokenize_cmd::cmd_train_tokenizer(a),
        Cmd::Tokenize(a) => tokenize_cmd::cmd_tokenize(a),
        Cmd::FitTokenizer(a) => tokenize_cmd::cmd_fit_tokenizer(a),
        Cmd::EvalTokenizer(a) => tokenize_cmd::cmd_eval_tokenizer(a),
        Cmd::Decode(a) => tokenize_cmd::cmd_decode(a),
        Cmd::Report { cmd } => report_cmd::cmd_report(cmd),
        Cmd::Mix(a) => mix_cmd::cmd_mix(a),
        Cmd::MixCursor(a) => mix_cmd::cmd_mix_cursor(a),
        Cmd::CountTokens(a) => mix_cmd::cmd_count_tokens(a),
        Cmd::Pack(a) => mix_cmd::cmd_pack(a),
        Cmd::VlmTokenizer(a) => mix_cmd::cmd_vlm_tokenizer(a),
        Cmd::MakeEmbodiedVqa(a) => mix_cmd::cmd_make_embodied_vqa(a),
        Cmd::MakeEriq(a) => mix_cmd::cmd_make_eriq(a),
        Cmd::Export { cmd } => export_cmd::cmd_export(cmd),
        Cmd::Eval { cmd } => eval_cmd::cmd_eval(cmd),
        Cmd::Query(a) => query_cmd::cmd_query(a),
        Cmd::Bag { cmd } => bag_cmd::run(cmd),
    };
    match res {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}
