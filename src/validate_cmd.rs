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
    #[arg(long)]
    config: PathBuf,
    /// Override chunk.horizon (episodes shorter than it are reported).
    #[arg(long)]
    horizon: Option<usize>,
    /// Write every finding as JSON here (`vla-validate` v1, FORMAT.md).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write a Markdown report here.
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// Exit 1 on errors (default), or on warnings too.
    #[arg(long, value_enum, default_value_t = FailOn::Error)]
    fail_on: FailOn,
}

#[derive(Clone, Copy, ValueEnum)]
enum FailOn {
    Error,
    Warn,
}

pub fn cmd_validate(a: &ValidateArgs) -> Result<ExitCode> {
    let mut cfg = ingest::IngestConfig::load(&a.config)?;
    if let Some(h) = a.horizon {
        cfg.chunk.horizon = h;
    }
    let report = validate::validate(&cfg)?;
    print!("{}", validate::summary_text(&report));
    if let Some(p) = &a.json {
        let mut b = serde_json::to_vec_pretty(&report)?;
        b.push(b'\n');
        std::fs::write(p, b).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = &a.markdown {
        std::fs::write(p, validate::markdown(&report))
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
