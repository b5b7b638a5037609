//! The `Source` trait: what every dataset reader provides.
//!
//! A source lists its episodes cheaply (from metadata, without reading data)
//! so a job can plan units up front, then reads any subset of them on demand.
//! Episodes come out already validated and in raw units; normalization and
//! chunking are shared code, so every format gets identical semantics.

pub mod agibot;
pub mod aloha;
pub mod bag;
pub mod lerobot;
pub mod probe;
pub mod rlds;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;
use shards::InputFile;

use crate::IngestError;

/// An episode as listed by a source, before its data is read.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeRef {
    pub index: i64,
    /// Frame count from metadata (used for planning; checked on read).
    pub frames: u64,
    /// The file holding its data, relative to the source root.
    pub file: String,
}

/// A camera stream an episode's frames can be looked up in.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoStream {
    pub camera: String,
    /// Relative to the source root.
    pub path: String,
    /// Time of the episode's first frame within the video file (seconds).
    pub time_offset: f64,
    pub fps: f64,
    /// Frames recorded at their own times (a recording's camera topic), in
    /// time order. Empty: a video at a constant `fps` from `time_offset`.
    pub recorded: Vec<RecordedFrame>,
}

/// One camera message of a recording: when it applies and how to find it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordedFrame {
    /// On the episode's clock (seconds from its first step).
    pub time: f64,
    /// Index of the message on its topic.
    pub index: i64,
    /// Its log time (seconds since the Unix epoch), the key to seek by.
    pub log_time: f64,
}

impl VideoStream {
    /// The frame shown at episode time `t`: in a video, the frame at that
    /// time; of recorded frames, the latest at or before `t` (the first one
    /// for steps before any arrived), since that is what a policy running
    /// then would have seen.
    pub fn frame_at(&self, t: f64) -> records::chunks::VideoFrame<'_> {
        let (frame_index, timestamp) = match self.recorded.as_slice() {
            [] => {
                let t = self.time_offset + t;
                ((t * self.fps).round() as i64, t)
            }
            frames => {
                let after = frames.partition_point(|f| f.time <= t + 1e-9);
                let f = frames[after.saturating_sub(1)];
                (f.index, f.log_time)
            }
        };
        records::chunks::VideoFrame {
            camera: &self.camera,
            path: &self.path,
            frame_index,
            timestamp,
        }
    }
}

/// A total a dataset's metadata declares (`meta/info.json`'s
/// `total_frames`) and what its own listing counts.
#[derive(Debug, Clone, PartialEq)]
pub struct DeclaredCount {
    /// Relative to the source root.
    pub file: String,
    pub key: String,
    pub declared: u64,
    pub counted: u64,
    /// Where `counted` comes from (`the episode metadata`).
    pub counted_from: String,
}

/// A language-annotated sub-task span (inclusive start, exclusive end frame).
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    pub start_frame: usize,
    pub end_frame: usize,
    pub text: String,
    pub skill: Option<String>,
}

/// The episodes a source reads out of the ones it has (`all`, keyed by
/// episode index): the config's `episodes` (sorted and deduplicated; an
/// index the source does not have is a config error that names it), then
/// the first `max_episodes`. Every format selects with this one rule.
pub(crate) fn select_episodes<T: Clone>(
    cfg: &crate::SourceConfig,
    all: &BTreeMap<i64, T>,
    root: &Path,
) -> Result<Vec<(i64, T)>, IngestError> {
    let mut out = match &cfg.episodes {
        Some(list) => {
            let mut l = list.clone();
            l.sort_unstable();
            l.dedup();
            let mut v = Vec::with_capacity(l.len());
            for e in l {
                let t = all.get(&e).ok_or_else(|| {
                    IngestError::config(
                        format!("sources.{}.episodes", cfg.name),
                        format!(
                            "episode {e} is not in {} ({} episodes)",
                            root.display(),
                            all.len()
                        ),
                    )
                })?;
                v.push((e, t.clone()));
            }
            v
        }
        None => all.iter().map(|(k, v)| (*k, v.clone())).collect(),
    };
    if let Some(max) = cfg.max_episodes {
        out.truncate(max);
    }
    Ok(out)
}

