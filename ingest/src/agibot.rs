//! AgiBot World raw releases (Alpha / Beta), read with the system libhdf5.
//!
//! # Layout
//!
//! `sources.path` is the dataset root:
//!
//! ```text
//! task_info/task_<task>.json                                   episodes, texts, sub-tasks
//! proprio_stats/<task>/<episode>/proprio_stats.h5              states, actions, timestamps
//! observations/<task>/<episode>/videos/<camera>.mp4            head_color, hand_left_color, ...
//! observations/<task>/<episode>/depth/                         (not referenced)
//! parameters/<task>/<episode>/camera/<cam>_{intrinsic,extrinsic}_params*.json
//! ```
//!
//! # Episodes and text
//!
//! Each task JSON is an array of `{episode_id, task_name, init_scene_text,
//! label_info: {action_config: [{start_frame, end_frame, action_text,
//! skill}]}}`. The **episode index is `episode_id`** (unique across tasks,
//! or the source refuses to open). The instruction of every frame is
//! `task_name`; with `agibot.scene_text = true` it is `task_name`, a newline,
//! and `init_scene_text` (the sources' own `instruction` overrides both).
//! Every `action_config` entry becomes a sub-task [`Segment`] (start
//! inclusive, end exclusive, as the consecutive entries of the release
//! share their boundary frames), so each chunk carries the `action_text`
//! and `skill` active at its first frame. Segments are clipped to the
//! episode; a malformed entry fails that episode's unit only.
//!
//! Tasks whose `proprio_stats/<task>/` folder does not exist (a partial
//! download) are skipped with a warning; a listed episode whose HDF5 file is
//! missing or unreadable is still planned (with 0 frames) and fails its
//! unit with the reason, while the other episodes land.
//!
//! # Which datasets fill which slots
//!
//! `agibot.action` and `agibot.state` are tables of `{key, slots}` (see
//! [`crate::AgibotOptions`]; defaults: the G1 gripper layout). Each entry's
//! per-frame values (row-major over the trailing dimensions: `(N,2,3)` is
//! left x, y, z, right x, y, z) are concatenated in table order, and the
//! `sources.slots` lists are derived from the tables. A dataset that is
//! missing or **empty** (AgiBot writes `(0,)` for keys a robot does not
//! record) is absent: an entry naming it fails the episode with the key,
//! and unlisted empty keys are ignored. Quaternions are in the order given
//! by `agibot.quat_order` (default `xyzw`; `wxyz` routes w to
//! `*_ee_quat.3`), never guessed. The unit of `*/effector/position` differs
//! between releases and is recorded as given in `agibot.gripper_unit`.
//!
//! # Commands held between index frames
//!
//! An entry whose dataset has fewer rows than the episode has frames is read
//! through its index dataset (`index` beside the key, e.g.
//! `action/joint/index`, or the entry's `index`): row `j` is the command sent
//! at frame `index[j]`. Per-frame actions hold the last command sent at or
//! before the frame; **frames before the first command take the first
//! command**. The index must be non-decreasing and inside the episode
//! (repeated frames: the later row wins). An index is used whenever it
//! exists and is non-empty, also when it has as many rows as frames.
//!
//! # Time and video
//!
//! `timestamp` (int64 nanoseconds) gives the frame times, relative to the
//! first frame; without it, times are `frame / fps`. The episode has as many
//! frames as `timestamp` has values (without it: the rows of the first
//! state entry). Every `*.mp4` under `observations/<task>/<episode>/videos`
//! is one video stream (`camera` = file stem, time offset 0, `fps` from the
//! config, default 30): a chunk's `frame_index` is `round(timestamp * fps)`.
//! The camera parameter JSONs of each episode read are hashed into the
//! provenance inputs next to its HDF5 file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;
use shards::InputFile;

use crate::config::{KeySlots, QuatOrder};
use crate::hdf5util::{episode_err, hash_file, shape_text, Matrix, H5};
use crate::source::{Episode, EpisodeRef, Segment, Source, VideoStream};
use crate::{IngestError, SourceConfig};

