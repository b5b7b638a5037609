//! SQL over shard datasets (`pipeline query`).
//!
//! The questions users ask of a dataset (how many chunks per embodiment,
//! how long are the episodes, which codes does the tokenizer use) are
//! aggregations over a few columns of many shards. polars scans the shard
//! files a manifest lists lazily, reading only the columns and row groups a
//! query needs, so they are answered without a reader of our own and
//! without loading the dataset. Shards are not re-checksummed here (that
//! reads every byte; `pipeline shards verify` does it).

use std::path::{Path, PathBuf};

use polars::prelude::*;
use polars::sql::SQLContext;
use serde_json::{Map, Number, Value};

/// Why a query could not run.
#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    #[error(transparent)]
    Shards(#[from] shards::ShardError),
    #[error("{path}: {reason}")]
    Dataset { path: PathBuf, reason: String },
    #[error("table name {0:?}: use letters, digits and `_`, not starting with a digit")]
    TableName(String),
    #[error("query: {0}")]
    Sql(String),
}

/// A dataset to query, under the name the SQL uses.
#[derive(Debug, Clone)]
pub struct Table {
    pub name: String,
    pub dir: PathBuf,
}

fn valid_name(n: &str) -> bool {
    n.chars()
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
        && n.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// The lazy scan of every shard of `dir`, in manifest order.
pub fn scan(dir: &Path) -> Result<LazyFrame, QueryError> {
    let m = shards::Manifest::load(dir)?;
    if m.shards.is_empty() {
        return Err(QueryError::Dataset {
            path: dir.to_path_buf(),
            reason: "the dataset has no shards".into(),
        });
    }
    let files: Vec<PlRefPath> = m
        .shards
        .iter()
        .map(|s| PlRefPath::new(dir.join(&s.file).to_string_lossy().as_ref()))
        .collect();
    LazyFrame::scan_parquet_files(files.into_iter().collect(), ScanArgsParquet::default()).map_err(
        |e| QueryError::Dataset {
            path: dir.to_path_buf(),
            reason: e.to_string(),
        },
    )
}

/// Runs `sql` over `tables` (each registered under its name) and collects
/// the result.
pub fn run(tables: &[Table], sql: &str) -> Result<DataFrame, QueryError> {
    let mut ctx = SQLContext::new();
    for t in tables {
        if !valid_name(&t.name) {
            return Err(QueryError::TableName(t.name.clone()));
        }
        ctx.register(&t.name, scan(&t.dir)?);
    }
    ctx.execute(sql)
        .and_then(|lf| lf.collect())
        .map_err(|e| QueryError::Sql(e.to_string()))
}

/// The tables a dataset folder is known by: `data` and its record kind
/// (`action_chunks`, `action_codes`, ...).
pub fn default_tables(dir: &Path) -> Result<Vec<Table>, QueryError> {
    let m = shards::Manifest::load(dir)?;
    Ok(vec![
        Table {
            name: "data".into(),
            dir: dir.to_path_buf(),
        },
        Table {
            name: m.kind.to_string(),
            dir: dir.to_path_buf(),
        },
    ])
}

/// One JSON object per row (keys sorted by column name), for scripts.
pub fn json_lines(df: &DataFrame) -> Result<String, QueryError> {
    let mut out = String::new();
    for i in 0..df.height() {
        let mut row = Map::new();
        for c in df.columns() {
            let v = c.get(i).map_err(|e| QueryError::Sql(e.to_string()))?;
            row.insert(c.name().to_string(), json_of(&v));
        }
        out.push_str(&Value::Object(row).to_string());
        out.push('\n');
    }
    Ok(out)
}

fn float(x: f64) -> Value {
    Number::from_f64(x).map_or(Value::Null, Value::Number)
}

fn series_json(s: &Series) -> Value {
    Value::Array(
        (0..s.len())
            .map(|k| s.get(k).map_or(Value::Null, |v| json_of(&v)))
            .collect(),
    )
}

fn json_of(v: &AnyValue) -> Value {
    match v {
        AnyValue::Null => Value::Null,
        AnyValue::Boolean(b) => Value::Bool(*b),
        AnyValue::String(s) => Value::String(s.to_string()),
        AnyValue::StringOwned(s) => Value::String(s.to_string()),
        AnyValue::UInt8(x) => Value::from(*x),
        AnyValue::UInt16(x) => Value::from(*x),
        AnyValue::UInt32(x) => Value::from(*x),
        AnyValue::UInt64(x) => Value::from(*x),
        AnyValue::Int8(x) => Value::from(*x),
        AnyValue::Int16(x) => Value::from(*x),
        AnyValue::Int32(x) => Value::from(*x),
        AnyValue::Int64(x) => Value::from(*x),
        // Widened exactly: the f64 of an f32 prints as the f32's value.
        AnyValue::Float32(x) => float(*x as f64),
        AnyValue::Float64(x) => float(*x),
        AnyValue::List(s) => series_json(s),
        AnyValue::Array(s, _) => series_json(s),
        other => Value::String(other.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_names_are_sql_identifiers() {
        assert!(valid_name("data") && valid_name("action_codes") && valid_name("_x1"));
        assert!(!valid_name("1x") && !valid_name("a-b") && !valid_name(""));
    }
}
