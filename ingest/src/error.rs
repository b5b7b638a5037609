use std::path::PathBuf;

/// Ingest errors. Each names the file and, where one applies, the episode and
/// frame, because on a million-episode dataset "bad value" alone is useless.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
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
    #[error("{path}: {reason}")]
    Meta { path: PathBuf, reason: String },
    #[error("{path}: episode {episode}{}: {reason}", frame.map(|f| format!(", frame {f}")).unwrap_or_default())]
    Episode {
        path: PathBuf,
        episode: i64,
        frame: Option<usize>,
        reason: String,
    },
    /// A record of a multi-record file (TFRecord): the record index within
    /// the file and, where known, the episode it holds.
    #[error("{path}: record {record}{}: {reason}", episode.map(|e| format!(" (episode {e})")).unwrap_or_default())]
    Record {
        path: PathBuf,
        record: u64,
        episode: Option<i64>,
        reason: String,
    },
    #[error("config: {field}: {reason}")]
    Config { field: String, reason: String },
    /// A robot recording (ROS bag, MCAP) that could not be read or decoded.
    #[error(transparent)]
    Recording(#[from] recordings::RosError),
    /// A record file (`stats.json`, a dataset of a known kind) that breaks
    /// its contract.
    #[error(transparent)]
    Records(#[from] records::RecordError),
    #[error(transparent)]
    Shards(#[from] shards::ShardError),
    #[error(transparent)]
    Job(#[from] jobs::JobError),
}

impl IngestError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        IngestError::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn meta(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        IngestError::Meta {
            path: path.into(),
            reason: reason.into(),
        }
    }
    pub(crate) fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        IngestError::Config {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// The unit-failure form recorded in the job folder: file, record, reason
    /// as separate fields so tools can group failures by file.
    pub fn to_failure(&self) -> jobs::UnitFailure {
        match self {
            IngestError::Episode {
                path,
                episode,
                frame,
                reason,
            } => jobs::UnitFailure {
                file: Some(path.display().to_string()),
                record: Some(match frame {
                    Some(f) => format!("episode {episode}, frame {f}"),
                    None => format!("episode {episode}"),
                }),
                reason: reason.clone(),
            },
            IngestError::Record {
                path,
                record,
                episode,
                reason,
            } => jobs::UnitFailure {
                file: Some(path.display().to_string()),
                record: Some(match episode {
                    Some(e) => format!("record {record} (episode {e})"),
                    None => format!("record {record}"),
                }),
                reason: reason.clone(),
            },
            IngestError::Io { path, source } => jobs::UnitFailure {
                file: Some(path.display().to_string()),
                record: None,
                reason: source.to_string(),
            },
            IngestError::Parquet { path, source } => jobs::UnitFailure {
                file: Some(path.display().to_string()),
                record: None,
                reason: format!("parquet: {source}"),
            },
            IngestError::Meta { path, reason } => jobs::UnitFailure {
                file: Some(path.display().to_string()),
                record: None,
                reason: reason.clone(),
            },
            IngestError::Recording(e) => {
                let (path, record, reason) = e.parts();
                jobs::UnitFailure {
                    file: Some(path.display().to_string()),
                    record,
                    reason,
                }
            }
            IngestError::Records(e) => jobs::UnitFailure {
                file: e.path().map(|p| p.display().to_string()),
                record: None,
                reason: match e {
                    records::RecordError::Io { source, .. } => source.to_string(),
                    records::RecordError::Invalid { reason, .. } => reason.clone(),
                    records::RecordError::Column { source, .. } => source.to_string(),
                    other => other.to_string(),
                },
            },
            other => jobs::UnitFailure::new(other.to_string()),
        }
    }
}
