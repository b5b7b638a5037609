//! `pipeline ingest-vqa`: conversation files into a `vqa` shard dataset.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Result};
use clap::Args;

#[derive(Args)]
pub struct IngestVqaArgs {
    /// VQA ingest config (TOML); see configs/vqa-demo.toml.
    #[arg(long)]
    config: PathBuf,
    /// Output dataset directory (overrides `out` in the config).
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    run: crate::RunArgs,
}

pub fn cmd_ingest_vqa(a: &IngestVqaArgs) -> Result<ExitCode> {
    let cfg = ingest::VqaConfig::load(&a.config)?;
    let out = match (&a.out, &cfg.out) {
        (Some(o), _) | (None, Some(o)) => o.clone(),
        (None, None) => bail!(
            "no output directory: pass --out or set `out` in {}",
            a.config.display()
        ),
    };
    let job = ingest::VqaJob::open(cfg, &out)?;
    let (exec, opts) = crate::run_options(&a.run)?;
    let r = ingest::ingest_vqa(&job, &exec, &opts)?;
    crate::print_report(&r);
    if r.committed {
        let m = shards::Manifest::load(&out)?;
        let get = |k: &str| m.attrs.get(k).and_then(|v| v.as_u64()).unwrap_or(0);
        let skipped = get("skipped");
        println!(
            "vqa: {} records in {} shards, {} bad records skipped",
            get("records"),
            m.shards.len(),
            skipped
        );
        if let Some(list) = m.attrs.get("bad_records").and_then(|v| v.as_array()) {
            for b in list {
                println!("  SKIPPED {}", b.as_str().unwrap_or_default());
            }
            if skipped > list.len() as u64 {
                println!(
                    "  ... and {} more (only the first {} are listed)",
                    skipped - list.len() as u64,
                    ingest::MAX_BAD_RECORDS
                );
            }
        }
        println!("  manifest: {}", out.join(shards::MANIFEST_FILE).display());
        println!("  verify:   pipeline shards verify {}", out.display());
    }
    Ok(crate::exit_for(std::iter::once(&r)))
}

#[derive(Args)]
pub struct FramesArgs {
    /// A vqa or action_chunks dataset whose `<video>#frame=<N>` references
    /// are decoded, or ERIQ benchmark files (a `.json` file, or a folder of
    /// them such as make-eriq's OUT/eriq) whose records' `image` entries are.
    #[arg(long)]
    from: PathBuf,
    /// Where the referenced videos are (the chunk dataset's source root).
    #[arg(long)]
    video_root: PathBuf,
    /// Output `images` dataset directory.
    #[arg(long)]
    out: PathBuf,
    /// Longest side of the written images (aspect kept; 0 = as decoded).
    #[arg(long, default_value_t = 448)]
    max_side: u32,
    /// JPEG quality on ffmpeg's scale, 2 (best) to 31.
    #[arg(long, default_value_t = 3)]
    quality: u32,
    /// The ffmpeg binary (default: $PIPELINE_FFMPEG, else `ffmpeg` on PATH).
    #[arg(long)]
    ffmpeg: Option<PathBuf>,
    /// Video files per work unit.
    #[arg(long, default_value_t = 1)]
    files_per_unit: usize,
    /// Of a chunk dataset from several sources: the source (chunk `dataset`)
    /// whose frames are decoded, under --video-root.
    #[arg(long)]
    dataset: Option<String>,
    #[command(flatten)]
    run: crate::RunArgs,
}

pub fn cmd_frames(a: &FramesArgs) -> Result<ExitCode> {
    let ffmpeg = a
        .ffmpeg
        .clone()
        .or_else(|| std::env::var_os("PIPELINE_FFMPEG").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("ffmpeg"));
    let job = ingest::FramesJob::open(
        &a.from,
        &a.out,
        ingest::FramesOptions {
            video_root: a.video_root.clone(),
            max_side: a.max_side,
            quality: a.quality,
            ffmpeg,
            files_per_unit: a.files_per_unit,
            dataset: a.dataset.clone(),
            shards: Default::default(),
        },
    )?;
    let (exec, opts) = crate::run_options(&a.run)?;
    let r = ingest::extract_frames(&job, &exec, &opts)?;
    crate::print_report(&r);
    let mut partial = false;
    if r.committed {
        let m = shards::Manifest::load(&a.out)?;
        let get = |k: &str| m.attrs.get(k).and_then(|v| v.as_u64()).unwrap_or(0);
        println!(
            "images: {} frames in {} shards, {} references failed, {} not video frames",
            get("images"),
            m.shards.len(),
            get("skipped"),
            get("not_video")
        );
        let bad = m.attrs.get("bad_records").and_then(|v| v.as_array());
        for b in bad.into_iter().flatten().take(10) {
            println!("  FAILED {}", b.as_str().unwrap_or_default());
        }
        if get("skipped") > 10 {
            let more = get("skipped") - 10;
            println!("  ... and {more} more (attrs.bad_records lists the first 100)");
        }
        partial = get("skipped") > 0;
        println!(
            "  manifest: {}",
            a.out.join(shards::MANIFEST_FILE).display()
        );
    }
    let code = crate::exit_for(std::iter::once(&r));
    Ok(if partial && code == ExitCode::SUCCESS {
        ExitCode::from(2)
    } else {
        code
    })
}
