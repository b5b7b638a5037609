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
