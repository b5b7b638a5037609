//! The exported frames of one source: its episodes read again through the
//! `Source` trait (raw units), the dimensions and names written, the task
//! table and the frame times.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use serde_json::Value;
use shards::InputFile;

use crate::sources::{open_source, Episode, EpisodeRef, Source, VideoStream};
use crate::{IngestError, SourceConfig};

/// Frame times further than this from `frame_index / fps` (LeRobot's
/// default `tolerance_s`) are replaced by the grid.
pub(crate) const GRID_TOLERANCE_S: f64 = 1e-4;

/// Which names the `action` and `observation.state` features carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NameStyle {
    /// The source's own dimension names (all dimensions).
    #[default]
    Source,
    /// The unified slot names of the mapped dimensions only.
    Unified,
}

/// One exported episode, columns ready to write.
pub(crate) struct EpisodeRows {
    /// Its index in the source (and the chunk dataset).
    pub source_index: i64,
    /// The data file it was read from, for messages.
    pub file: PathBuf,
    pub timestamps: Vec<f32>,
    /// Row-major frames x action dims written.
    pub action: Vec<f32>,
    pub state: Vec<f32>,
    /// Per frame, the index in the export's task table.
    pub task: Vec<i64>,
    /// The episode's distinct tasks, in order of first appearance.
    pub tasks: Vec<String>,
    pub videos: Vec<VideoStream>,
}

impl EpisodeRows {
    pub fn len(&self) -> usize {
        self.timestamps.len()
    }
}

/// A source's exported frames.
pub(crate) struct Frames {
    pub fps: f64,
    pub action_names: Vec<String>,
    pub state_names: Vec<String>,
    pub tasks: Vec<String>,
    pub episodes: Vec<EpisodeRows>,
    /// Episodes whose times were off the fps grid: (count, largest offset s).
    pub off_grid: (usize, f64),
}

/// The dimensions written and their names, for one of action / state.
struct Columns {
    keep: Vec<usize>,
    names: Vec<String>,
}

/// Read the episodes `wanted` of source `cfg` and check that every file
/// read is the one in the manifest (`recorded`, by path under the root).
pub(crate) fn read_frames(
    cfg: &SourceConfig,
    described: &Value,
    slot_names: &[String],
    wanted: &BTreeSet<i64>,
    recorded: &BTreeMap<String, &InputFile>,
    style: NameStyle,
) -> Result<Frames, IngestError> {
    let src = open_source(cfg)?;
    let (action, state) = columns(cfg, src.as_ref(), described, slot_names, style)?;
    let refs = refs_to_read(src.as_ref(), wanted);
    let mut tasks = TaskTable::default();
    let mut episodes = Vec::new();
    let mut off_grid = (0usize, 0f64);
    let mut inputs = Vec::new();
    src.read(&refs, &mut inputs, &mut |ep| {
        if !wanted.contains(&ep.index) {
            return Ok(());
        }
        let (rows, dev) = episode_rows(&ep, src.fps(), &action, &state, &mut tasks);
        if dev > GRID_TOLERANCE_S {
            off_grid = (off_grid.0 + 1, off_grid.1.max(dev));
        }
        episodes.push(rows);
        Ok(())
    })?;
    check_read(cfg, &inputs, recorded)?;
    episodes.sort_by_key(|e| e.source_index);
    check_all_read(cfg, wanted, &episodes)?;
    Ok(Frames {
        fps: src.fps(),
        action_names: action.names,
        state_names: state.names,
        tasks: tasks.texts,
        episodes,
        off_grid,
    })
}

/// The listed episodes that hold wanted ones: the same indices, except for
/// sources whose listed entries are recordings split on read (all of them).
fn refs_to_read(src: &dyn Source, wanted: &BTreeSet<i64>) -> Vec<EpisodeRef> {
    src.episodes()
        .iter()
        .filter(|r| src.keep_between_passes() || wanted.contains(&r.index))
        .cloned()
        .collect()
}

/// Every file the read took must be in the manifest with the same bytes.
fn check_read(
    cfg: &SourceConfig,
    inputs: &[InputFile],
    recorded: &BTreeMap<String, &InputFile>,
) -> Result<(), IngestError> {
    let prefix = format!("{}/", cfg.name);
    for f in inputs {
        let rel = f.path.strip_prefix(&prefix).unwrap_or(&f.path);
        let path = cfg.path.join(rel);
        match recorded.get(rel) {
            Some(want) if want.bytes == f.bytes && want.xxh3 == f.xxh3 => {}
            Some(want) => {
                return Err(IngestError::meta(
                    path,
                    format!(
                        "changed since the dataset was made: expected {} bytes, xxh3 {}; read {} bytes, xxh3 {}",
                        want.bytes, want.xxh3, f.bytes, f.xxh3
                    ),
                ))
            }
            None => {
                return Err(IngestError::meta(
                    path,
                    "read for the export but not among the dataset's provenance inputs",
                ))
            }
        }
    }
    Ok(())
}