/// The data side of a slot-width check: how many values per frame a feature
/// has, how an error names it, and its per-dimension names where known.
pub(crate) struct DataWidth<'a> {
    pub dim: usize,
    /// The feature as the error names it (a key, or a quoted column).
    pub what: String,
    /// Appended after the count, e.g. ` (meta/info.json)`; may be empty.
    pub place: String,
    pub names: &'a [String],
}

/// The one check that a source's slot map (`sources.NAME.slots.action` or
/// `.state`) has exactly as many entries as the data has values per frame,
/// run by every source that knows its widths at open. The error names the
/// config field and the input dimensions left without a slot.
/// A metadata JSON file (`info.json`, `task_info/*.json`, calibration,
/// RLDS `features.json`): unreadable and malformed name the file.
pub(crate) fn read_json(path: &Path) -> Result<serde_json::Value, IngestError> {
    let text = std::fs::read(path).map_err(|e| IngestError::io(path, e))?;
    serde_json::from_slice(&text)
        .map_err(|e| IngestError::meta(path, format!("malformed JSON: {e}")))
}

pub(crate) fn check_slot_width(
    cfg: &crate::SourceConfig,
    part: &str,
    map: &[String],
    data: &DataWidth,
) -> Result<(), IngestError> {
    let field = format!("sources.{}.slots.{part}", cfg.name);
    let n = records::slots::resolve(map)
        .map_err(|r| IngestError::config(&field, r))?
        .len();
    if n == data.dim {
        return Ok(());
    }
    Err(IngestError::config(
        field,
        format!(
            "maps {n} dimensions but {} has {}{}{}",
            data.what,
            data.dim,
            data.place,
            records::slots::unmapped_dims(n, data.dim, data.names)
        ),
    ))
}

/// Facts about how episodes were read that the manifest records, as
/// category -> key -> count (`held_rows` -> `action/joint/position` -> 65).
/// A source fills them per episode; the chunk pass sums them per source
/// over the committed units, so they describe exactly the data written.
pub type ReadCounts = BTreeMap<String, BTreeMap<String, u64>>;

/// Add `n` to `counts[category][key]`.
pub fn add_count(counts: &mut ReadCounts, category: &str, key: &str, n: u64) {
    *counts
        .entry(category.to_string())
        .or_default()
        .entry(key.to_string())
        .or_insert(0) += n;
}

/// Sum `b` into `a`.
pub fn merge_counts(a: &mut ReadCounts, b: &ReadCounts) {
    for (cat, m) in b {
        for (k, n) in m {
            add_count(a, cat, k, *n);
        }
    }
}

/// One validated episode in raw units.
#[derive(Debug, Clone)]
pub struct Episode {
    pub index: i64,
    /// The data file, for error messages.
    pub file: PathBuf,
    /// Seconds, strictly increasing.
    pub timestamps: Vec<f64>,
    /// Row-major frames x action_dim.
    pub action: Vec<f32>,
    pub action_dim: usize,
    /// Row-major frames x state_dim (state_dim may be 0).
    pub state: Vec<f32>,
    pub state_dim: usize,
    /// Distinct instruction texts and, per frame, which one applies.
    pub instructions: Vec<String>,
    pub frame_instruction: Vec<u32>,
    pub segments: Vec<Segment>,
    pub videos: Vec<VideoStream>,
    /// What reading it involved, for the manifest (empty for most sources).
    pub counts: ReadCounts,
    /// Per recorded topic, its message timing before resampling (a
    /// recording's first segment carries its recording's; empty for
    /// sources read at their own frame rate). For `pipeline validate`;
    /// not kept between the ingest passes.
    pub timing: Vec<StreamTiming>,
}

/// How one recorded topic's messages arrived.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StreamTiming {
    pub topic: String,
    pub messages: u64,
    /// Messages earlier than the one before them (sorted before use).
    pub out_of_order: u64,
    /// Messages at the time of the one before them (the later kept).
    pub repeated: u64,
    /// Median and longest step between the sorted messages (seconds).
    pub median_step_s: f64,
    pub max_step_s: f64,
    /// Steps longer than 1.5 median steps.
    pub gaps: u64,
}

