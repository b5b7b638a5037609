//! What an export reads from the chunk dataset: its manifest, the source
//! configs it was made with, the episodes it holds, and the check that the
//! source files are the bytes it was made from.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use arrow_array::{Array, Int64Array, RecordBatch, StringArray};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;
use serde_json::Value;
use shards::{InputFile, Manifest, RecordKind};

use crate::{IngestConfig, IngestError, SourceConfig};

/// The chunk pass's job file: its `config.sources` are the sources as
/// ingest opened them.
pub(crate) const CHUNK_JOB: &str = "_jobs/chunks/job.json";

/// An `action_chunks` dataset opened for export.
pub(crate) struct ChunkDataset {
    pub manifest: Manifest,
    /// Source configs, in the dataset's source order.
    pub sources: Vec<SourceConfig>,
    /// Per source name, the episode indices the chunk shards hold.
    pub episodes: BTreeMap<String, BTreeSet<i64>>,
}

impl ChunkDataset {
    /// Open `dir`; `config` (an ingest TOML) replaces the job file's
    /// source configs.
    pub fn open(dir: &Path, config: Option<&Path>) -> Result<Self, IngestError> {
        let manifest = Manifest::load(dir)?;
        if manifest.kind != RecordKind::ActionChunks {
            return Err(IngestError::meta(
                dir.join(shards::MANIFEST_FILE),
                format!(
                    "kind is {}, an export needs an action_chunks dataset (pipeline ingest)",
                    manifest.kind
                ),
            ));
        }
        let sources = match config {
            Some(p) => IngestConfig::load(p)?.sources,
            None => job_sources(&dir.join(CHUNK_JOB))?,
        };
        let episodes = shard_episodes(dir, &manifest)?;
        for name in episodes.keys() {
            if !sources.iter().any(|s| &s.name == name) {
                return Err(IngestError::config(
                    "sources",
                    format!("the dataset holds source {name:?}, which the config does not name"),
                ));
            }
        }
        Ok(ChunkDataset {
            manifest,
            sources,
            episodes,
        })
    }

    /// The manifest's description of source `name` (`attrs.sources[]`).
    pub fn described(&self, name: &str) -> Value {
        self.manifest
            .attrs
            .get("sources")
            .and_then(Value::as_array)
            .and_then(|a| a.iter().find(|s| s["name"] == name))
            .cloned()
            .unwrap_or(Value::Null)
    }

    /// The unified slot names (`attrs.slot_names`).
    pub fn slot_names(&self) -> Vec<String> {
        self.manifest
            .attrs
            .get("slot_names")
            .and_then(|v| serde_json::from_value(v.clone()).ok())
            .unwrap_or_default()
    }

    /// The provenance entries of source `name`, keyed by path under its root.
    pub fn inputs_of(&self, name: &str) -> BTreeMap<String, &InputFile> {
        let prefix = format!("{name}/");
        self.manifest
            .provenance
            .inputs
            .iter()
            .filter_map(|f| Some((f.path.strip_prefix(&prefix)?.to_string(), f)))
            .collect()
    }
}

fn job_sources(path: &Path) -> Result<Vec<SourceConfig>, IngestError> {
    let job = crate::sources::read_json(path)?;
    serde_json::from_value(job["config"]["sources"].clone()).map_err(|e| {
        IngestError::meta(
            path,
            format!("config.sources: {e} (pass --config with the ingest config)"),
        )
    })
}

/// Distinct (dataset, episode_index) of every shard, read from those two
/// columns only.
fn shard_episodes(
    dir: &Path,
    m: &Manifest,
) -> Result<BTreeMap<String, BTreeSet<i64>>, IngestError> {
    let mut out: BTreeMap<String, BTreeSet<i64>> = BTreeMap::new();
    for s in &m.shards {
        let path = dir.join(&s.file);
        let pq = |e| IngestError::Parquet {
            path: path.clone(),
            source: e,
        };
        let file = std::fs::File::open(&path).map_err(|e| IngestError::io(&path, e))?;
        let b = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq)?;
        let mask = ProjectionMask::columns(b.parquet_schema(), ["dataset", "episode_index"]);
        for batch in b.with_projection(mask).build().map_err(pq)? {
            let batch = batch.map_err(|e| IngestError::meta(&path, e.to_string()))?;
            add_episodes(&batch, &path, &mut out)?;
        }
    }
    Ok(out)
}

fn add_episodes(
    batch: &RecordBatch,
    path: &Path,
    out: &mut BTreeMap<String, BTreeSet<i64>>,
) -> Result<(), IngestError> {
    let col = |name: &str| {
        batch
            .column_by_name(name)
            .ok_or_else(|| IngestError::meta(path, format!("no column {name}")))
    };
    let names = col("dataset")?.as_any().downcast_ref::<StringArray>();
    let eps = col("episode_index")?.as_any().downcast_ref::<Int64Array>();
    let (Some(names), Some(eps)) = (names, eps) else {
        return Err(IngestError::meta(
            path,
            "dataset / episode_index are not utf8 / int64",
        ));
    };
    for i in 0..batch.num_rows() {
        if names.is_valid(i) {
            let set = out.entry(names.value(i).to_string()).or_default();
            set.insert(eps.value(i));
        }
    }
    Ok(())
}

/// Every provenance input of a source, checked on disk against its size
/// and xxh3: the export reads the bytes the dataset was made from.
pub(crate) fn verify_inputs(
    root: &Path,
    inputs: &BTreeMap<String, &InputFile>,
) -> Result<(), IngestError> {
    for (rel, f) in inputs {
        check_file(&root.join(rel), f)?;
    }
    Ok(())
}

/// One file against its provenance entry; the error names the file and
/// both sizes and checksums.
pub(crate) fn check_file(path: &Path, want: &InputFile) -> Result<(), IngestError> {
    let (bytes, xxh3) = match shards::fsio::file_xxh3(path) {
        Ok(v) => v,
        Err(e) => {
            return Err(IngestError::meta(
                path,
                format!(
                    "the dataset was made from this file ({} bytes, xxh3 {}) but it cannot be read now: {e}",
                    want.bytes, want.xxh3
                ),
            ))
        }
    };
    if bytes != want.bytes || xxh3 != want.xxh3 {
        return Err(IngestError::meta(
            path,
            format!(
                "changed since the dataset was made: expected {} bytes, xxh3 {}; found {bytes} bytes, xxh3 {xxh3}",
                want.bytes, want.xxh3
            ),
        ));
    }
    Ok(())
}