const DEFAULT_FPS: f64 = 30.0;

#[derive(Debug, Clone)]
struct EpMeta {
    task: i64,
    task_name: String,
    scene: String,
    /// A malformed annotation fails only this episode, on read.
    segments: Result<Vec<Segment>, String>,
}

#[derive(Debug, Clone)]
struct Entry {
    key: String,
    index: String,
    width: usize,
}

pub struct Agibot {
    cfg: SourceConfig,
    fps: f64,
    quat: QuatOrder,
    gripper_unit: Option<String>,
    scene_text: bool,
    action_table: Vec<KeySlots>,
    state_table: Vec<KeySlots>,
    action: Vec<Entry>,
    state: Vec<Entry>,
    action_dim: usize,
    state_dim: usize,
    tasks: Vec<i64>,
    meta: BTreeMap<i64, EpMeta>,
    refs: Vec<EpisodeRef>,
    meta_files: Vec<PathBuf>,
}

fn read_json(path: &Path) -> Result<Value, IngestError> {
    let text = std::fs::read(path).map_err(|e| IngestError::io(path, e))?;
    serde_json::from_slice(&text)
        .map_err(|e| IngestError::meta(path, format!("malformed JSON: {e}")))
}

fn entries(name: &str, what: &str, table: &[KeySlots]) -> Result<Vec<Entry>, IngestError> {
    table
        .iter()
        .enumerate()
        .map(|(j, e)| {
            let width = crate::slots::resolve(&e.slots)
                .map_err(|r| {
                    IngestError::config(format!("sources.{name}.agibot.{what}[{j}].slots"), r)
                })?
                .len();
            let key = e.key.trim_start_matches('/').to_string();
            let index = match &e.index {
                Some(i) => i.trim_start_matches('/').to_string(),
                None => match key.rsplit_once('/') {
                    Some((parent, _)) => format!("{parent}/index"),
                    None => "index".to_string(),
                },
            };
            Ok(Entry { key, index, width })
        })
        .collect()
}

/// Sub-task segments of one task JSON entry.
fn segments(ep: &Value) -> Result<Vec<Segment>, String> {
    let Some(cfg) = ep.get("label_info").and_then(|l| l.get("action_config")) else {
        return Ok(Vec::new());
    };
    let list = cfg
        .as_array()
        .ok_or("label_info.action_config is not a list")?;
    let mut out = Vec::new();
    for (k, a) in list.iter().enumerate() {
        let at = |f: &str| format!("label_info.action_config[{k}].{f}");
        let frame = |f: &str| {
            a.get(f)
                .and_then(|v| v.as_u64())
                .ok_or_else(|| format!("{} is missing or not a frame number", at(f)))
        };
        let (start, end) = (frame("start_frame")?, frame("end_frame")?);
        if end <= start {
            return Err(format!(
                "{}: end_frame {end} is not after start_frame {start}",
                at("end_frame")
            ));
        }
        let text = a
            .get("action_text")
            .and_then(|v| v.as_str())
            .ok_or_else(|| format!("{} is missing or not text", at("action_text")))?;
        let skill = match a.get("skill") {
            None | Some(Value::Null) => None,
            Some(Value::String(s)) => Some(s.clone()),
            Some(_) => return Err(format!("{} is not text", at("skill"))),
        };
        out.push(Segment {
            start_frame: start as usize,
            end_frame: end as usize,
            text: text.to_string(),
            skill,
        });
    }
    Ok(out)
}

