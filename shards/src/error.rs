use std::path::PathBuf;

/// Everything that can go wrong with a shard dataset. Each variant names the
/// file involved so a user can find the broken piece among thousands.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: parquet: {source}")]
    Parquet {
        path: PathBuf,
        #[source]
        source: parquet::errors::ParquetError,
    },
    #[error("{path}: arrow: {source}")]
    Arrow {
        path: PathBuf,
        #[source]
        source: arrow_schema::ArrowError,
    },
    #[error("{path}: invalid manifest: {reason}")]
    Manifest { path: PathBuf, reason: String },
    #[error("{path}: checksum mismatch: manifest says xxh3 {expected}, file has {actual}")]
    Checksum {
        path: PathBuf,
        expected: String,
        actual: String,
    },
    #[error("{path}: size mismatch: manifest says {expected} bytes, file has {actual}")]
    Size {
        path: PathBuf,
        expected: u64,
        actual: u64,
    },
    #[error("{path}: schema mismatch: {reason}")]
    Schema { path: PathBuf, reason: String },
    #[error("row {row} out of range: dataset has {total} rows")]
    RowOutOfRange { row: u64, total: u64 },
    #[error("{0}")]
    Invalid(String),
}

impl ShardError {
    /// The file the error is about, when it names one, and the reason
    /// without it: the parts a unit failure reports separately.
    pub fn parts(&self) -> (Option<&std::path::Path>, String) {
        match self {
            ShardError::Io { path, source } => (Some(path), source.to_string()),
            ShardError::Parquet { path, source } => (Some(path), format!("parquet: {source}")),
            ShardError::Arrow { path, source } => (Some(path), format!("arrow: {source}")),
            ShardError::Manifest { path, reason } => {
                (Some(path), format!("invalid manifest: {reason}"))
            }
            ShardError::Checksum {
                path,
                expected,
                actual,
            } => (
                Some(path),
                format!("checksum mismatch: manifest says xxh3 {expected}, file has {actual}"),
            ),
            ShardError::Size {
                path,
                expected,
                actual,
            } => (
                Some(path),
                format!("size mismatch: manifest says {expected} bytes, file has {actual}"),
            ),
            ShardError::Schema { path, reason } => {
                (Some(path), format!("schema mismatch: {reason}"))
            }
            other => (None, other.to_string()),
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ShardError::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn parquet(path: impl Into<PathBuf>, source: parquet::errors::ParquetError) -> Self {
        ShardError::Parquet {
            path: path.into(),
            source,
        }
    }
}
