//! The ingest configuration (TOML). Every field is documented in
//! `configs/ingest.example.toml`; validation names the field and says what
//! is wanted, because the person reading the error is not reading the code.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use shards::ShardLimits;

use records::slots;

use crate::IngestError;

pub use crate::sources::agibot::options::{AgibotOptions, KeySlots, QuatOrder};
pub use crate::sources::aloha::options::{ActionSource, AlohaOptions, AlohaVariant};
pub use crate::sources::bag::options::{BagOptions, Clock, TopicMap};
pub use crate::sources::lerobot::MissingVideos;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IngestConfig {
    /// Output dataset directory (the CLI's `--out` overrides it).
    #[serde(default)]
    pub out: Option<PathBuf>,
    /// Normalize with the statistics in this `stats.json` instead of
    /// computing them from the sources.
    #[serde(default)]
    pub stats_from: Option<PathBuf>,
    pub sources: Vec<SourceConfig>,
    #[serde(default)]
    pub chunk: ChunkConfig,
    #[serde(default)]
    pub units: UnitConfig,
    #[serde(default)]
    pub shards: ShardLimits,
    /// Episodes left out before the statistics (each listed, with its
    /// reason, in the dataset's `attrs.dropped_episodes`).
    #[serde(default, skip_serializing_if = "FilterConfig::is_empty")]
    pub filter: FilterConfig,
    /// `[quality]`: write the per-episode quality record (`quality.json`),
    /// measured as here. A `[filter]` rule that needs the data writes it
    /// too, with these settings or their defaults.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quality: Option<QualityConfig>,
}

impl IngestConfig {
    /// The quality measurement to run before the statistics, if the
    /// config asks for the record or filters on it.
    pub fn quality_pass(&self) -> Option<QualityConfig> {
        match &self.quality {
            Some(q) => Some(q.clone()),
            None if self.filter.needs_data() => Some(QualityConfig::default()),
            None => None,
        }
    }
}

/// How episodes are measured for `quality.json` (raw units).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QualityConfig {
    /// A step is idle when no action dimension changes by more than this
    /// (raw action units per step).
    #[serde(default = "default_idle_tolerance")]
    pub idle_tolerance: f64,
    /// A step longer than this many control periods is a gap.
    #[serde(default = "default_gap_factor")]
    pub gap_factor: f64,
}

fn default_idle_tolerance() -> f64 {
    1e-3
}
fn default_gap_factor() -> f64 {
    1.5
}

impl Default for QualityConfig {
    fn default() -> Self {
        QualityConfig {
            idle_tolerance: default_idle_tolerance(),
            gap_factor: default_gap_factor(),
        }
    }
}

impl QualityConfig {
    fn validate(&self) -> Result<(), IngestError> {
        if !(self.idle_tolerance >= 0.0 && self.idle_tolerance.is_finite()) {
            return Err(config_err(
                "quality.idle_tolerance",
                format!("must be a finite number >= 0, got {}", self.idle_tolerance),
            ));
        }
        if !(self.gap_factor > 1.0 && self.gap_factor.is_finite()) {
            return Err(config_err(
                "quality.gap_factor",
                format!(
                    "must be a finite number > 1 (periods), got {}",
                    self.gap_factor
                ),
            ));
        }
        Ok(())
    }
}

/// `[filter]`: episodes left out before the statistics. `min_frames` and
/// `exclude` are decided from the metadata, so such an episode is never
/// read; the other rules from the episode's data, measured by the quality
/// pass (`quality.json`) that runs before the statistics. Either way a
/// dropped episode enters neither the chunks nor `stats.json`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilterConfig {
    /// Episodes with fewer frames are dropped (`too short`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_frames: Option<u64>,
    /// `"<source name>/<episode index>"` entries to drop (`excluded`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub exclude: Vec<String>,
    /// Episodes idle in a larger share of their steps are dropped.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_idle_fraction: Option<f64>,
    /// Drop episodes holding a NaN or Inf (without it they fail their unit).
    #[serde(default, skip_serializing_if = "is_false")]
    pub drop_non_finite: bool,
    /// Drop episodes with a step longer than `quality.gap_factor` periods.
    #[serde(default, skip_serializing_if = "is_false")]
    pub drop_gaps: bool,
    /// Drop an episode whose values equal an earlier one's (by
    /// `content_xxh3`; the first in plan order is kept).
    #[serde(default, skip_serializing_if = "is_false")]
    pub drop_duplicates: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

