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
//! parameters/<task>/<episode>/[parameters/]camera/<cam>_{intrinsic,extrinsic}_params*.json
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
//! # Commands and their index datasets
//!
//! An action entry is read through its index dataset when one exists and is
//! non-empty (`index` beside the key, e.g. `action/joint/index`, or the
//! entry's `index`). The index lists, in non-decreasing order, the frames at
//! which a command was present. Two layouts exist, told apart by the row
//! count:
//!
//! * **sparse** (rows = index entries, the documented layout): row `j` is
//!   the command sent at frame `index[j]`;
//! * **full-length** (rows = frames, index shorter, as AgiBot World Beta
//!   writes `action/joint` and `action/end`): row `f` belongs to frame `f`,
//!   and only the rows of the frames the index lists hold real commands.
//!
//! Either way a frame takes **the last command at or before it**, and frames
//! before the first command take the first command; the rows of frames
//! without a command (in the full-length layout: zeros, or whatever the
//! recorder left) are never read. Frames that take a command of another
//! frame are *held rows*, counted per dataset in the manifest
//! (`read_counts.held_rows`). Repeated frames in the index: the later row
//! wins. Index entries at or past the episode end (the aligned-joints
//! release has one `= N`) are dropped, with their rows in the sparse layout,
//! with one warning per file and dataset, and counted in
//! `read_counts.index_past_end`; a negative or decreasing index fails the
//! episode.
//!
//! # Separate or combined effectors
//!
//! Alpha writes both grippers as one `*/effector/<field>` (N, 2), Beta as
//! `*/left_effector/<field>` and `*/right_effector/<field>` (N, 1) each,
//! every one with its own index. An entry naming one form reads the other
//! when its own key is missing or empty: `effector` is left then right
//! concatenated (each half from its own file dataset and index), and
//! `left_effector` / `right_effector` are the first / second half of
//! `effector`.
//!
//! # Time, rate and video
//!
//! `timestamp` (int64 or uint64 nanoseconds) gives the frame times, relative
//! to the first frame; without it, times are `frame / fps`. The episode has
//! as many frames as `timestamp` has values (without it: the rows of the
//! first state entry). Values may be float32 or float64. The files record
//! no control rate, so without `fps` in the config the rate is 1 / the
//! median step between consecutive timestamps over every selected episode
//! (steps at 0.1 us resolution), and the manifest records it with the jitter
//! (`rate`: min, 1st and 99th percentile, max step); a configured `fps` is
//! used as given (with a warning when it is more than 5 % off the median).
//! Every `*.mp4` under `observations/<task>/<episode>/videos` is one video
//! stream (`camera` = file stem, time offset 0, `fps` = the rate): a chunk's
//! `frame_index` is `round(timestamp * fps)`. The camera parameter JSONs of
//! each episode read (in `camera/` or Beta's `parameters/camera/`, see
//! [`camera`]) are hashed into the provenance inputs next to its HDF5 file.

pub mod camera;
pub mod options;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;
use shards::InputFile;

use crate::formats::hdf5::{episode_err, hash_file, shape_text, Matrix, H5};
use crate::sources::read_json;
use crate::sources::SourceInfo;
use crate::sources::{add_count, Episode, EpisodeRef, ReadCounts, Segment, Source, VideoStream};
use crate::{IngestError, SourceConfig};
use options::{KeySlots, QuatOrder};

/// The rate assumed when neither the config nor the files give one.
const DEFAULT_FPS: f64 = 30.0;
/// A configured rate further than this (relative) from the timestamps' warns.
const RATE_TOLERANCE: f64 = 0.05;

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
    rate: Value,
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