fn check_all_read(
    cfg: &SourceConfig,
    wanted: &BTreeSet<i64>,
    got: &[EpisodeRows],
) -> Result<(), IngestError> {
    let have: BTreeSet<i64> = got.iter().map(|e| e.source_index).collect();
    match wanted.difference(&have).next() {
        None => Ok(()),
        Some(e) => Err(IngestError::Episode {
            path: cfg.path.clone(),
            episode: *e,
            frame: None,
            reason: "in the chunk dataset but the source no longer has it".into(),
        }),
    }
}

/// The action and state dimensions written and their names.
fn columns(
    cfg: &SourceConfig,
    src: &dyn Source,
    described: &Value,
    slot_names: &[String],
    style: NameStyle,
) -> Result<(Columns, Columns), IngestError> {
    let amap = resolve(&cfg.slots.action, &cfg.name, "action")?;
    let smap = resolve(
        cfg.slots.state.as_ref().unwrap_or(&cfg.slots.action),
        &cfg.name,
        "state",
    )?;
    let action_names: Vec<String> = described
        .get("action_names")
        .and_then(|v| serde_json::from_value(v.clone()).ok())
        .unwrap_or_default();
    let state_names = source_state_names(cfg, src, &action_names, &amap, &smap);
    let pick = |map: &[Option<usize>], own: Vec<String>, dim: usize, what: &str| {
        columns_of(map, own, dim, what, slot_names, style)
    };
    Ok((
        pick(&amap, action_names, src.action_dim(), "action"),
        pick(&smap, state_names, src.state_dim(), "state"),
    ))
}

fn resolve(map: &[String], name: &str, part: &str) -> Result<Vec<Option<usize>>, IngestError> {
    records::slots::resolve(map)
        .map_err(|r| IngestError::config(format!("sources.{name}.slots.{part}"), r))
}

/// The state's own names: a LeRobot source's `meta/info.json` feature
/// names; otherwise the action's when the state maps the same slots.
fn source_state_names(
    cfg: &SourceConfig,
    src: &dyn Source,
    action_names: &[String],
    amap: &[Option<usize>],
    smap: &[Option<usize>],
) -> Vec<String> {
    if cfg.kind == crate::SourceKind::Lerobot && !cfg.columns.state.is_empty() {
        let info = crate::sources::read_json(&cfg.path.join("meta/info.json")).ok();
        let names = info
            .as_ref()
            .map(|i| flat_names(&i["features"][&cfg.columns.state]["names"]))
            .unwrap_or_default();
        if names.len() == src.state_dim() {
            return names;
        }
    }
    if amap == smap {
        action_names.to_vec()
    } else {
        Vec::new()
    }
}

/// LeRobot writes names as a list, a list holding one list (v2.1) or an
/// object holding one list (`{"motors": [...]}`).
fn flat_names(v: &Value) -> Vec<String> {
    let strings = |a: &Vec<Value>| -> Vec<String> {
        a.iter()
            .filter_map(|x| x.as_str().map(String::from))
            .collect()
    };
    match v {
        Value::Array(a) if a.len() == 1 && a[0].is_array() => flat_names(&a[0]),
        Value::Array(a) => strings(a),
        Value::Object(o) if o.len() == 1 => o.values().next().map(flat_names).unwrap_or_default(),
        _ => Vec::new(),
    }
}

/// Dimensions and names of one feature: every dimension with the source's
/// names (slot names where the source has none), or only the mapped ones
/// with their slot names.
fn columns_of(
    map: &[Option<usize>],
    own: Vec<String>,
    dim: usize,
    what: &str,
    slot_names: &[String],
    style: NameStyle,
) -> Columns {
    if dim == 0 {
        return Columns {
            keep: Vec::new(),
            names: Vec::new(),
        };
    }
    let slot_name = |d: usize| match map.get(d).copied().flatten() {
        Some(s) => slot_names
            .get(s)
            .cloned()
            .unwrap_or_else(|| format!("{what}_{d}")),
        None => format!("{what}_{d}"),
    };
    match style {
        NameStyle::Source if own.len() == dim => Columns {
            keep: (0..dim).collect(),
            names: own,
        },
        NameStyle::Source => Columns {
            keep: (0..dim).collect(),
            names: (0..dim).map(slot_name).collect(),
        },
        NameStyle::Unified => {
            let keep: Vec<usize> = (0..dim)
                .filter(|d| map.get(*d).copied().flatten().is_some())
                .collect();
            let names = keep.iter().map(|d| slot_name(*d)).collect();
            Columns { keep, names }
        }
    }
}