impl FilterConfig {
    pub fn is_empty(&self) -> bool {
        self.min_frames.is_none() && self.exclude.is_empty() && !self.needs_data()
    }

    /// Whether a rule needs the episodes read (the quality pass).
    pub fn needs_data(&self) -> bool {
        self.max_idle_fraction.is_some()
            || self.drop_non_finite
            || self.drop_gaps
            || self.drop_duplicates
    }

    /// Why episode `index` (of `frames` frames) of source `source` is
    /// dropped, if it is.
    pub fn reason(&self, source: &str, index: i64, frames: u64) -> Option<String> {
        if self
            .exclude
            .iter()
            .any(|e| *e == format!("{source}/{index}"))
        {
            return Some("excluded (filter.exclude)".into());
        }
        match self.min_frames {
            Some(m) if frames < m => Some(format!(
                "too short: {frames} frames, filter.min_frames is {m}"
            )),
            _ => None,
        }
    }

    fn validate(&self, sources: &[SourceConfig]) -> Result<(), IngestError> {
        if self.min_frames == Some(0) {
            return Err(config_err(
                "filter.min_frames",
                "must be >= 1 (or left out)",
            ));
        }
        if let Some(f) = self.max_idle_fraction.filter(|f| !(0.0..=1.0).contains(f)) {
            return Err(config_err(
                "filter.max_idle_fraction",
                format!("must be a share between 0 and 1, got {f}"),
            ));
        }
        for (i, e) in self.exclude.iter().enumerate() {
            let ok = e.rsplit_once('/').is_some_and(|(name, idx)| {
                sources.iter().any(|s| s.name == name) && idx.parse::<i64>().is_ok()
            });
            if !ok {
                return Err(config_err(
                    format!("filter.exclude[{i}]"),
                    format!(
                        "{e:?} is not \"<source name>/<episode index>\" of a configured source ({})",
                        sources.iter().map(|s| s.name.as_str()).collect::<Vec<_>>().join(", ")
                    ),
                ));
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceKind {
    /// LeRobot v2.0/v2.1 or v3.0 (version read from `meta/info.json`).
    Lerobot,
    /// Open X-Embodiment RLDS as written by TFDS (a version folder with
    /// `dataset_info.json`, `features.json` and TFRecord files).
    Rlds,
    /// AgiBot World raw release (Alpha/Beta): `task_info/task_<id>.json`,
    /// `proprio_stats/<task>/<episode>/proprio_stats.h5`, videos and camera
    /// parameters (see `agibot.rs`).
    Agibot,
    /// ALOHA / ACT-style HDF5 (`episode_N.hdf5` in one folder): ALOHA,
    /// Mobile ALOHA, AgileX Cobot Magic / Piper, ARX X7s (see `aloha.rs`).
    Aloha,
    /// Robot recordings: ROS 1 `.bag`, ROS 2 bag directories (MCAP or
    /// SQLite storage), `.mcap` files; topics mapped and resampled by
    /// `sources.bag` (see `bag.rs`).
    Bag,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceConfig {
    /// Dataset id written into every record (letters, digits, `_.-`).
    pub name: String,
    #[serde(rename = "type")]
    pub kind: SourceKind,
    /// Dataset root directory.
    pub path: PathBuf,
    /// Embodiment id; statistics are computed per embodiment.
    pub embodiment: String,
    #[serde(default)]
    pub columns: ColumnMap,
    /// Required, except for `agibot`, where it is derived from the key
    /// tables in `sources.agibot` (see `resolve_derived`).
    #[serde(default)]
    pub slots: SlotMap,
    /// Only these episode indices (default: all).
    #[serde(default)]
    pub episodes: Option<Vec<i64>>,
    /// At most this many episodes, the first by index (default: all).
    #[serde(default)]
    pub max_episodes: Option<usize>,
    /// Instruction text used instead of the dataset's task strings.
    #[serde(default)]
    pub instruction: Option<String>,
    /// Control rate (frames per second) for formats that do not record it
    /// (required for `rlds`; LeRobot reads it from `meta/info.json`;
    /// optional for `agibot` (default 30) and `aloha` (default 50, ARX X7s 60)).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fps: Option<f64>,
    /// Only the data files of this split (`rlds`: `<name>-<split>.tfrecord-*`;
    /// default: every split).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split: Option<String>,
    /// (`agibot`) Options of the AgiBot World reader; defaults filled in by
    /// `resolve_derived`, so the job config records the key tables used.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agibot: Option<AgibotOptions>,
    /// (`aloha`) Options of the ALOHA / ARX / AgileX HDF5 reader.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aloha: Option<AlohaOptions>,
    /// (`bag`) Topic map, clock, resampling and episode rules.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bag: Option<BagOptions>,
    /// (`lerobot`) Video file template used instead of `meta/info.json`'s
    /// `video_path`, for datasets whose files are not where the metadata
    /// says (same fields: `{video_key}`, `{episode_chunk}`,
    /// `{episode_index}`, `{chunk_index}`, `{file_index}`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub video_path: Option<String>,
    /// (`lerobot`) What to do about video references whose file does not
    /// exist: `warn` (default: one warning per dataset, counted in the
    /// manifest), `expected` (the dataset is published without them: no
    /// warning, no count) or `error` (refuse to ingest).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub missing_videos: Option<MissingVideos>,
}

/// Which dataset columns hold what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ColumnMap {
    pub action: String,
    /// Empty string: the dataset has no state column.
    pub state: String,
    pub timestamp: String,
    pub frame_index: String,
    pub episode_index: String,
    /// Empty string: take the instruction from the episode metadata.
    pub task_index: String,
    /// (`rlds`) The instruction feature; default `language_instruction`,
    /// which finds `steps/language_instruction`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub instruction: Option<String>,
}

impl Default for ColumnMap {
    fn default() -> Self {
        ColumnMap {
            action: "action".into(),
            state: "observation.state".into(),
            timestamp: "timestamp".into(),
            frame_index: "frame_index".into(),
            episode_index: "episode_index".into(),
            task_index: "task_index".into(),
            instruction: None,
        }
    }
}

/// Unified slots filled by each input dimension, in order (see `slots`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlotMap {
    pub action: Vec<String>,
    /// Defaults to the action mapping.
    #[serde(default)]
    pub state: Option<Vec<String>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChunkConfig {
    /// Steps per chunk, at the dataset's control rate.
    pub horizon: usize,
    /// Steps between the starts of consecutive chunks.
    pub stride: usize,
}

impl Default for ChunkConfig {
    fn default() -> Self {
        ChunkConfig {
            horizon: 30,
            stride: 1,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UnitConfig {
    /// Episodes are grouped into work units of about this many frames; the
    /// chunk pass of a recording longer than this is split into ranges of
    /// this many chunk starts.
    pub frames_per_unit: u64,
}

impl Default for UnitConfig {
    fn default() -> Self {
        UnitConfig {
            frames_per_unit: 8192,
        }
    }
}

pub(crate) fn valid_id(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 128
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.')
}

impl IngestConfig {
    /// Parse TOML and validate. Relative paths are resolved against `base`
    /// (the directory of the config file).
    pub fn from_toml(text: &str, origin: &Path, base: &Path) -> Result<Self, IngestError> {
        let mut cfg: IngestConfig = toml::from_str(text).map_err(|e| IngestError::Config {
            field: origin.display().to_string(),
            reason: e.to_string(),
        })?;
        cfg.resolve_paths(base);
        cfg.resolve_derived()?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Self, IngestError> {
        let text = std::fs::read_to_string(path).map_err(|e| IngestError::io(path, e))?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml(&text, path, base)
    }

    /// Fill in what a source derives from its other fields: for `agibot`,
    /// the default key tables and quaternion order, and `slots` from the
    /// tables (so the job config records exactly what was used). Idempotent;
    /// `validate` checks that `slots` still matches the tables.
    pub fn resolve_derived(&mut self) -> Result<(), IngestError> {
        for (i, s) in self.sources.iter_mut().enumerate() {
            if s.kind == SourceKind::Bag {
                if let Some(o) = &s.bag {
                    if s.slots == SlotMap::default() {
                        s.slots = o.slot_map();
                    }
                }
                continue;
            }
            if s.kind != SourceKind::Agibot {
                continue;
            }
            let o = s.agibot.get_or_insert_with(Default::default);
            o.quat_order.get_or_insert(QuatOrder::Xyzw);
            o.action.get_or_insert_with(AgibotOptions::default_action);
            o.state.get_or_insert_with(AgibotOptions::default_state);
            let derived = crate::sources::agibot::options::agibot_slots(i, o)?;
            if s.slots == SlotMap::default() {
                s.slots = derived;
            }
        }
        Ok(())
    }

    fn resolve_paths(&mut self, base: &Path) {
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        if let Some(o) = self.out.as_mut() {
            fix(o)
        }
        if let Some(s) = self.stats_from.as_mut() {
            fix(s)
        }
        for s in &mut self.sources {
            fix(&mut s.path);
        }
    }

    pub fn validate(&self) -> Result<(), IngestError> {
        if self.sources.is_empty() {
            return Err(config_err(
                "sources",
                "at least one [[sources]] entry is required",
            ));
        }
        let mut names = std::collections::BTreeSet::new();
        for (i, s) in self.sources.iter().enumerate() {
            s.validate_name(i)?;
            if !names.insert(s.name.as_str()) {
                return Err(config_err(
                    format!("sources[{i}].name"),
                    format!("{:?} is used by two sources", s.name),
                ));
            }
            s.validate(i)?;
        }
        self.filter.validate(&self.sources)?;
        if let Some(q) = &self.quality {
            q.validate()?;
        }
        self.validate_layout()
    }

    /// Chunking, units and shard limits.
    fn validate_layout(&self) -> Result<(), IngestError> {
        if !(1..=1024).contains(&self.chunk.horizon) {
            return Err(config_err(
                "chunk.horizon",
                format!("must be in 1..=1024 steps, got {}", self.chunk.horizon),
            ));
        }
        if self.chunk.stride == 0 {
            return Err(config_err("chunk.stride", "must be at least 1"));
        }
        if self.units.frames_per_unit == 0 {
            return Err(config_err("units.frames_per_unit", "must be at least 1"));
        }
        self.shards
            .validate()
            .map_err(|r| config_err("shards", r))?;
        Ok(())
    }
}

pub(crate) fn config_err(field: impl Into<String>, reason: impl Into<String>) -> IngestError {
    IngestError::config(field, reason)
}

/// A control rate a person could mean: positive, finite, at most 10 kHz.
pub(crate) fn fps_ok(v: f64) -> bool {
    v > 0.0 && v.is_finite() && v <= 10_000.0
}

impl SourceConfig {
    fn validate_name(&self, i: usize) -> Result<(), IngestError> {
        if !valid_id(&self.name) {
            return Err(config_err(
                format!("sources[{i}].name"),
                format!(
                    "{:?} must be 1-128 letters, digits, '_', '-' or '.'",
                    self.name
                ),
            ));
        }
        Ok(())
    }

    /// Everything but the name: the fields every type shares, the tables
    /// that belong to one type only, then the type's own rules (in its
    /// module under `sources/`).
    fn validate(&self, i: usize) -> Result<(), IngestError> {
        let f = |name: &str| format!("sources[{i}].{name}");
        self.validate_common(&f)?;
        self.validate_type_fields(&f)?;
        if matches!(self.kind, SourceKind::Agibot | SourceKind::Aloha) {
            self.validate_hdf5_fields(&f)?;
        }
        match self.kind {
            SourceKind::Agibot => crate::sources::agibot::options::validate(i, self, &f)?,
            SourceKind::Aloha => crate::sources::aloha::options::validate(self, &f)?,
            SourceKind::Bag => crate::sources::bag::options::validate(self, &f)?,
            SourceKind::Rlds => crate::sources::rlds::validate_config(self, &f)?,
            SourceKind::Lerobot => crate::sources::lerobot::validate_config(self, &f)?,
        }
        if let Some(split) = &self.split {
            if !valid_id(split) {
                return Err(config_err(
                    f("split"),
                    format!("{split:?} must be 1-128 letters, digits, '_', '-' or '.'"),
                ));
            }
        }
        if self.max_episodes == Some(0) {
            return Err(config_err(
                f("max_episodes"),
                "must be at least 1 (omit it for all episodes)",
            ));
        }
        Ok(())
    }

    fn validate_common(&self, f: &dyn Fn(&str) -> String) -> Result<(), IngestError> {
        if !valid_id(&self.embodiment) {
            return Err(config_err(
                f("embodiment"),
                format!(
                    "{:?} must be 1-128 letters, digits, '_', '-' or '.'",
                    self.embodiment
                ),
            ));
        }
        if self.kind == SourceKind::Bag && self.bag.is_none() {
            return Err(config_err(
                f("bag"),
                "a [sources.bag] table with the topic map is required \
                 (bag.action = [{topic, field, slots}])",
            ));
        }
        if self.columns.action.is_empty() {
            return Err(config_err(
                f("columns.action"),
                "the action column name is required",
            ));
        }
        slots::resolve(&self.slots.action).map_err(|r| config_err(f("slots.action"), r))?;
        if self.slots.action.is_empty() {
            return Err(config_err(
                f("slots.action"),
                "map at least one action dimension to a slot",
            ));
        }
        if let Some(st) = &self.slots.state {
            slots::resolve(st).map_err(|r| config_err(f("slots.state"), r))?;
        }
        Ok(())
    }

    /// What the two HDF5 types share: an optional rate, no splits, no
    /// instruction feature.
    fn validate_hdf5_fields(&self, f: &dyn Fn(&str) -> String) -> Result<(), IngestError> {
        if let Some(v) = self.fps.filter(|v| !fps_ok(*v)) {
            return Err(config_err(
                f("fps"),
                format!("must be a positive number of frames per second, got {v}"),
            ));
        }
        if self.split.is_some() {
            return Err(config_err(f("split"), "only for type = \"rlds\""));
        }
        if self.columns.instruction.is_some() {
            return Err(config_err(
                f("columns.instruction"),
                "only for type = \"rlds\" (set sources.instruction for a fixed text)",
            ));
        }
        Ok(())
    }

    /// Tables and fields that only one type reads are refused on the others.
    fn validate_type_fields(&self, f: &dyn Fn(&str) -> String) -> Result<(), IngestError> {
        let only = [
            ("agibot", SourceKind::Agibot, self.agibot.is_some()),
            ("aloha", SourceKind::Aloha, self.aloha.is_some()),
            ("bag", SourceKind::Bag, self.bag.is_some()),
            ("video_path", SourceKind::Lerobot, self.video_path.is_some()),
            (
                "missing_videos",
                SourceKind::Lerobot,
                self.missing_videos.is_some(),
            ),
        ];
        for (name, kind, set) in only {
            if set && self.kind != kind {
                let t = serde_json::to_value(kind).expect("kind serializes");
                return Err(config_err(f(name), format!("only for type = {t}")));
            }
        }
        if self
            .video_path
            .as_deref()
            .is_some_and(|v| v.trim().is_empty())
        {
            return Err(config_err(
                f("video_path"),
                "must be a path template such as \"video/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4\"",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OK: &str = r#"
[[sources]]
name = "g1"
type = "lerobot"
path = "data/g1"
embodiment = "unitree_g1"
slots.action = ["left_arm.0-6", "right_arm.0-6"]
"#;

    fn parse(text: &str) -> Result<IngestConfig, IngestError> {
        IngestConfig::from_toml(text, Path::new("x.toml"), Path::new("/base"))
    }

    #[test]
    fn defaults_and_paths() {
        let c = parse(OK).unwrap();
        assert_eq!(c.chunk.horizon, 30);
        assert_eq!(c.chunk.stride, 1);
        assert_eq!(c.sources[0].path, PathBuf::from("/base/data/g1"));
        assert_eq!(c.sources[0].columns.state, "observation.state");
    }

    #[test]
    fn new_optional_fields_leave_old_configs_serializing_the_same() {
        // Job configs are hashed from this JSON: fields a config does not
        // use must not appear, or existing job folders would see a change.
        let c = parse(OK).unwrap();
        let v = serde_json::to_value(&c.sources[0]).unwrap();
        assert!(v.get("fps").is_none() && v.get("split").is_none(), "{v}");
        assert!(v.get("agibot").is_none() && v.get("aloha").is_none(), "{v}");
        assert!(v["columns"].get("instruction").is_none(), "{v}");
    }

    const AGIBOT: &str = r#"
[[sources]]
name = "agi"
type = "agibot"
path = "data/agibot"
embodiment = "agibot_g1"
"#;

    #[test]
    fn agibot_slots_come_from_the_default_key_tables() {
        let c = parse(AGIBOT).unwrap();
        let s = &c.sources[0];
        let o = s.agibot.as_ref().unwrap();
        assert_eq!(
            o.action.as_deref(),
            Some(&AgibotOptions::default_action()[..])
        );
        assert_eq!(o.quat_order, Some(QuatOrder::Xyzw));
        assert_eq!(s.slots.action.len(), 16);
        assert_eq!(s.slots.action[14], "left_gripper.0");
        let st = s.slots.state.as_ref().unwrap();
        assert_eq!(st.len(), 30);
        assert_eq!(
            &st[22..26],
            [
                "left_ee_quat.0",
                "left_ee_quat.1",
                "left_ee_quat.2",
                "left_ee_quat.3"
            ]
        );
        // Idempotent: validating the resolved config again passes.
        c.validate().unwrap();
    }

    #[test]
    fn agibot_wxyz_routes_w_to_slot_3_and_explicit_slots_are_refused() {
        let c = parse(&format!("{AGIBOT}agibot.quat_order = \"wxyz\"\n")).unwrap();
        let st = c.sources[0].slots.state.clone().unwrap();
        assert_eq!(
            &st[22..26],
            [
                "left_ee_quat.3",
                "left_ee_quat.0",
                "left_ee_quat.1",
                "left_ee_quat.2"
            ]
        );
        assert_eq!(
            &st[26..30],
            [
                "right_ee_quat.3",
                "right_ee_quat.0",
                "right_ee_quat.1",
                "right_ee_quat.2"
            ]
        );
        let e = parse(&format!("{AGIBOT}slots.action = [\"left_arm.0-6\"]\n"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sources[0].slots") && e.contains("key tables"),
            "{e}"
        );
        let bad = format!(
            "{AGIBOT}agibot.action = [{{ key = \"action/joint/position\", slots = [\"left_arm.0-9\"] }}]\n"
        );
        let e = parse(&bad).unwrap_err().to_string();
        assert!(
            e.contains("sources[0].agibot.action[0].slots") && e.contains("have no slot"),
            "{e}"
        );
    }

    #[test]
    fn video_options_are_lerobot_only() {
        let c = parse(&format!(
            "{OK}video_path = \"video/{{video_key}}/x.mp4\"\nmissing_videos = \"expected\"\n"
        ))
        .unwrap();
        assert_eq!(c.sources[0].missing_videos, Some(MissingVideos::Expected));
        let e = parse(&format!("{AGIBOT}video_path = \"v\"\n"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sources[0].video_path") && e.contains("only for type"),
            "{e}"
        );
        let e = parse(&format!("{OK}missing_videos = \"maybe\"\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing_videos") || e.contains("maybe"), "{e}");
    }

    #[test]
    fn aloha_options_are_checked() {
        let aloha = OK.replace("\"lerobot\"", "\"aloha\"");
        let e = parse(&aloha).unwrap_err().to_string();
        assert!(e.contains("sources[0].instruction"), "{e}");
        let aloha = format!("{aloha}instruction = \"pick\"\n");
        parse(&aloha).unwrap();
        let e = parse(&format!("{aloha}aloha.future_steps = 2\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("sources[0].aloha.future_steps"), "{e}");
        let c = parse(&format!(
            "{aloha}aloha.action = \"future_state\"\naloha.future_steps = 2\n"
        ))
        .unwrap();
        assert_eq!(c.sources[0].aloha.as_ref().unwrap().future_steps, Some(2));
        let e = parse(&format!("{OK}aloha.variant = \"aloha\"\n"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sources[0].aloha") && e.contains("only for type"),
            "{e}"
        );
        let e = parse(&format!("{aloha}split = \"train\"\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("sources[0].split"), "{e}");
    }

    #[test]
    fn errors_name_the_field() {
        let e = parse(&format!("{OK}\n[chunk]\nhorizon = 0\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("chunk.horizon") && e.contains("got 0"), "{e}");
        let e = parse(&OK.replace("left_arm.0-6", "left_arm.0-9"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sources[0].slots.action") && e.contains("have no slot"),
            "{e}"
        );
        let e = parse(&format!("{OK}\n[chunk]\nhorizn = 3\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("horizn"), "{e}");
        let e = parse(&format!("{OK}fps = 30\n")).unwrap_err().to_string();
        assert!(
            e.contains("sources[0].fps") && e.contains("meta/info.json"),
            "{e}"
        );
        let rlds = OK.replace("\"lerobot\"", "\"rlds\"");
        let e = parse(&rlds).unwrap_err().to_string();
        assert!(e.contains("sources[0].fps") && e.contains("set fps"), "{e}");
        let e = parse(&format!("{rlds}fps = -5\n")).unwrap_err().to_string();
        assert!(e.contains("sources[0].fps") && e.contains("got -5"), "{e}");
        let c = parse(&format!("{rlds}fps = 5\nsplit = \"train\"\n")).unwrap();
        assert_eq!(
            (c.sources[0].fps, c.sources[0].split.as_deref()),
            (Some(5.0), Some("train"))
        );
        let e = parse(&OK.replace("\"g1\"", "\"g 1\""))
            .unwrap_err()
            .to_string();
        assert!(e.contains("sources[0].name"), "{e}");
    }
}