impl Agibot {
    pub fn open(cfg: &SourceConfig) -> Result<Self, IngestError> {
        let root = &cfg.path;
        let mut o = cfg.agibot.clone().unwrap_or_default();
        let action_table = o
            .action
            .take()
            .unwrap_or_else(crate::AgibotOptions::default_action);
        let state_table = o
            .state
            .take()
            .unwrap_or_else(crate::AgibotOptions::default_state);
        let action = entries(&cfg.name, "action", &action_table)?;
        let state = entries(&cfg.name, "state", &state_table)?;
        let action_dim = action.iter().map(|e| e.width).sum();
        let state_dim = state.iter().map(|e| e.width).sum();

        let info_dir = root.join("task_info");
        let mut task_files: Vec<(i64, PathBuf)> = Vec::new();
        for e in std::fs::read_dir(&info_dir).map_err(|e| IngestError::io(&info_dir, e))? {
            let e = e.map_err(|e| IngestError::io(&info_dir, e))?;
            let name = e.file_name().to_string_lossy().to_string();
            let Some(id) = name
                .strip_prefix("task_")
                .and_then(|n| n.strip_suffix(".json"))
                .and_then(|n| n.parse::<i64>().ok())
            else {
                continue;
            };
            task_files.push((id, e.path()));
        }
        task_files.sort();
        if let Some(want) = &o.tasks {
            for t in want {
                if !task_files.iter().any(|(id, _)| id == t) {
                    return Err(IngestError::config(
                        format!("sources.{}.agibot.tasks", cfg.name),
                        format!("task {t} has no {}/task_{t}.json", info_dir.display()),
                    ));
                }
            }
            task_files.retain(|(id, _)| want.contains(id));
        }
        if task_files.is_empty() {
            return Err(IngestError::meta(
                &info_dir,
                "no task_<id>.json files (sources.path must be the AgiBot World root)",
            ));
        }

        let mut meta = BTreeMap::new();
        let mut meta_files = Vec::new();
        let mut tasks = Vec::new();
        for (task, path) in &task_files {
            if !root.join(format!("proprio_stats/{task}")).is_dir() {
                tracing::warn!(
                    "{}: proprio_stats/{task}/ does not exist (task not downloaded?): skipped",
                    root.display()
                );
                continue;
            }
            let v = read_json(path)?;
            let list = v
                .as_array()
                .ok_or_else(|| IngestError::meta(path, "not a list of episodes"))?;
            for (k, ep) in list.iter().enumerate() {
                let bad = |r: String| IngestError::meta(path, format!("entry {k}: {r}"));
                let id = ep
                    .get("episode_id")
                    .and_then(|v| v.as_i64())
                    .ok_or_else(|| bad("episode_id is missing or not an integer".into()))?;
                let task_name = ep
                    .get("task_name")
                    .and_then(|v| v.as_str())
                    .ok_or_else(|| bad(format!("episode {id}: task_name is missing")))?;
                let scene = ep
                    .get("init_scene_text")
                    .and_then(|v| v.as_str())
                    .unwrap_or("")
                    .to_string();
                let m = EpMeta {
                    task: *task,
                    task_name: task_name.to_string(),
                    scene,
                    segments: segments(ep),
                };
                if let Some(prev) = meta.insert(id, m) {
                    return Err(bad(format!(
                        "episode_id {id} is also listed by task {}",
                        prev.task
                    )));
                }
            }
            meta_files.push(path.clone());
            tasks.push(*task);
        }
        let selected = crate::hdf5util::select(cfg, &meta, root)?;
        let mut refs = Vec::with_capacity(selected.len());
        for (id, m) in &selected {
            let file = Self::rel(m.task, *id);
            // Planning only: an unreadable file is planned with 0 frames and
            // its unit reports the precise reason.
            let frames = H5::open(&root.join(&file))
                .and_then(|h| frame_count(&h, &state, &action))
                .unwrap_or(0);
            refs.push(EpisodeRef {
                index: *id,
                frames: frames as u64,
                file,
            });
        }
        Ok(Agibot {
            cfg: cfg.clone(),
            fps: cfg.fps.unwrap_or(DEFAULT_FPS),
            quat: o.quat_order.unwrap_or(QuatOrder::Xyzw),
            gripper_unit: o.gripper_unit.clone(),
            scene_text: o.scene_text.unwrap_or(false),
            action_table,
            state_table,
            action,
            state,
            action_dim,
            state_dim,
            tasks,
            meta,
            refs,
            meta_files,
        })
    }

    fn rel(task: i64, episode: i64) -> String {
        format!("proprio_stats/{task}/{episode}/proprio_stats.h5")
    }