/// Task texts in order of first appearance over the exported episodes.
#[derive(Default)]
struct TaskTable {
    texts: Vec<String>,
    index: BTreeMap<String, i64>,
}

impl TaskTable {
    fn id(&mut self, text: &str) -> i64 {
        if let Some(i) = self.index.get(text) {
            return *i;
        }
        let i = self.texts.len() as i64;
        self.texts.push(text.to_string());
        self.index.insert(text.to_string(), i);
        i
    }
}

/// One episode's columns, and how far its times were from the fps grid.
fn episode_rows(
    ep: &Episode,
    fps: f64,
    action: &Columns,
    state: &Columns,
    tasks: &mut TaskTable,
) -> (EpisodeRows, f64) {
    let (timestamps, dev) = frame_times(&ep.timestamps, fps);
    let mut ep_tasks: Vec<String> = Vec::new();
    let task = ep
        .frame_instruction
        .iter()
        .map(|&i| {
            let text = &ep.instructions[i as usize];
            if !ep_tasks.contains(text) {
                ep_tasks.push(text.clone());
            }
            tasks.id(text)
        })
        .collect();
    let rows = EpisodeRows {
        source_index: ep.index,
        file: ep.file.clone(),
        timestamps,
        action: select(&ep.action, ep.action_dim, &action.keep),
        state: select(&ep.state, ep.state_dim, &state.keep),
        task,
        tasks: ep_tasks,
        videos: ep.videos.clone(),
    };
    (rows, dev)
}

/// Row-major `data` of `dim` columns reduced to the columns `keep`.
fn select(data: &[f32], dim: usize, keep: &[usize]) -> Vec<f32> {
    if dim == 0 || keep.is_empty() {
        return Vec::new();
    }
    if keep.len() == dim {
        return data.to_vec();
    }
    data.chunks_exact(dim)
        .flat_map(|row| keep.iter().map(move |&d| row[d]))
        .collect()
}

/// Episode-relative frame times as float32: the source's own, unless one
/// is further than [`GRID_TOLERANCE_S`] from `frame_index / fps` (LeRobot
/// decodes video frames and checks sync on that grid), then the grid.
/// Also returns the largest offset from the grid.
pub(crate) fn frame_times(ts: &[f64], fps: f64) -> (Vec<f32>, f64) {
    let t0 = ts.first().copied().unwrap_or(0.0);
    let dev = ts
        .iter()
        .enumerate()
        .map(|(i, t)| ((t - t0) - i as f64 / fps).abs())
        .fold(0.0, f64::max);
    let times = if dev > GRID_TOLERANCE_S {
        (0..ts.len()).map(|i| (i as f64 / fps) as f32).collect()
    } else {
        ts.iter().map(|t| (t - t0) as f32).collect()
    };
    (times, dev)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_keep_the_source_on_the_grid_and_snap_off_it() {
        let on: Vec<f64> = (0..5).map(|i| 2.0 + i as f64 / 30.0).collect();
        let (t, dev) = frame_times(&on, 30.0);
        assert!(dev < 1e-9);
        assert_eq!(t[1], (1.0f64 / 30.0) as f32);
        let off = [0.0, 0.04, 0.066];
        let (t, dev) = frame_times(&off, 30.0);
        assert!((dev - (0.04 - 1.0 / 30.0)).abs() < 1e-12);
        assert_eq!(t[1], (1.0f64 / 30.0) as f32);
    }

    #[test]
    fn unified_names_keep_only_mapped_dims() {
        let slots = vec!["a".to_string(), "b".to_string(), "c".to_string()];
        let map = [Some(2), None, Some(0)];
        let c = columns_of(&map, vec![], 3, "action", &slots, NameStyle::Unified);
        assert_eq!(c.keep, vec![0, 2]);
        assert_eq!(c.names, vec!["c", "a"]);
        let own = vec!["x".into(), "y".into(), "z".into()];
        let c = columns_of(&map, own, 3, "action", &slots, NameStyle::Source);
        assert_eq!(c.names, vec!["x", "y", "z"]);
        assert_eq!(
            select(&[1., 2., 3., 4., 5., 6.], 3, &[0, 2]),
            vec![1., 3., 4., 6.]
        );
    }

    #[test]
    fn v21_nested_names_flatten() {
        let v = serde_json::json!([["a", "b"]]);
        assert_eq!(flat_names(&v), vec!["a", "b"]);
        let v = serde_json::json!({"motors": ["a"]});
        assert_eq!(flat_names(&v), vec!["a"]);
    }
}
