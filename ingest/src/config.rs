//! The ingest configuration (TOML). Every field is documented in
//! `configs/ingest.example.toml`; validation names the field and says what
//! is wanted, because the person reading the error is not reading the code.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use shards::ShardLimits;

use crate::{slots, IngestError};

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
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceKind {
    /// LeRobot v2.0/v2.1 or v3.0 (version read from `meta/info.json`).
    Lerobot,
    /// Open X-Embodiment RLDS as written by TFDS (a version folder with
    /// `dataset_info.json`, `features.json` and TFRecord files).
    Rlds,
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
    /// (required for `rlds`; LeRobot reads it from `meta/info.json`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fps: Option<f64>,
    /// Only the data files of this split (`rlds`: `<name>-<split>.tfrecord-*`;
    /// default: every split).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split: Option<String>,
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
    /// Episodes are grouped into work units of about this many frames.
    pub frames_per_unit: u64,
}

impl Default for UnitConfig {
    fn default() -> Self {
        UnitConfig {
            frames_per_unit: 8192,
        }
    }
}

fn valid_id(s: &str) -> bool {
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
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Self, IngestError> {
        let text = std::fs::read_to_string(path).map_err(|e| IngestError::io(path, e))?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml(&text, path, base)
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
        fn err(field: impl Into<String>, reason: impl Into<String>) -> IngestError {
            IngestError::config(field, reason)
        }
        if self.sources.is_empty() {
            return Err(err("sources", "at least one [[sources]] entry is required"));
        }
        let mut names = std::collections::BTreeSet::new();
        for (i, s) in self.sources.iter().enumerate() {
            let f = |name: &str| format!("sources[{i}].{name}");
            if !valid_id(&s.name) {
                return Err(err(
                    f("name"),
                    format!(
                        "{:?} must be 1-128 letters, digits, '_', '-' or '.'",
                        s.name
                    ),
                ));
            }
            if !names.insert(s.name.as_str()) {
                return Err(err(
                    f("name"),
                    format!("{:?} is used by two sources", s.name),
                ));
            }
            if !valid_id(&s.embodiment) {
                return Err(err(
                    f("embodiment"),
                    format!(
                        "{:?} must be 1-128 letters, digits, '_', '-' or '.'",
                        s.embodiment
                    ),
                ));
            }
            if s.columns.action.is_empty() {
                return Err(err(
                    f("columns.action"),
                    "the action column name is required",
                ));
            }
            slots::resolve(&s.slots.action).map_err(|r| err(f("slots.action"), r))?;
            if s.slots.action.is_empty() {
                return Err(err(
                    f("slots.action"),
                    "map at least one action dimension to a slot",
                ));
            }
            if let Some(st) = &s.slots.state {
                slots::resolve(st).map_err(|r| err(f("slots.state"), r))?;
            }
            match s.kind {
                SourceKind::Rlds => match s.fps {
                    None => {
                        return Err(err(
                            f("fps"),
                            "RLDS datasets do not record their control rate: set fps \
                             (frames per second; BridgeData V2: 5)",
                        ))
                    }
                    Some(v) if !(v > 0.0 && v.is_finite() && v <= 10_000.0) => {
                        return Err(err(
                            f("fps"),
                            format!("must be a positive number of frames per second, got {v}"),
                        ))
                    }
                    Some(_) => {}
                },
                SourceKind::Lerobot => {
                    let only_rlds = [
                        (
                            "fps",
                            s.fps.is_some(),
                            "LeRobot datasets give fps in meta/info.json",
                        ),
                        (
                            "split",
                            s.split.is_some(),
                            "LeRobot datasets have no splits",
                        ),
                        (
                            "columns.instruction",
                            s.columns.instruction.is_some(),
                            "LeRobot datasets take the instruction from columns.task_index",
                        ),
                    ];
                    for (name, set, why) in only_rlds {
                        if set {
                            return Err(err(f(name), format!("only for type = \"rlds\": {why}")));
                        }
                    }
                }
            }
            if let Some(split) = &s.split {
                if !valid_id(split) {
                    return Err(err(
                        f("split"),
                        format!("{split:?} must be 1-128 letters, digits, '_', '-' or '.'"),
                    ));
                }
            }
            if s.max_episodes == Some(0) {
                return Err(err(
                    f("max_episodes"),
                    "must be at least 1 (omit it for all episodes)",
                ));
            }
        }
        if !(1..=1024).contains(&self.chunk.horizon) {
            return Err(err(
                "chunk.horizon",
                format!("must be in 1..=1024 steps, got {}", self.chunk.horizon),
            ));
        }
        if self.chunk.stride == 0 {
            return Err(err("chunk.stride", "must be at least 1"));
        }
        if self.units.frames_per_unit == 0 {
            return Err(err("units.frames_per_unit", "must be at least 1"));
        }
        self.shards.validate().map_err(|r| err("shards", r))?;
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
        assert!(v["columns"].get("instruction").is_none(), "{v}");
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
            e.contains("sources[0].slots.action") && e.contains("unknown slot"),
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