    /// Per-frame values of a table, frames x sum(widths), as f32.
    fn gather(
        &self,
        h5: &H5,
        what: &str,
        table: &[Entry],
        n: usize,
        err: &dyn Fn(Option<usize>, String) -> IngestError,
    ) -> Result<Vec<f32>, IngestError> {
        let dim: usize = table.iter().map(|e| e.width).sum();
        let mut out = vec![0f32; n * dim];
        let mut col = 0;
        for (j, e) in table.iter().enumerate() {
            let m = h5
                .read_f64(&e.key)
                .map_err(|r| err(None, r))?
                .ok_or_else(|| {
                    err(
                        None,
                        format!(
                        "{} is missing or empty (shape (0,)), but sources.{}.agibot.{what}[{j}] \
                         maps it",
                        e.key, self.cfg.name
                    ),
                    )
                })?;
            if m.width() != e.width {
                return Err(err(
                    None,
                    format!(
                        "{} has shape {} ({} values per frame) but sources.{}.agibot.{what}[{j}] \
                         maps {} slots",
                        e.key,
                        shape_text(&m.shape),
                        m.width(),
                        self.cfg.name,
                        e.width
                    ),
                ));
            }
            let rows = frame_rows(h5, e, &m, n).map_err(|(f, r)| err(f, r))?;
            if let Some((r, c, v)) = m.first_non_finite() {
                let frame = rows.iter().position(|&x| x == r);
                return Err(err(frame, format!("{} row {r} value {c} is {v}", e.key)));
            }
            for (f, &r) in rows.iter().enumerate() {
                let src = m.row(r);
                for (c, v) in src.iter().enumerate() {
                    out[f * dim + col + c] = *v as f32;
                }
            }
            col += e.width;
        }
        Ok(out)
    }

    fn read_episode(
        &self,
        r: &EpisodeRef,
        inputs: &mut Vec<InputFile>,
    ) -> Result<Episode, IngestError> {
        let m = self.meta.get(&r.index).ok_or_else(|| {
            IngestError::meta(
                &self.cfg.path,
                format!("episode {} is not in this source", r.index),
            )
        })?;
        let root = &self.cfg.path;
        let path = root.join(&r.file);
        let err = |frame: Option<usize>, reason: String| episode_err(&path, r.index, frame, reason);
        let segments = m.segments.clone().map_err(|reason| {
            IngestError::meta(
                root.join(format!("task_info/task_{}.json", m.task)),
                format!("episode {}: {reason}", r.index),
            )
        })?;
        let h5 = H5::open(&path).map_err(|reason| err(None, reason))?;
        let timestamps = match h5.read_i64("timestamp").map_err(|r| err(None, r))? {
            Some((shape, ts)) => {
                if shape.len() != 1 {
                    return Err(err(
                        None,
                        format!("timestamp has shape {}, expected (N,)", shape_text(&shape)),
                    ));
                }
                let t0 = ts[0];
                ts.iter()
                    .map(|&t| t.wrapping_sub(t0) as f64 * 1e-9)
                    .collect::<Vec<f64>>()
            }
            None => {
                let n = frame_count(&h5, &self.state, &self.action).map_err(|r| err(None, r))?;
                (0..n).map(|i| i as f64 / self.fps).collect()
            }
        };
        let n = timestamps.len();
        let action = self.gather(&h5, "action", &self.action, n, &err)?;
        let state = self.gather(&h5, "state", &self.state, n, &err)?;
        drop(h5);

        let instruction = match &self.cfg.instruction {
            Some(t) => t.clone(),
            None if self.scene_text && !m.scene.is_empty() => {
                format!("{}\n{}", m.task_name, m.scene)
            }
            None => m.task_name.clone(),
        };
        let mut segs = Vec::new();
        for s in segments {
            if s.start_frame >= n {
                tracing::warn!(
                    "{}: episode {}: sub-task {:?} starts at frame {} after the episode's {n} \
                     frames: dropped",
                    path.display(),
                    r.index,
                    s.text,
                    s.start_frame
                );
                continue;
            }
            segs.push(Segment {
                end_frame: s.end_frame.min(n),
                ..s
            });
        }
        let ep_dir = format!("{}/{}", m.task, r.index);
        let mut videos = Vec::new();
        let vdir = root.join(format!("observations/{ep_dir}/videos"));
        for name in sorted_files(&vdir, ".mp4")? {
            videos.push(VideoStream {
                camera: name.trim_end_matches(".mp4").to_string(),
                path: format!("observations/{ep_dir}/videos/{name}"),
                time_offset: 0.0,
                fps: self.fps,
            });
        }
        let episode = Episode {
            index: r.index,
            file: path.clone(),
            timestamps,
            action,
            action_dim: self.action_dim,
            state,
            state_dim: self.state_dim,
            instructions: vec![instruction],
            frame_instruction: vec![0; n],
            segments: segs,
            videos,
        };
        episode.validate()?;
        if n as u64 != r.frames {
            return Err(err(
                None,
                format!(
                    "has {n} frames but had {} when the source was opened (file changed?)",
                    r.frames
                ),
            ));
        }
        let name = &self.cfg.name;
        inputs.push(hash_file(&path, format!("{name}/{}", r.file))?);
        let pdir = format!("parameters/{ep_dir}/camera");
        for f in sorted_files(&root.join(&pdir), ".json")? {
            let p = root.join(&pdir).join(&f);
            inputs.push(hash_file(&p, format!("{name}/{pdir}/{f}"))?);
        }
        Ok(episode)
    }
}

