//! `pipeline export lerobot`: an action-chunk dataset's episodes as a
//! LeRobot v3.0 dataset (`ingest::export`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Args, Subcommand, ValueEnum};
use ingest::export::{self, NameStyle};

#[derive(Subcommand)]
pub enum ExportCmd {
    /// Write the episodes an action-chunk dataset holds as a LeRobot v3.0
    /// dataset: one row per frame in raw robot units, read again from the
    /// dataset's sources (each input file checked against the manifest),
    /// with meta/info.json, stats.json, episodes and tasks, and the camera
    /// videos where every exported episode has its file. A dataset of
    /// several sources becomes one LeRobot dataset per source, in
    /// OUT/<source name>/; one source is written to OUT itself.
    Lerobot(LerobotArgs),
}

#[derive(Args)]
pub struct LerobotArgs {
    /// The action-chunk dataset (made by `pipeline ingest`).
    #[arg(long = "from")]
    from: PathBuf,
    /// Output folder (built as OUT.tmp-export, renamed when complete).
    #[arg(long)]
    out: PathBuf,
    /// Ingest config whose sources replace the ones recorded in the
    /// dataset's _jobs/chunks/job.json (e.g. when the sources moved).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Feature names: the source's own (all dimensions), or the unified
    /// slot names (only the dimensions mapped to a slot).
    #[arg(long, value_enum, default_value_t = Names::Source)]
    names: Names,
    /// The ffmpeg binary that reads the videos' size and codec (default:
    /// $PIPELINE_FFMPEG, else `ffmpeg` on PATH).
    #[arg(long)]
    ffmpeg: Option<PathBuf>,
    /// Leave camera videos out.
    #[arg(long)]
    no_videos: bool,
    /// Replace OUT if it exists.
    #[arg(long)]
    force: bool,
}

#[derive(Clone, Copy, ValueEnum)]
enum Names {
    Source,
    Unified,
}

pub fn cmd_export(cmd: &ExportCmd) -> Result<ExitCode> {
    let ExportCmd::Lerobot(a) = cmd;
    let opts = export::ExportOptions {
        from: a.from.clone(),
        out: a.out.clone(),
        config: a.config.clone(),
        names: match a.names {
            Names::Source => NameStyle::Source,
            Names::Unified => NameStyle::Unified,
        },
        ffmpeg: a
            .ffmpeg
            .clone()
            .or_else(|| std::env::var_os("PIPELINE_FFMPEG").map(PathBuf::from))
            .unwrap_or_else(|| PathBuf::from("ffmpeg")),
        videos: !a.no_videos,
        force: a.force,
    };
    for s in export::export_lerobot(&opts)? {
        println!(
            "{}: {} episodes, {} frames, {} tasks, cameras [{}] -> {}",
            s.source,
            s.episodes,
            s.frames,
            s.tasks,
            s.cameras.join(", "),
            s.dir.display()
        );
        if !s.warnings.is_empty() {
            println!("  {} warnings (above)", s.warnings.len());
        }
    }
    Ok(ExitCode::SUCCESS)
}