impl StreamTiming {
    /// The timing of sorted message `times` (seconds) of `topic`.
    pub fn of(topic: &str, times: &[f64], out_of_order: u64, repeated: u64) -> Self {
        let mut steps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        let max_step_s = steps.iter().copied().fold(0.0, f64::max);
        steps.sort_by(f64::total_cmp);
        let median_step_s = steps.get(steps.len() / 2).copied().unwrap_or(0.0);
        StreamTiming {
            topic: topic.to_string(),
            messages: times.len() as u64,
            out_of_order,
            repeated,
            median_step_s,
            max_step_s,
            gaps: steps.iter().filter(|&&s| s > 1.5 * median_step_s).count() as u64,
        }
    }
}

impl Episode {
    pub fn frames(&self) -> usize {
        self.timestamps.len()
    }

    /// Check the invariants every consumer relies on; the error names the
    /// episode, frame and reason.
    pub fn validate(&self) -> Result<(), IngestError> {
        let bad = |frame: Option<usize>, reason: String| IngestError::Episode {
            path: self.file.clone(),
            episode: self.index,
            frame,
            reason,
        };
        let n = self.frames();
        if n == 0 {
            return Err(bad(None, "episode is empty (0 frames)".into()));
        }
        if self.action.len() != n * self.action_dim {
            return Err(bad(
                None,
                format!(
                    "action has {} values for {n} frames of {} dims",
                    self.action.len(),
                    self.action_dim
                ),
            ));
        }
        if self.state.len() != n * self.state_dim {
            return Err(bad(
                None,
                format!(
                    "state has {} values for {n} frames of {} dims",
                    self.state.len(),
                    self.state_dim
                ),
            ));
        }
        for (i, t) in self.timestamps.iter().enumerate() {
            if !t.is_finite() {
                return Err(bad(Some(i), format!("timestamp is {t}")));
            }
            if i > 0 && *t <= self.timestamps[i - 1] {
                return Err(bad(
                    Some(i),
                    format!(
                        "timestamps are not strictly increasing ({} then {t})",
                        self.timestamps[i - 1]
                    ),
                ));
            }
        }
        if !NON_FINITE_ALLOWED.get() {
            if let Some((frame, reason)) = self.first_non_finite() {
                return Err(bad(Some(frame), reason));
            }
        }
        if self.frame_instruction.len() != n
            || self
                .frame_instruction
                .iter()
                .any(|&i| i as usize >= self.instructions.len())
        {
            return Err(bad(
                None,
                "per-frame instruction table is inconsistent".into(),
            ));
        }
        Ok(())
    }
}

thread_local! {
    static NON_FINITE_ALLOWED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with [`Episode::validate`] letting NaN and Inf values through
/// on this thread, so the quality pass can measure (and `[filter]` drop)
/// an episode that every other read rejects. Every other check still
/// applies; outside `f`, and on other threads, values must be finite.
pub(crate) fn allowing_non_finite<T>(f: impl FnOnce() -> T) -> T {
    struct Reset(bool);
    impl Drop for Reset {
        fn drop(&mut self) {
            NON_FINITE_ALLOWED.set(self.0);
        }
    }
    let _reset = Reset(NON_FINITE_ALLOWED.replace(true));
    f()
}

impl Episode {
    /// The first NaN or Inf of the action, then of the state: its frame and
    /// `"<field> dimension <d> is <value>"`.
    pub fn first_non_finite(&self) -> Option<(usize, String)> {
        [
            ("action", &self.action, self.action_dim),
            ("state", &self.state, self.state_dim),
        ]
        .into_iter()
        .find_map(|(what, data, dim)| {
            let pos = data.iter().position(|v| !v.is_finite())?;
            Some((
                pos / dim,
                format!("{what} dimension {} is {}", pos % dim, data[pos]),
            ))
        })
    }
}

/// A dataset reader.
/// What every source knows about itself once opened: its config entry, the
/// control rate and the widths of its action and state vectors.
#[derive(Clone, Copy)]
pub struct SourceInfo<'a> {
    pub cfg: &'a crate::SourceConfig,
    pub fps: f64,
    pub action_dim: usize,
    pub state_dim: usize,
}