/// Plain files in `dir` ending in `suffix`, sorted; none if `dir` is missing.
fn sorted_files(dir: &Path, suffix: &str) -> Result<Vec<String>, IngestError> {
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(IngestError::io(dir, e)),
    };
    let mut out = Vec::new();
    for e in rd {
        let e = e.map_err(|e| IngestError::io(dir, e))?;
        let name = e.file_name().to_string_lossy().to_string();
        if name.ends_with(suffix) && e.path().is_file() {
            out.push(name);
        }
    }
    out.sort();
    Ok(out)
}

/// Frames of an episode: the length of `timestamp`, else the rows of the
/// first state entry, else of the first action entry without an index.
fn frame_count(h5: &H5, state: &[Entry], action: &[Entry]) -> Result<usize, String> {
    if let Some((shape, _)) = h5.shape("timestamp")? {
        return Ok(shape[0]);
    }
    for e in state {
        if let Some((shape, _)) = h5.shape(&e.key)? {
            return Ok(shape[0]);
        }
    }
    for e in action {
        if h5.shape(&e.index)?.is_none() {
            if let Some((shape, _)) = h5.shape(&e.key)? {
                return Ok(shape[0]);
            }
        }
    }
    Err("no timestamp and none of the mapped datasets has data: cannot tell the frame count".into())
}

/// Which row of `m` applies to each of the `n` frames.
fn frame_rows(
    h5: &H5,
    e: &Entry,
    m: &Matrix,
    n: usize,
) -> Result<Vec<usize>, (Option<usize>, String)> {
    let rows = m.rows();
    let index = h5.read_i64(&e.index).map_err(|r| (None, r))?;
    let Some((ishape, idx)) = index else {
        if rows != n {
            return Err((
                None,
                format!(
                    "{} has {rows} rows for {n} frames and there is no {} listing their frames",
                    e.key, e.index
                ),
            ));
        }
        return Ok((0..n).collect());
    };
    if ishape.len() != 1 || idx.len() != rows {
        return Err((
            None,
            format!(
                "{} has shape {} but {} has {rows} rows: one frame per row is needed",
                e.index,
                shape_text(&ishape),
                e.key
            ),
        ));
    }
    for (j, &f) in idx.iter().enumerate() {
        if f < 0 || f as usize >= n {
            return Err((
                None,
                format!("{}[{j}] = {f} is outside the episode's {n} frames", e.index),
            ));
        }
        if j > 0 && f < idx[j - 1] {
            return Err((
                Some(f as usize),
                format!(
                    "{} is not non-decreasing ([{}] = {} then [{j}] = {f})",
                    e.index,
                    j - 1,
                    idx[j - 1]
                ),
            ));
        }
    }
    // Hold the last command sent at or before each frame; the first command
    // also covers the frames before it.
    let mut out = Vec::with_capacity(n);
    let mut cur = 0usize;
    for f in 0..n {
        while cur + 1 < rows && idx[cur + 1] as usize <= f {
            cur += 1;
        }
        out.push(cur);
    }
    Ok(out)
}

