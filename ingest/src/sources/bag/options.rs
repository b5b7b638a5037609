//! `[sources.bag]`: the topic map (which field of which topic fills which
//! slots, and how it is interpolated), the clock, the episode rules; and
//! the rules a config of `type = "bag"` must follow.

use serde::{Deserialize, Serialize};

use records::slots;

use crate::config::config_err;
use crate::transform::resample::Interp;
use crate::{ColumnMap, IngestError, SourceConfig};

/// Which time a message is placed at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Clock {
    /// When the recorder received it (always present).
    #[default]
    LogTime,
    /// `header.stamp` of the message (when it was measured); a mapped
    /// topic without a header is an error, while marker and instruction
    /// topics without one use their log time.
    Header,
}

/// One mapped stream: a topic, the values taken from each message, and the
/// slots they fill.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopicMap {
    pub topic: String,
    /// Dotted path to a numeric array or scalar (`position`,
    /// `data`, `points.0.positions`). Exclusive with `fields`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// Dotted paths to scalars, in slot order (`pose.position.x`, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fields: Option<Vec<String>>,
    /// Take array elements by joint name, looked up per message in
    /// `names_field` (default `name`), so a recorder that reorders joints
    /// cannot scramble the slots.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub names: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub names_field: Option<String>,
    /// Take array elements by position.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub indices: Option<Vec<usize>>,
    /// Slot names, ranges or `skip`, one per value taken.
    pub slots: Vec<String>,
    /// `linear` (default), `hold` (grippers, discrete commands) or `quat`
    /// (x, y, z, w quaternions; the values taken must be whole quaternions).
    #[serde(default)]
    pub interp: Interp,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct BagOptions {
    /// Recordings under the source path (bag files, `.mcap`, ROS 2 bag
    /// directories, `.db3`); default: every one found there, in name order.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub files: Option<Vec<String>>,
    #[serde(default)]
    pub clock: Clock,
    /// A gap longer than this (seconds) between consecutive messages of any
    /// mapped topic splits the episode (default: 0.25 s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_gap: Option<f64>,
    pub action: Vec<TopicMap>,
    #[serde(default)]
    pub state: Vec<TopicMap>,
    /// Every message on this topic starts a new episode.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split_topic: Option<String>,
    /// Instruction from a string topic (`std_msgs/String` `data`): the
    /// latest message at each step (the first one before it arrives).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instruction_topic: Option<String>,
    /// Instruction from a recording metadata key (MCAP metadata
    /// `name.key`, ROS 2 `custom_data.key`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instruction_metadata: Option<String>,
    /// Message definitions for recordings that carry none (older `.db3`
    /// bags), from a `rosbags` typestore: `ros2_humble`, `ros1_noetic`, ...
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub typestore: Option<String>,
    /// Camera topics (`sensor_msgs/Image` or `CompressedImage`): each chunk
    /// references, per topic, the latest frame at or before its first step
    /// (the first frame for steps before any) by topic, message index on
    /// the topic and log time. The images are not decoded here.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<String>,
    /// Segments shorter than this many steps are dropped (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_frames: Option<usize>,
}

pub const DEFAULT_MAX_GAP: f64 = 0.25;

impl TopicMap {
    /// The message fields this map reads.
    pub fn paths(&self) -> Vec<&str> {
        let mut out: Vec<&str> = self.fields.iter().flatten().map(String::as_str).collect();
        out.extend(self.field.as_deref());
        if self.names.is_some() {
            out.push(self.names_field.as_deref().unwrap_or("name"));
        }
        out
    }

    /// Values taken per message.
    pub(crate) fn width(&self) -> usize {
        self.slots_resolved().map(|v| v.len()).unwrap_or(0)
    }
    fn slots_resolved(&self) -> Result<Vec<Option<usize>>, String> {
        slots::resolve(&self.slots)
    }