fn entries(name: &str, what: &str, table: &[KeySlots]) -> Result<Vec<Entry>, IngestError> {
    table
        .iter()
        .enumerate()
        .map(|(j, e)| {
            let width = records::slots::resolve(&e.slots)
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
        let selected = super::select_episodes(cfg, &meta, root)?;
        let mut refs = Vec::with_capacity(selected.len());
        let mut steps = StepHistogram::default();
        for (id, m) in &selected {
            let file = Self::rel(m.task, *id);
            // Planning only: an unreadable file is planned with 0 frames and
            // its unit reports the precise reason.
            let frames = H5::open(&root.join(&file))
                .and_then(|h| {
                    steps.add(&h)?;
                    frame_count(&h, &state, &action)
                })
                .unwrap_or(0);
            refs.push(EpisodeRef {
                index: *id,
                frames: frames as u64,
                file,
            });
        }
        let (fps, rate) = control_rate(cfg, &steps);
        Ok(Agibot {
            cfg: cfg.clone(),
            fps,
            rate,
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
        counts: &mut ReadCounts,
        err: &dyn Fn(Option<usize>, String) -> IngestError,
    ) -> Result<Vec<f32>, IngestError> {
        let dim: usize = table.iter().map(|e| e.width).sum();
        let mut out = vec![0f32; n * dim];
        let mut col = 0;
        for (j, e) in table.iter().enumerate() {
            let field = format!("sources.{}.agibot.{what}[{j}]", self.cfg.name);
            let vals = read_entry(h5, e, n, &field, counts).map_err(|(f, r)| err(f, r))?;
            for f in 0..n {
                out[f * dim + col..f * dim + col + e.width]
                    .copy_from_slice(&vals[f * e.width..(f + 1) * e.width]);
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
        let timestamps = match read_timestamps(&h5).map_err(|r| err(None, r))? {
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
        let mut counts = ReadCounts::new();
        let action = self.gather(&h5, "action", &self.action, n, &mut counts, &err)?;
        let state = self.gather(&h5, "state", &self.state, n, &mut counts, &err)?;
        drop(h5);
        for (key, k) in counts.get(PAST_END).into_iter().flatten() {
            if crate::once::first_time(format!("{}#{key}", path.display())) {
                tracing::warn!(
                    "{}: episode {}: {k} entries of {key} are at or past the episode's {n} \
                     frames: dropped (counted in the manifest's read_counts.{PAST_END})",
                    path.display(),
                    r.index
                );
            }
        }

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
                recorded: Vec::new(),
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
            counts,
            timing: Vec::new(),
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
        for pdir in camera::parameter_dirs(&ep_dir) {
            for f in sorted_files(&root.join(&pdir), ".json")? {
                let p = root.join(&pdir).join(&f);
                inputs.push(hash_file(&p, format!("{name}/{pdir}/{f}"))?);
            }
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

/// `timestamp` as nanoseconds (int64 or uint64), checked to be 1-D.
fn read_timestamps(h5: &H5) -> Result<Option<crate::formats::hdf5::Ints>, String> {
    let Some((shape, ts)) = h5.read_i64("timestamp")? else {
        return Ok(None);
    };
    if shape.len() != 1 {
        return Err(format!(
            "timestamp has shape {}, expected (N,)",
            shape_text(&shape)
        ));
    }
    Ok(Some((shape, ts)))
}

/// Counts category of frames that take a command of another frame.
const HELD: &str = "held_rows";
/// Counts category of index entries at or past the episode end.
const PAST_END: &str = "index_past_end";

type ReadErr = (Option<usize>, String);

/// Per-frame values (n x e.width) of one entry, reading the other effector
/// form when the entry's own key is missing or empty (module docs).
fn read_entry(
    h5: &H5,
    e: &Entry,
    n: usize,
    field: &str,
    counts: &mut ReadCounts,
) -> Result<Vec<f32>, ReadErr> {
    if let Some(m) = h5.read_f64(&e.key).map_err(|r| (None, r))? {
        return read_matrix(h5, &e.key, &e.index, &m, e.width, n, field, counts);
    }
    let missing = || {
        (
            None,
            format!(
                "{} is missing or empty (shape (0,)), but {field} maps it",
                e.key
            ),
        )
    };
    if e.key.contains("/effector/") {
        let halves = ["left_effector", "right_effector"]
            .map(|side| e.key.replacen("/effector/", &format!("/{side}/"), 1));
        if !e.width.is_multiple_of(2) || halves.iter().any(|k| !matches!(h5.shape(k), Ok(Some(_))))
        {
            return Err(missing());
        }
        let w = e.width / 2;
        let mut parts = Vec::new();
        for key in &halves {
            let m = h5
                .read_f64(key)
                .map_err(|r| (None, r))?
                .ok_or_else(missing)?;
            parts.push(read_matrix(
                h5,
                key,
                &index_beside(key),
                &m,
                w,
                n,
                field,
                counts,
            )?);
        }
        let mut out = Vec::with_capacity(n * e.width);
        for f in 0..n {
            for p in &parts {
                out.extend_from_slice(&p[f * w..(f + 1) * w]);
            }
        }
        return Ok(out);
    }
    for (side, half) in [("/left_effector/", 0), ("/right_effector/", 1)] {
        if !e.key.contains(side) {
            continue;
        }
        let key = e.key.replacen(side, "/effector/", 1);
        let Some(m) = h5.read_f64(&key).map_err(|r| (None, r))? else {
            return Err(missing());
        };
        let w = e.width;
        let both = read_matrix(h5, &key, &index_beside(&key), &m, 2 * w, n, field, counts)?;
        return Ok((0..n)
            .flat_map(|f| {
                both[(2 * f + half) * w..(2 * f + half + 1) * w]
                    .iter()
                    .copied()
            })
            .collect());
    }
    Err(missing())
}

fn index_beside(key: &str) -> String {
    match key.rsplit_once('/') {
        Some((parent, _)) => format!("{parent}/index"),
        None => "index".to_string(),
    }
}

/// Per-frame values (n x width) of one dataset read through its index.
#[allow(clippy::too_many_arguments)]
fn read_matrix(
    h5: &H5,
    key: &str,
    index: &str,
    m: &Matrix,
    width: usize,
    n: usize,
    field: &str,
    counts: &mut ReadCounts,
) -> Result<Vec<f32>, ReadErr> {
    if m.width() != width {
        return Err((
            None,
            format!(
                "{key} has shape {} ({} values per frame) but {field} maps {width} slots{}",
                shape_text(&m.shape),
                m.width(),
                records::slots::unmapped_dims(width, m.width(), &[]),
            ),
        ));
    }
    let map = frame_rows(h5, key, index, m.rows(), n)?;
    if map.indexed {
        add_count(counts, HELD, key, map.held);
    }
    if map.past_end > 0 {
        add_count(counts, PAST_END, index, map.past_end);
    }
    let mut out = Vec::with_capacity(n * width);
    for (f, &r) in map.rows.iter().enumerate() {
        let row = m.row(r);
        if let Some(c) = row.iter().position(|v| !v.is_finite()) {
            return Err((Some(f), format!("{key} row {r} value {c} is {}", row[c])));
        }
        out.extend(row.iter().map(|&v| v as f32));
    }
    Ok(out)
}

/// Which row of a dataset applies to each frame.
#[derive(Debug, PartialEq)]
struct RowMap {
    rows: Vec<usize>,
    /// Read through an index (else one row per frame).
    indexed: bool,
    /// Frames that take a command of another frame.
    held: u64,
    /// Index entries at or past the episode end (dropped).
    past_end: u64,
}

/// The row of each of the `n` frames for a dataset of `rows` rows, from its
/// index dataset if there is one (module docs: sparse and full-length
/// layouts, hold rule, entries past the end).
fn frame_rows(h5: &H5, key: &str, index: &str, rows: usize, n: usize) -> Result<RowMap, ReadErr> {
    let Some((ishape, idx)) = h5.read_i64(index).map_err(|r| (None, r))? else {
        if rows != n {
            return Err((
                None,
                format!(
                    "{key} has {rows} rows for {n} frames and there is no {index} listing their frames"
                ),
            ));
        }
        return Ok(RowMap {
            rows: (0..n).collect(),
            indexed: false,
            held: 0,
            past_end: 0,
        });
    };
    if ishape.len() != 1 {
        return Err((
            None,
            format!("{index} has shape {}, expected (N,)", shape_text(&ishape)),
        ));
    }
    hold_rows(&idx, rows, n).map_err(|r| (None, format!("{index}{r}")))
}

/// The hold rule on an index `idx` of a dataset with `rows` rows over `n`
/// frames (errors start with what follows the index name).
fn hold_rows(idx: &[i64], rows: usize, n: usize) -> Result<RowMap, String> {
    for (j, &f) in idx.iter().enumerate() {
        if f < 0 {
            return Err(format!("[{j}] = {f} is negative"));
        }
        if j > 0 && f < idx[j - 1] {
            return Err(format!(
                " is not non-decreasing ([{}] = {} then [{j}] = {f})",
                j - 1,
                idx[j - 1]
            ));
        }
    }
    let inside = idx.partition_point(|&f| (f as usize) < n);
    let sparse = rows == idx.len();
    if !sparse && rows != n {
        return Err(format!(
            " has {} entries but the dataset it indexes has {rows} rows: expected one row per \
             entry ({}) or one per frame ({n})",
            idx.len(),
            idx.len()
        ));
    }
    if inside == 0 {
        return Err(format!(
            " has no entry inside the episode's {n} frames (first: {})",
            idx.first().map_or("none".to_string(), |f| f.to_string())
        ));
    }
    let frames = &idx[..inside];
    let mut out = Vec::with_capacity(n);
    let mut k = 0usize;
    for f in 0..n {
        while k + 1 < inside && frames[k + 1] as usize <= f {
            k += 1;
        }
        out.push(if sparse { k } else { frames[k] as usize });
    }
    let mut distinct = frames.to_vec();
    distinct.dedup();
    Ok(RowMap {
        rows: out,
        indexed: true,
        held: (n - distinct.len()) as u64,
        past_end: (idx.len() - inside) as u64,
    })
}

/// Steps between consecutive timestamps of every episode read at open, in
/// units of 100 ns (bounded memory: one bucket per distinct 0.1 us; real
/// steps of 25-38 ms fill at most 130,000).
#[derive(Debug, Default)]
struct StepHistogram {
    ticks: BTreeMap<i64, u64>,
    steps: u64,
}

/// Nanoseconds per histogram tick.
const TICK_NS: i64 = 100;

impl StepHistogram {
    fn add(&mut self, h5: &H5) -> Result<(), String> {
        if let Some((_, ts)) = read_timestamps(h5)? {
            for w in ts.windows(2) {
                let d = w[1].wrapping_sub(w[0]);
                if d > 0 {
                    *self.ticks.entry((d + TICK_NS / 2) / TICK_NS).or_insert(0) += 1;
                    self.steps += 1;
                }
            }
        }
        Ok(())
    }

    /// The step (seconds) at quantile `q` (nearest rank).
    fn quantile(&self, q: f64) -> f64 {
        let rank = ((self.steps - 1) as f64 * q).round() as u64;
        let mut seen = 0;
        for (&t, &c) in &self.ticks {
            seen += c;
            if rank < seen {
                return (t * TICK_NS) as f64 / 1e9;
            }
        }
        f64::NAN
    }
}

/// The control rate and its manifest record: the config's `fps`, else 1 /
/// the median timestamp step, else the default.
fn control_rate(cfg: &SourceConfig, steps: &StepHistogram) -> (f64, Value) {
    let measured = (steps.steps > 0).then(|| {
        let median = steps.quantile(0.5);
        serde_json::json!({
            "hz": 1.0 / median,
            "median_step_s": median,
            "steps": steps.steps,
            "min_step_s": steps.quantile(0.0),
            "p01_step_s": steps.quantile(0.01),
            "p99_step_s": steps.quantile(0.99),
            "max_step_s": steps.quantile(1.0),
        })
    });
    let ms = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN) * 1e3;
    if let Some(m) = &measured {
        tracing::info!(
            "{}: timestamps give {:.3} Hz (median step {:.3} ms over {} steps; steps {:.1}-{:.1} ms, \
             1-99 % {:.1}-{:.1} ms)",
            cfg.name,
            m["hz"].as_f64().unwrap_or(f64::NAN),
            ms(m, "median_step_s"),
            steps.steps,
            ms(m, "min_step_s"),
            ms(m, "max_step_s"),
            ms(m, "p01_step_s"),
            ms(m, "p99_step_s"),
        );
    }
    match (cfg.fps, measured) {
        (Some(fps), m) => {
            if let Some(hz) = m.as_ref().and_then(|m| m["hz"].as_f64()) {
                if (fps - hz).abs() > RATE_TOLERANCE * hz {
                    tracing::warn!(
                        "{}: fps = {fps} is configured but the timestamps step at {hz:.3} Hz \
                         (median): chunks use {fps}",
                        cfg.name
                    );
                }
            }
            (
                fps,
                serde_json::json!({"from": "config", "hz": fps, "timestamps": m}),
            )
        }
        (None, Some(mut m)) => {
            let hz = m["hz"].as_f64().expect("set above");
            m["from"] = Value::from("timestamps (median step)");
            (hz, m)
        }
        (None, None) => {
            tracing::warn!(
                "{}: no timestamps in the selected episodes and no fps configured: {DEFAULT_FPS} Hz \
                 assumed",
                cfg.name
            );
            (
                DEFAULT_FPS,
                serde_json::json!({"from": "default", "hz": DEFAULT_FPS}),
            )
        }
    }
}

impl Source for Agibot {
    fn info(&self) -> SourceInfo<'_> {
        SourceInfo {
            cfg: &self.cfg,
            fps: self.fps,
            action_dim: self.action_dim,
            state_dim: self.state_dim,
        }
    }
    fn describe(&self) -> Value {
        let names = |table: &[Entry]| -> Vec<String> {
            table
                .iter()
                .flat_map(|e| (0..e.width).map(move |i| format!("{}.{i}", e.key)))
                .collect()
        };
        self.info().describe(
            "agibot",
            Some(&self.refs),
            serde_json::json!({
            "codebase_version": "agibot_world_raw",
            "layout": "task_info/task_<task>.json + proprio_stats/<task>/<episode>/proprio_stats.h5",
            "action_names": names(&self.action),
            "action_keys": self.action_table,
            "state_keys": self.state_table,
            "quat_order": self.quat,
            "gripper_unit": self.gripper_unit,
            "instruction": if self.scene_text { "task_name + \"\\n\" + init_scene_text" } else { "task_name" },
            "rate": self.rate,
            "action_hold": "each frame takes the last command at or before it (frames before the first command take the first); index entries past the end are dropped",
            "index_layouts": "sparse (rows = index entries: row j at frame index[j]) or full-length (rows = frames: only the rows of index frames are commands)",
            "effectors": "*/effector/* and */{left,right}_effector/* read each other when missing (left = first half)",
            "videos": "observations/<task>/<episode>/videos/<camera>.mp4",
            "camera_parameters": "parameters/<task>/<episode>/[parameters/]camera/*.json (hashed in provenance.inputs)",
            "tasks": self.tasks,
        }),
        )
    }
    fn meta_inputs(&self) -> Result<Vec<InputFile>, IngestError> {
        crate::sources::meta_inputs_of(&self.cfg.name, &self.cfg.path, &self.meta_files)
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
    fn hold_rule_on_sparse_and_full_length_layouts() {
        // Sparse: 3 rows sent at frames 2, 2, 5 of 7; the later row of a
        // repeated frame wins; frames 0-1 take the first command.
        let m = hold_rows(&[2, 2, 5], 3, 7).unwrap();
        assert_eq!(m.rows, [0, 0, 1, 1, 1, 2, 2]);
        assert_eq!((m.held, m.past_end), (5, 0));
        // Full length: 7 rows, commands at frames 2 and 5 only.
        let m = hold_rows(&[2, 5], 7, 7).unwrap();
        assert_eq!(m.rows, [2, 2, 2, 2, 2, 5, 5]);
        assert_eq!((m.held, m.past_end), (5, 0));
        // An entry past the end: dropped and counted (and its row, sparse).
        let m = hold_rows(&[1, 2, 3, 4], 4, 4).unwrap();
        assert_eq!(m.rows, [0, 0, 1, 2]);
        assert_eq!((m.held, m.past_end), (1, 1));
        let m = hold_rows(&[1, 2, 3, 4], 5, 4).unwrap_err();
        assert!(
            m.contains("has 4 entries but the dataset it indexes has 5 rows"),
            "{m}"
        );
        assert!(hold_rows(&[3, 1], 2, 4)
            .unwrap_err()
            .contains("non-decreasing"));
        assert!(hold_rows(&[-1, 1], 2, 4)
            .unwrap_err()
            .contains("[0] = -1 is negative"));
        assert!(hold_rows(&[4, 5], 2, 4)
            .unwrap_err()
            .contains("no entry inside"));
    }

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