impl Source for Agibot {
    fn name(&self) -> &str {
        &self.cfg.name
    }
    fn embodiment(&self) -> &str {
        &self.cfg.embodiment
    }
    fn fps(&self) -> f64 {
        self.fps
    }
    fn action_dim(&self) -> usize {
        self.action_dim
    }
    fn state_dim(&self) -> usize {
        self.state_dim
    }
    fn describe(&self) -> Value {
        let names = |table: &[Entry]| -> Vec<String> {
            table
                .iter()
                .flat_map(|e| (0..e.width).map(move |i| format!("{}.{i}", e.key)))
                .collect()
        };
        serde_json::json!({
            "name": self.cfg.name,
            "type": "agibot",
            "codebase_version": "agibot_world_raw",
            "layout": "task_info/task_<task>.json + proprio_stats/<task>/<episode>/proprio_stats.h5",
            "embodiment": self.cfg.embodiment,
            "fps": self.fps,
            "action_names": names(&self.action),
            "action_keys": self.action_table,
            "state_keys": self.state_table,
            "action_slots": self.cfg.slots.action,
            "state_slots": self.cfg.slots.state.as_ref().unwrap_or(&self.cfg.slots.action),
            "quat_order": self.quat,
            "gripper_unit": self.gripper_unit,
            "instruction": if self.scene_text { "task_name + \"\\n\" + init_scene_text" } else { "task_name" },
            "action_hold": "index frames hold the last command; frames before the first command take the first",
            "videos": "observations/<task>/<episode>/videos/<camera>.mp4",
            "camera_parameters": "parameters/<task>/<episode>/camera/*.json (hashed in provenance.inputs)",
            "tasks": self.tasks,
            "episodes": self.refs.len(),
            "frames": self.refs.iter().map(|r| r.frames).sum::<u64>(),
        })
    }
    fn meta_inputs(&self) -> Result<Vec<InputFile>, IngestError> {
        crate::source::meta_inputs_of(&self.cfg.name, &self.cfg.path, &self.meta_files)
    }
    fn episodes(&self) -> &[EpisodeRef] {
        &self.refs
    }
    fn read(
        &self,
        episodes: &[EpisodeRef],
        inputs: &mut Vec<InputFile>,
        sink: &mut dyn FnMut(Episode) -> Result<(), IngestError>,
    ) -> Result<(), IngestError> {
        for r in episodes {
            let ep = self.read_episode(r, inputs)?;
            sink(ep)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_parse_and_reject_bad_entries() {
        let v: Value = serde_json::from_str(
            r#"{"label_info": {"action_config": [
                {"start_frame": 0, "end_frame": 10, "action_text": "reach", "skill": "Reach"},
                {"start_frame": 10, "end_frame": 25, "action_text": "grasp"}]}}"#,
        )
        .unwrap();
        let s = segments(&v).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!((s[0].start_frame, s[0].end_frame), (0, 10));
        assert_eq!(s[0].skill.as_deref(), Some("Reach"));
        assert_eq!(s[1].skill, None);
        let v: Value = serde_json::from_str(
            r#"{"label_info": {"action_config": [
                {"start_frame": 5, "end_frame": 5, "action_text": "x"}]}}"#,
        )
        .unwrap();
        let e = segments(&v).unwrap_err();
        assert!(e.contains("action_config[0].end_frame"), "{e}");
        assert!(segments(&serde_json::json!({})).unwrap().is_empty());
    }
}
