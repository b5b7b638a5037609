//! `pipeline shards inspect`: a person's view of a dataset.

use std::path::Path;
use std::process::ExitCode;

use anyhow::Result;
use arrow_cast::display::{ArrayFormatter, FormatOptions};

pub fn inspect(dir: &Path, rows: usize) -> Result<ExitCode> {
    let ds = shards::ShardDataset::open(dir)?;
    let m = ds.manifest();
    println!("dataset:   {}", dir.display());
    println!("format:    {} v{}, kind {}", m.format, m.version, m.kind);
    println!("rows:      {} in {} shards", m.total_rows, m.shards.len());
    println!("schema:    {}", m.schema_fingerprint);
    for f in ds.schema().fields() {
        println!(
            "  {:<14} {}{}",
            f.name(),
            f.data_type(),
            if f.is_nullable() { " (nullable)" } else { "" }
        );
    }
    for (k, v) in &m.attrs {
        let s = v.to_string();
        let s = if s.len() > 160 {
            format!("{}...", &s[..s.floor_char_boundary(157)])
        } else {
            s
        };
        println!("attr {k}: {s}");
    }
    println!(
        "provenance: {} inputs, config {}, {}",
        m.provenance.inputs.len(),
        m.provenance.config_hash,
        m.provenance.tool
    );
    let opts = FormatOptions::default();
    let mut shown = 0usize;
    for batch in ds.range(0, rows as u64) {
        let batch = batch?;
        for r in 0..batch.num_rows() {
            println!("row {shown}:");
            for (i, f) in batch.schema().fields().iter().enumerate() {
                let fmt = ArrayFormatter::try_new(batch.column(i).as_ref(), &opts)?;
                let s = fmt.value(r).to_string();
                let s = if s.len() > 200 {
                    format!(
                        "{}... ({} chars)",
                        &s[..s.floor_char_boundary(197)],
                        s.len()
                    )
                } else {
                    s
                };
                println!("  {:<14} {s}", f.name());
            }
            shown += 1;
        }
    }
    Ok(ExitCode::SUCCESS)
}
