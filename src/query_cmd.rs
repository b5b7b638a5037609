//! `pipeline query`: SQL over shard datasets (the `query` crate).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{anyhow, Result};
use clap::{Args, ValueEnum};

#[derive(Clone, Copy, ValueEnum)]
pub enum Format {
    /// An aligned table.
    Table,
    /// One JSON object per row.
    Jsonl,
}

#[derive(Args)]
pub struct QueryArgs {
    /// Shard dataset, queried as table `data` and as its record kind
    /// (`action_chunks`, `action_codes`, `vqa`, `mixed_samples`, ...).
    dir: PathBuf,
    /// The SQL (polars' dialect), e.g. "SELECT embodiment, COUNT(*) FROM data GROUP BY embodiment".
    sql: String,
    /// More datasets, as NAME=DIR (for joins).
    #[arg(long = "table", value_name = "NAME=DIR")]
    tables: Vec<String>,
    #[arg(long, value_enum, default_value = "table")]
    format: Format,
    /// Rows a table prints at most.
    #[arg(long, default_value_t = 50)]
    max_rows: usize,
}

pub fn cmd_query(a: &QueryArgs) -> Result<ExitCode> {
    let mut tables = query::default_tables(&a.dir)?;
    for t in &a.tables {
        let (name, dir) = t
            .split_once('=')
            .ok_or_else(|| anyhow!("--table {t:?}: expected NAME=DIR"))?;
        tables.push(query::Table {
            name: name.to_string(),
            dir: dir.into(),
        });
    }
    let df = query::run(&tables, &a.sql)?;
    match a.format {
        Format::Jsonl => print!("{}", query::json_lines(&df)?),
        Format::Table => {
            // polars' table printer reads its limits from the environment.
            std::env::set_var("POLARS_FMT_MAX_ROWS", a.max_rows.to_string());
            std::env::set_var("POLARS_FMT_STR_LEN", "48");
            println!("{df}");
        }
    }
    Ok(ExitCode::SUCCESS)
}