    pub(crate) fn validate(&self, field: &str) -> Result<(), IngestError> {
        let err = |f: &str, r: String| IngestError::config(format!("{field}.{f}"), r);
        if self.topic.is_empty() {
            return Err(err("topic", "a topic name is required".into()));
        }
        let width = self.slots_resolved().map_err(|r| err("slots", r))?.len();
        if width == 0 {
            return Err(err("slots", "map at least one value to a slot".into()));
        }
        match (&self.field, &self.fields) {
            (Some(_), Some(_)) => {
                return Err(err(
                    "fields",
                    "give either field (an array) or fields (scalars), not both".into(),
                ))
            }
            (None, None) => {
                return Err(err(
                    "field",
                    "say which values to take: field = \"position\" or fields = [..]".into(),
                ))
            }
            (None, Some(f)) if f.len() != width => {
                return Err(err(
                    "fields",
                    format!("{} fields for {width} slots", f.len()),
                ))
            }
            _ => {}
        }
        if self.names.is_some() && self.indices.is_some() {
            return Err(err(
                "names",
                "give either names or indices, not both".into(),
            ));
        }
        if self.fields.is_some() && (self.names.is_some() || self.indices.is_some()) {
            return Err(err(
                "fields",
                "names and indices select from an array field; not with fields".into(),
            ));
        }
        if let Some(n) = &self.names {
            if n.len() != width {
                return Err(err("names", format!("{} names for {width} slots", n.len())));
            }
        }
        if let Some(ix) = &self.indices {
            if ix.len() != width {
                return Err(err(
                    "indices",
                    format!("{} indices for {width} slots", ix.len()),
                ));
            }
        }
        if self.interp == Interp::Quat && width % 4 != 0 {
            return Err(err(
                "interp",
                format!("\"quat\" needs whole x, y, z, w quaternions; {width} values taken"),
            ));
        }
        Ok(())
    }
}

impl BagOptions {
    pub(crate) fn validate(&self, field: &str) -> Result<(), IngestError> {
        let err = |f: &str, r: &str| IngestError::config(format!("{field}.{f}"), r);
        if self.action.is_empty() {
            return Err(err("action", "map at least one topic to action slots"));
        }
        for (i, t) in self.action.iter().enumerate() {
            t.validate(&format!("{field}.action[{i}]"))?;
        }
        for (i, t) in self.state.iter().enumerate() {
            t.validate(&format!("{field}.state[{i}]"))?;
        }
        if let Some(g) = self.max_gap {
            if !(g > 0.0 && g.is_finite()) {
                return Err(err("max_gap", "must be a positive number of seconds"));
            }
        }
        if self.instruction_topic.is_some() && self.instruction_metadata.is_some() {
            return Err(err(
                "instruction_topic",
                "give instruction_topic or instruction_metadata, not both",
            ));
        }
        for (i, c) in self.cameras.iter().enumerate() {
            if c.is_empty() {
                return Err(err("cameras", "a camera topic name is required"));
            }
            if self.cameras[..i].contains(c) {
                return Err(err("cameras", "a camera topic is listed twice"));
            }
        }
        if self.min_frames == Some(0) {
            return Err(err("min_frames", "must be at least 1"));
        }
        Ok(())
    }

    /// The slot lists the topic tables stand for.
    pub(crate) fn slot_map(&self) -> crate::SlotMap {
        let cat = |t: &[TopicMap]| t.iter().flat_map(|m| m.slots.clone()).collect::<Vec<_>>();
        crate::SlotMap {
            action: cat(&self.action),
            state: Some(cat(&self.state)),
        }
    }
}

/// The rules of `type = "bag"`: mapped by topic, resampled onto `fps`.
pub(crate) fn validate(s: &SourceConfig, f: &dyn Fn(&str) -> String) -> Result<(), IngestError> {
    let Some(o) = &s.bag else { return Ok(()) };
    o.validate(&f("bag"))?;
    match s.fps {
        Some(v) if crate::config::fps_ok(v) => {}
        Some(v) => {
            return Err(config_err(
                f("fps"),
                format!("must be a positive control rate in Hz, got {v}"),
            ))
        }
        None => {
            return Err(config_err(
                f("fps"),
                "the control rate every topic is resampled onto is required \
                     (e.g. fps = 50)",
            ))
        }
    }
    if s.slots != o.slot_map() {
        return Err(config_err(
            f("slots"),
            "for type = \"bag\" the slots come from bag.action and \
                 bag.state: leave [sources.slots] out",
        ));
    }
    if s.columns != ColumnMap::default() || s.split.is_some() {
        return Err(config_err(
            f("columns"),
            "recordings are mapped by topic in [sources.bag]; leave \
                 [sources.columns] and split out",
        ));
    }
    Ok(())
}
