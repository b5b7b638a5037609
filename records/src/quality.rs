//! `quality.json`: what each ingested episode looked like in raw units
//! (FORMAT.md, `vla-episode-quality`), written beside `stats.json` when the
//! ingest config asks for it (`[quality]`, or a `[filter]` rule that needs
//! the data).
//!
//! It is a file of its own, not manifest attrs, because it has one entry
//! per episode: a million-episode dataset keeps a small manifest. The
//! manifest points to it (`attrs.quality`, with its xxh3) as it points to
//! the statistics, so a reader knows the file belongs to these chunks.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::RecordError;

/// The file name beside a dataset's shards.
pub const QUALITY_FILE: &str = "quality.json";
/// `format` of the file.
pub const QUALITY_FORMAT: &str = "vla-episode-quality";
pub const QUALITY_VERSION: u32 = 1;

/// One episode, as read from its source (raw units).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeQuality {
    pub source: String,
    pub episode: i64,
    /// Its data file, relative to the source root or as the source names it.
    pub file: String,
    pub frames: u64,
    /// Last timestamp minus the first (seconds).
    pub duration_s: f64,
    /// Share of the steps (consecutive frame pairs) where no action
    /// dimension moves by more than `idle_tolerance`.
    pub idle_fraction: f64,
    /// Steps longer than `gap_factor` control periods.
    pub gaps: u64,
    /// The longest step (seconds).
    pub max_step_s: f64,
    /// Largest |a[t+1] - 2 a[t] + a[t-1]| of any action dimension, over that
    /// dimension's range in the episode (dimensions that do not move are
    /// left out): about 2 for a one-frame spike across the whole range.
    pub spike: f64,
    /// The first NaN or Inf (`"action dimension 4 is NaN at frame 10"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub non_finite: Option<String>,
    /// xxh3-64 (hex) of the episode's values: action dim and state dim as
    /// u64, then every action value, then every state value, as f32 bits,
    /// little-endian. Equal for episodes with equal data whatever their
    /// timestamps.
    pub content_xxh3: String,
    /// Why `[filter]` dropped it, when it did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dropped: Option<String>,
}

/// The whole file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityFile {
    pub format: String,
    pub version: u32,
    /// The step change (raw action units) at or below which a step is idle.
    pub idle_tolerance: f64,
    /// A step longer than this many control periods is a gap.
    pub gap_factor: f64,
    /// In the order ingest planned them: source order, then episode order.
    pub episodes: Vec<EpisodeQuality>,
}

impl QualityFile {
    pub fn new(idle_tolerance: f64, gap_factor: f64, episodes: Vec<EpisodeQuality>) -> Self {
        QualityFile {
            format: QUALITY_FORMAT.into(),
            version: QUALITY_VERSION,
            idle_tolerance,
            gap_factor,
            episodes,
        }
    }

    /// Reads and checks format and version.
    pub fn load(path: &Path) -> Result<Self, RecordError> {
        let bytes = std::fs::read(path).map_err(|e| RecordError::io(path, e))?;
        let f: QualityFile = serde_json::from_slice(&bytes)
            .map_err(|e| RecordError::invalid(path, format!("not a quality file: {e}")))?;
        if f.format != QUALITY_FORMAT || f.version != QUALITY_VERSION {
            return Err(RecordError::invalid(
                path,
                format!(
                    "format {:?} version {}, expected {QUALITY_FORMAT:?} version {QUALITY_VERSION}",
                    f.format, f.version
                ),
            ));
        }
        Ok(f)
    }
}
