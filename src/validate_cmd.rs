//! `pipeline validate`: the dataset checks of `ingest::validate`, as a
//! terminal summary, JSON and Markdown, with an exit code CI can gate on.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use ingest::validate::{self, Severity};

#[derive(Args)]
pub struct ValidateArgs {
    /// Ingest config (TOML) whose sources are checked; nothing is written
    /// to its `out`.
    #[arg(long, conflicts_with_all = ["path", "kind", "fps"], required_unless_present = "path")]
    config: Option<PathBuf>,
    /// One dataset to check without a config (with --type): its dimensions
    /// are read from its own metadata.
    #[arg(requires = "kind")]
    path: Option<PathBuf>,
    /// The dataset's format, as `type =` of an ingest config spells it
    /// (lerobot, rlds, aloha, agibot; a bag needs --config for its topics).
    #[arg(long = "type", value_parser = parse_kind)]
    kind: Option<ingest::SourceKind>,
    /// Control rate, for formats that do not record it (RLDS).
    #[arg(long)]
    fps: Option<f64>,
    /// The ffmpeg that probes video files (default: $PIPELINE_FFMPEG, else
    /// `ffmpeg` on PATH; without one, videos are only checked to exist).
    #[arg(long)]
    ffmpeg: Option<PathBuf>,
    /// How much of each video file to decode: none (header and frame
    /// count), sample (the first and last frame shown), all (every frame).
    #[arg(long, value_enum, default_value_t = Decode::Sample)]
    decode_videos: Decode,
    /// Override chunk.horizon (episodes shorter than it are reported).
    #[arg(long)]
    horizon: Option<usize>,
    /// Write every finding as JSON here (`vla-validate` v1, FORMAT.md).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write a Markdown report here, with its plots (SVG: episode lengths,
    /// per-dimension ranges) beside it as `<report>-<source>-*.svg`.
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// Exit 1 on errors (default), or on warnings too.
    #[arg(long, value_enum, default_value_t = FailOn::Error)]
    fail_on: FailOn,
}

#[derive(Clone, Copy, ValueEnum)]
enum Decode {
    None,
    Sample,
    All,
}

#[derive(Clone, Copy, ValueEnum)]
enum FailOn {
    Error,
    Warn,
}

/// A `--type` value, spelled as the config's `type =`.
fn parse_kind(s: &str) -> Result<ingest::SourceKind, String> {
    serde_json::from_value(serde_json::Value::String(s.to_string()))
        .map_err(|_| format!("{s:?} is not a source type (lerobot, rlds, aloha, agibot, bag)"))
}

pub fn cmd_validate(a: &ValidateArgs) -> Result<ExitCode> {
    let mut cfg = match (&a.config, &a.path, a.kind) {
        (Some(c), _, _) => ingest::IngestConfig::load(c)?,
        (None, Some(p), Some(k)) => ingest::sources::probe::single_source(p, k, a.fps)?,
        _ => anyhow::bail!("give --config C, or a dataset PATH with --type T"),
    };
    if let Some(h) = a.horizon {
        cfg.chunk.horizon = h;
    }
    let opts = validate::ValidateOptions {
        ffmpeg: a
            .ffmpeg
            .clone()
            .or_else(|| std::env::var_os("PIPELINE_FFMPEG").map(PathBuf::from))
            .or_else(|| on_path("ffmpeg")),
        decode: match a.decode_videos {
            Decode::None => validate::VideoDecode::None,
            Decode::Sample => validate::VideoDecode::Sample,
            Decode::All => validate::VideoDecode::All,
        },
    };
    let report = validate::validate(&cfg, &opts)?;
    print!("{}", validate::summary_text(&report));
    if let Some(p) = &a.json {
        let mut b = serde_json::to_vec_pretty(&report)?;
        b.push(b'\n');
        std::fs::write(p, b).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = &a.markdown {
        // The plots go beside the report, named after it.
        let prefix = p
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| "validate".into());
        let dir = p.parent().unwrap_or(std::path::Path::new(""));
        for (name, svg) in validate::plot_files(&report, &prefix) {
            let f = dir.join(name);
            std::fs::write(&f, svg).with_context(|| format!("writing {}", f.display()))?;
        }
        std::fs::write(p, validate::markdown(&report, Some(&prefix)))
            .with_context(|| format!("writing {}", p.display()))?;
    }
    let limit = match a.fail_on {
        FailOn::Error => Severity::Error,
        FailOn::Warn => Severity::Warning,
    };
    Ok(match report.worst() {
        Some(s) if s >= limit => ExitCode::from(1),
        _ => ExitCode::SUCCESS,
    })
}

/// `name` in a folder of $PATH, if there is one.
fn on_path(name: &str) -> Option<PathBuf> {
    std::env::split_paths(&std::env::var_os("PATH")?)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}