impl SourceInfo<'_> {
    /// The manifest's description of a source: the keys every source writes
    /// (`name`, `type`, `embodiment`, `fps`, `action_slots`, `state_slots`,
    /// and `episodes` / `frames` for a source that lists its episodes at
    /// open), then the source's own entries (`specific`, an object).
    pub fn describe(
        &self,
        kind: &str,
        listed: Option<&[EpisodeRef]>,
        specific: serde_json::Value,
    ) -> serde_json::Value {
        let cfg = self.cfg;
        let mut d = serde_json::json!({
            "name": cfg.name,
            "type": kind,
            "embodiment": cfg.embodiment,
            "fps": self.fps,
            "action_slots": cfg.slots.action,
            "state_slots": cfg.slots.state.as_ref().unwrap_or(&cfg.slots.action),
        });
        if let Some(refs) = listed {
            d["episodes"] = serde_json::json!(refs.len());
            d["frames"] = serde_json::json!(refs.iter().map(|r| r.frames).sum::<u64>());
        }
        if let (Some(d), serde_json::Value::Object(extra)) = (d.as_object_mut(), specific) {
            d.extend(extra);
        }
        d
    }
}

pub trait Source: Send + Sync {
    /// The facts every source has; the getters below read them.
    fn info(&self) -> SourceInfo<'_>;
    fn name(&self) -> &str {
        &self.info().cfg.name
    }
    fn embodiment(&self) -> &str {
        &self.info().cfg.embodiment
    }
    /// Control rate of the episodes (frames per second).
    fn fps(&self) -> f64 {
        self.info().fps
    }
    fn action_dim(&self) -> usize {
        self.info().action_dim
    }
    fn state_dim(&self) -> usize {
        self.info().state_dim
    }
    /// Format facts recorded in the dataset manifest (version, root, names).
    fn describe(&self) -> serde_json::Value;
    /// Totals the metadata declares beside what it lists, for
    /// `pipeline validate` (none for formats without such totals).
    fn declared_counts(&self) -> Vec<DeclaredCount> {
        Vec::new()
    }
    /// Each selected episode's data file (relative to the source root) and
    /// its columns as `(name, type)`, read from the file's own schema, for
    /// `pipeline validate`'s drift check (none for formats whose episodes
    /// share one declared schema).
    fn file_schemas(&self) -> Vec<(String, Vec<(String, String)>)> {
        Vec::new()
    }
    /// Metadata files the source was opened from, for provenance.
    fn meta_inputs(&self) -> Result<Vec<InputFile>, IngestError>;
    /// Every selected episode, sorted by index.
    fn episodes(&self) -> &[EpisodeRef];
    /// Whether its episodes are a small fraction of the bytes they are read
    /// from (a recording's mapped topics beside its camera messages), so
    /// ingest keeps them between passes instead of reading the files again
    /// (`stages::episode_cache`).
    fn keep_between_passes(&self) -> bool {
        false
    }
    /// Read these episodes (a subset of `episodes()`), calling `sink` for each
    /// in the given order, and record each data file read in `inputs`.
    fn read(
        &self,
        episodes: &[EpisodeRef],
        inputs: &mut Vec<InputFile>,
        sink: &mut dyn FnMut(Episode) -> Result<(), IngestError>,
    ) -> Result<(), IngestError>;
}

/// Size and xxh3 of a source's metadata files for provenance, each named
/// `<source name>/<path under the source root>` (hashed streaming).
pub(crate) fn meta_inputs_of(
    name: &str,
    root: &std::path::Path,
    files: &[PathBuf],
) -> Result<Vec<InputFile>, IngestError> {
    files
        .iter()
        .map(|p| {
            let (bytes, xxh3) = shards::fsio::file_xxh3(p)?;
            let rel = p.strip_prefix(root).unwrap_or(p);
            Ok(InputFile {
                path: format!("{name}/{}", rel.display()),
                bytes,
                xxh3,
            })
        })
        .collect()
}

/// Open the source a config entry describes.
pub fn open_source(cfg: &crate::SourceConfig) -> Result<Box<dyn Source>, IngestError> {
    match cfg.kind {
        crate::SourceKind::Lerobot => Ok(Box::new(crate::sources::lerobot::LeRobot::open(cfg)?)),
        crate::SourceKind::Rlds => Ok(Box::new(crate::sources::rlds::Rlds::open(cfg)?)),
        crate::SourceKind::Agibot => Ok(Box::new(crate::sources::agibot::Agibot::open(cfg)?)),
        crate::SourceKind::Aloha => Ok(Box::new(crate::sources::aloha::Aloha::open(cfg)?)),
        crate::SourceKind::Bag => Ok(Box::new(crate::sources::bag::BagSource::open(cfg)?)),
    }
}
