//! Resumable batch jobs made of work units.
//!
//! Every stage of the pipeline is a job: a deterministic plan of units, each
//! unit an independent piece of work (a group of episodes, a range of chunks)
//! whose outputs are published atomically and then sealed by a completion
//! marker. The marker is the unit's commit point: a crash before it means the
//! unit is redone from scratch, a crash after it means the unit is never redone.
//! A final commit step folds the unit outputs in unit-id order into the
//! dataset, so the bytes produced do not depend on worker count, scheduling or
//! how many times the job was interrupted.
//!
//! Where the units run is an [`Executor`]'s business: the local executor is a
//! bounded rayon pool; a cluster executor submits the same units elsewhere
//! and the same markers tell what is done.

mod diff;
mod executor;
mod progress;
mod runner;
mod shard_job;
pub mod slurm;
mod state;
pub mod worker;

pub use diff::config_diff;
pub use executor::{Dispatch, Executor, JobContext, LocalExecutor, Role};
pub use runner::{run, RunOptions};
pub use shard_job::{
    clear_shard_dataset, manifest_of_units, shard_unit_output, unit_prefix, unit_shard_writer,
};
pub use slurm::{SlurmExecutor, SlurmOptions};
pub use state::{status, stored_config, ErrorRecord, JobReport, JobStatus, UnitRecord, JOB_FILE};
pub use worker::{ExternalExecutor, WorkerCommand, WorkerExecutor, WorkerPlan};

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// One planned unit of work. `payload` is the job's own description of the
/// unit (which episodes, which rows); the runner treats it as opaque.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UnitSpec {
    pub id: u32,
    /// Human-readable name used in logs and errors ("g1 episodes 0-9").
    pub label: String,
    /// Relative size, for progress and for balancing.
    pub weight: u64,
    pub payload: serde_json::Value,
}

/// A file a unit published, relative to the job's output root.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct OutputFile {
    pub path: String,
    pub bytes: u64,
    pub xxh3: String,
}

/// What a finished unit reports. `data` carries job-specific results that the
/// commit step needs (partial statistics, per-episode counts, ...).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct UnitOutput {
    pub files: Vec<OutputFile>,
    /// Output rows (chunks, codes, samples).
    pub rows: u64,
    /// Input items consumed (frames, messages), for throughput.
    pub items: u64,
    pub data: serde_json::Value,
}

/// Why a unit failed: which file, which record inside it, and what was wrong.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UnitFailure {
    pub file: Option<String>,
    pub record: Option<String>,
    pub reason: String,
}

impl std::fmt::Display for UnitFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if let Some(file) = &self.file {
            write!(f, "{file}: ")?;
        }
        if let Some(rec) = &self.record {
            write!(f, "{rec}: ")?;
        }
        f.write_str(&self.reason)
    }
}

impl UnitFailure {
    pub fn new(reason: impl Into<String>) -> Self {
        UnitFailure {
            file: None,
            record: None,
            reason: reason.into(),
        }
    }

    /// A payload that does not deserialize as the job's own unit type (a job
    /// folder written by another build, or edited by hand).
    pub fn bad_payload(e: impl std::fmt::Display) -> Self {
        UnitFailure::new(format!("bad unit payload: {e}"))
    }
}

/// A shard error as a unit failure: the file it names, and the reason.
impl From<shards::ShardError> for UnitFailure {
    fn from(e: shards::ShardError) -> Self {
        let (file, reason) = e.parts();
        UnitFailure {
            file: file.map(|p| p.display().to_string()),
            record: None,
            reason,
        }
    }
}

impl UnitSpec {
    /// The payload as the job's unit type (`plan` wrote it from one).
    pub fn payload_as<T: serde::de::DeserializeOwned>(&self) -> Result<T, UnitFailure> {
        serde_json::from_value(self.payload.clone()).map_err(UnitFailure::bad_payload)
    }
}

/// Errors of the job machinery itself (not of a unit).
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Store(#[from] shards::ShardError),
    #[error("{path}: {reason}")]
    State { path: PathBuf, reason: String },
    #[error("the job in {dir} was created with a different configuration; rerun with --force to discard its progress and outputs. Changed: {changes}")]
    ConfigChanged { dir: PathBuf, changes: String },
    #[error("the inputs of the job in {dir} changed since it was planned ({reason}); rerun with --force to start over")]
    PlanChanged { dir: PathBuf, reason: String },
    #[error("planning failed: {0}")]
    Plan(String),
    #[error("commit failed: {0}")]
    Commit(String),
    #[error("executor: {0}")]
    Executor(String),
}

impl JobError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        JobError::Io {
            path: path.into(),
            source,
        }
    }
}

/// Handed to a running unit so it can report progress.
pub struct UnitContext<'a> {
    pub(crate) progress: &'a progress::Progress,
}

impl UnitContext<'_> {
    /// Count input items (frames, messages) as they are consumed.
    pub fn add_items(&self, n: u64) {
        self.progress.add_items(n);
    }
}

/// A batch job. Implementations must be deterministic: the same config and
/// inputs plan the same units, and a unit's outputs depend only on the unit.
pub trait Job: Sync {
    /// Short name, e.g. `ingest.chunks`.
    fn kind(&self) -> &str;
    /// The full configuration that determines the outputs. Hashed to detect
    /// changes between runs and diffed to explain them.
    fn config(&self) -> serde_json::Value;
    /// Directory that `OutputFile::path` values are relative to.
    fn output_root(&self) -> PathBuf;
    fn plan(&self) -> Result<Vec<UnitSpec>, JobError>;
    fn run_unit(&self, unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutput, UnitFailure>;
    /// Fold finished units (sorted by id) into the final output. `failed`
    /// lists units that failed within the tolerated budget.
    fn commit(&self, done: &[UnitRecord], failed: &[ErrorRecord]) -> Result<(), JobError>;
    /// Remove every output of earlier runs (used by `--force`).
    fn clear_outputs(&self) -> Result<(), JobError> {
        Ok(())
    }
}

/// The `failed_units` manifest attribute every committing job writes: one
/// `{unit, label, error}` per unit that failed within the failure budget.
pub fn failed_units_attr(failed: &[ErrorRecord]) -> serde_json::Value {
    serde_json::Value::Array(
        failed
            .iter()
            .map(|f| serde_json::json!({"unit": f.unit, "label": f.label, "error": f.error.to_string()}))
            .collect(),
    )
}

/// Provenance of a dataset committed by a job with this config.
pub fn provenance(
    config: &serde_json::Value,
    inputs: Vec<shards::InputFile>,
) -> shards::Provenance {
    shards::Provenance {
        tool: format!("pipeline {}", env!("CARGO_PKG_VERSION")),
        config_hash: config_hash(config),
        inputs,
    }
}

/// Remove a file a job may or may not have written; absence is success.
pub fn remove_if_exists(p: &Path) -> Result<(), JobError> {
    match std::fs::remove_file(p) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(JobError::io(p, e)),
        _ => Ok(()),
    }
}

/// xxh3 of the canonical JSON of a config.
pub fn config_hash(config: &serde_json::Value) -> String {
    shards::xxh3_hex(&serde_json::to_vec(config).expect("config serializes"))
}
