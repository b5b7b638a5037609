use std::path::PathBuf;

/// Mixer errors. Each names the config field, dataset or cursor involved so
/// the fix is obvious without reading code.
#[derive(Debug, thiserror::Error)]
pub enum MixError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    ConfigFile { path: PathBuf, reason: String },
    #[error("config: {field}: {reason}")]
    Config { field: String, reason: String },
    #[error("source `{source_id}` ({path}): {reason}")]
    Source {
        source_id: String,
        path: PathBuf,
        reason: String,
    },
    #[error("source `{source_id}` ({path}): row {row}: {reason}")]
    Record {
        source_id: String,
        path: PathBuf,
        row: u64,
        reason: String,
    },
    #[error("cursor {path}: {reason}")]
    Cursor { path: String, reason: String },
    #[error(transparent)]
    Shards(#[from] shards::ShardError),
    #[error(transparent)]
    Job(#[from] jobs::JobError),
    #[error("{0}")]
    Invalid(String),
}

impl MixError {
    pub(crate) fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        MixError::Config {
            field: field.into(),
            reason: reason.into(),
        }
    }
}
