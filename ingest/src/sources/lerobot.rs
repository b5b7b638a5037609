//! LeRobot datasets, v2.0/v2.1 (one parquet per episode, JSONL metadata) and
//! v3.0 (many episodes per parquet file, parquet metadata).
//!
//! Everything the reader needs to plan comes from `meta/`: episode lengths,
//! task strings, file locations. Data files are read whole (they are bounded
//! by LeRobot's own file-size limits), hashed for provenance in the same pass,
//! and routed row by row to the requested episodes by the `episode_index`
//! column, so v2 and v3 share one data path.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value;
use shards::InputFile;

use crate::config::config_err;
use crate::formats::columns::{column, push_f64, push_i64, push_matrix, string_lists, strings};
use crate::sources::read_json;
use crate::sources::SourceInfo;
use crate::sources::{Episode, EpisodeRef, Source, VideoStream};
use crate::{IngestError, SourceConfig};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Version {
    V2,
    V3,
}

#[derive(Debug, Clone)]
struct EpisodeMeta {
    length: u64,
    tasks: Vec<String>,
    data_file: String,
    videos: Vec<VideoStream>,
}

pub struct LeRobot {
    cfg: SourceConfig,
    version: Version,
    codebase_version: String,
    fps: f64,
    action_dim: usize,
    state_dim: usize,
    action_names: Vec<String>,
    tasks: BTreeMap<i64, String>,
    meta: BTreeMap<i64, EpisodeMeta>,
    refs: Vec<EpisodeRef>,
    meta_files: Vec<PathBuf>,
    /// Video references of the selected episodes whose file does not exist.
    missing_videos: Option<Value>,
    /// `meta/info.json`'s totals against the episode metadata.
    declared: Vec<super::DeclaredCount>,
}

/// Expand a LeRobot path template (`{episode_index:06d}`, `{video_key}`).
pub(crate) fn format_template(template: &str, vars: &[(&str, Value)]) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("unclosed '{{' in template {template:?}"))?
            + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = vars
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| format!("template {template:?} uses unknown field {name:?}"))?;
        match (value, spec) {
            (Value::String(s), "") => out.push_str(s),
            (Value::Number(n), spec) => {
                let v = n
                    .as_i64()
                    .ok_or_else(|| format!("field {name:?} is not an integer"))?;
                let width = spec
                    .strip_prefix('0')
                    .and_then(|s| s.strip_suffix('d'))
                    .map(|w| w.parse::<usize>())
                    .transpose()
                    .map_err(|_| format!("unsupported format spec {spec:?} in {template:?}"))?;
                match (width, spec) {
                    (Some(w), _) => out.push_str(&format!("{v:0w$}")),
                    (None, "") | (None, "d") => out.push_str(&v.to_string()),
                    _ => return Err(format!("unsupported format spec {spec:?} in {template:?}")),
                }
            }
            _ => return Err(format!("field {name:?} cannot be formatted with {spec:?}")),
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// `names` in info.json may be a list, a list of lists, or {"motors": [...]}.
fn flatten_names(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::String(s) => out.push(s.clone()),
        Value::Array(a) => a.iter().for_each(|x| flatten_names(x, out)),
        Value::Object(o) => o.values().for_each(|x| flatten_names(x, out)),
        _ => {}
    }
}

struct Feature {
    dim: usize,
    names: Vec<String>,
}

fn feature(info: &Value, key: &str, path: &Path) -> Result<Option<Feature>, IngestError> {
    let Some(f) = info.get("features").and_then(|f| f.get(key)) else {
        return Ok(None);
    };
    let shape = f
        .get("shape")
        .and_then(|s| s.as_array())
        .ok_or_else(|| IngestError::meta(path, format!("features.{key}.shape is missing")))?;
    let mut dim = 1usize;
    for s in shape {
        dim *= s.as_u64().ok_or_else(|| {
            IngestError::meta(
                path,
                format!("features.{key}.shape is not a list of integers"),
            )
        })? as usize;
    }
    let mut names = Vec::new();
    if let Some(n) = f.get("names") {
        flatten_names(n, &mut names);
    }
    Ok(Some(Feature { dim, names }))
}

fn parquet_batches(path: &Path, bytes: bytes::Bytes) -> Result<Vec<RecordBatch>, IngestError> {
    let reader = ParquetRecordBatchReaderBuilder::try_new(bytes)
        .and_then(|b| b.with_batch_size(8192).build())
        .map_err(|e| IngestError::Parquet {
            path: path.to_path_buf(),
            source: e,
        })?;
    reader
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| IngestError::meta(path, format!("arrow: {e}")))
}

fn read_parquet_file(path: &Path) -> Result<Vec<RecordBatch>, IngestError> {
    let bytes = std::fs::read(path).map_err(|e| IngestError::io(path, e))?;
    parquet_batches(path, bytes.into())
}

impl LeRobot {
    pub fn open(cfg: &SourceConfig) -> Result<Self, IngestError> {
        let root = &cfg.path;
        let info_path = root.join("meta/info.json");
        let info = read_json(&info_path)?;
        let codebase_version = info
            .get("codebase_version")
            .and_then(|v| v.as_str())
            .ok_or_else(|| IngestError::meta(&info_path, "codebase_version is missing"))?
            .to_string();
        let version = match codebase_version.as_str() {
            "v2.0" | "v2.1" => Version::V2,
            "v3.0" => Version::V3,
            other => {
                return Err(IngestError::meta(
                    &info_path,
                    format!("codebase_version {other:?} is not supported (v2.0, v2.1, v3.0 are)"),
                ))
            }
        };
        let fps = info
            .get("fps")
            .and_then(|v| v.as_f64())
            .filter(|f| *f > 0.0 && f.is_finite())
            .ok_or_else(|| {
                IngestError::meta(&info_path, "fps is missing or not a positive number")
            })?;
        let action = feature(&info, &cfg.columns.action, &info_path)?.ok_or_else(|| {
            IngestError::meta(
                &info_path,
                format!(
                    "features has no {:?} (sources.columns.action)",
                    cfg.columns.action
                ),
            )
        })?;
        let state = if cfg.columns.state.is_empty() {
            None
        } else {
            feature(&info, &cfg.columns.state, &info_path)?
        };
        super::check_slot_width(
            cfg,
            "action",
            &cfg.slots.action,
            &super::DataWidth {
                dim: action.dim,
                what: format!("{:?}", cfg.columns.action),
                place: format!(" ({})", info_path.display()),
                names: &action.names,
            },
        )?;
        let state_dim = state.as_ref().map_or(0, |s| s.dim);
        let state_map = cfg.slots.state.as_ref().unwrap_or(&cfg.slots.action);
        if let Some(state) = state.as_ref().filter(|s| s.dim > 0) {
            super::check_slot_width(
                cfg,
                "state",
                state_map,
                &super::DataWidth {
                    dim: state.dim,
                    what: format!("{:?}", cfg.columns.state),
                    place: String::new(),
                    names: &state.names,
                },
            )?;
        }
        let cameras: Vec<String> = info
            .get("features")
            .and_then(|f| f.as_object())
            .map(|f| {
                f.iter()
                    .filter(|(_, v)| v.get("dtype").and_then(|d| d.as_str()) == Some("video"))
                    .map(|(k, _)| k.clone())
                    .collect()
            })
            .unwrap_or_default();
        let data_path = info
            .get("data_path")
            .and_then(|v| v.as_str())
            .ok_or_else(|| IngestError::meta(&info_path, "data_path is missing"))?
            .to_string();
        let video_path = match &cfg.video_path {
            Some(v) => Some(v.clone()),
            None => info
                .get("video_path")
                .and_then(|v| v.as_str())
                .map(String::from),
        };
        let chunks_size = info
            .get("chunks_size")
            .and_then(|v| v.as_i64())
            .unwrap_or(1000)
            .max(1);

        let mut meta_files = vec![info_path.clone()];
        let (tasks, meta) = match version {
            Version::V2 => Self::v2_meta(
                root,
                &data_path,
                video_path.as_deref(),
                &cameras,
                chunks_size,
                fps,
                &mut meta_files,
            )?,
            Version::V3 => Self::v3_meta(
                root,
                &data_path,
                video_path.as_deref(),
                &cameras,
                fps,
                &mut meta_files,
            )?,
        };
        let refs: Vec<EpisodeRef> = super::select_episodes(cfg, &meta, root)?
            .into_iter()
            .map(|(index, m)| EpisodeRef {
                index,
                frames: m.length,
                file: m.data_file,
            })
            .collect();
        let selected: Vec<i64> = refs.iter().map(|r| r.index).collect();
        let missing_videos =
            check_videos(cfg, &info_path, video_path.as_deref(), &selected, &meta)?;
        let declared = declared_totals(&info, &info_path, root, &meta);
        Ok(LeRobot {
            cfg: cfg.clone(),
            version,
            codebase_version,
            fps,
            action_dim: action.dim,
            state_dim,
            action_names: action.names,
            tasks,
            meta,
            refs,
            meta_files,
            missing_videos,
            declared,
        })
    }

    #[allow(clippy::type_complexity)]
    fn v2_meta(
        root: &Path,
        data_path: &str,
        video_path: Option<&str>,
        cameras: &[String],
        chunks_size: i64,
        fps: f64,
        meta_files: &mut Vec<PathBuf>,
    ) -> Result<(BTreeMap<i64, String>, BTreeMap<i64, EpisodeMeta>), IngestError> {
        let mut tasks = BTreeMap::new();
        let tasks_path = root.join("meta/tasks.jsonl");
        if tasks_path.exists() {
            let text = std::fs::read_to_string(&tasks_path)
                .map_err(|e| IngestError::io(&tasks_path, e))?;
            for (i, line) in text
                .lines()
                .enumerate()
                .filter(|(_, l)| !l.trim().is_empty())
            {
                let v: Value = serde_json::from_str(line).map_err(|e| {
                    IngestError::meta(&tasks_path, format!("line {}: malformed JSON: {e}", i + 1))
                })?;
                match (
                    v.get("task_index").and_then(|x| x.as_i64()),
                    v.get("task").and_then(|x| x.as_str()),
                ) {
                    (Some(idx), Some(t)) => {
                        tasks.insert(idx, t.to_string());
                    }
                    _ => {
                        return Err(IngestError::meta(
                            &tasks_path,
                            format!("line {}: needs task_index and task", i + 1),
                        ))
                    }
                }
            }
            meta_files.push(tasks_path);
        }
        let ep_path = root.join("meta/episodes.jsonl");
        let text = std::fs::read_to_string(&ep_path).map_err(|e| IngestError::io(&ep_path, e))?;
        let mut meta = BTreeMap::new();
        for (i, line) in text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
        {
            let v: Value = serde_json::from_str(line).map_err(|e| {
                IngestError::meta(&ep_path, format!("line {}: malformed JSON: {e}", i + 1))
            })?;
            let idx = v
                .get("episode_index")
                .and_then(|x| x.as_i64())
                .ok_or_else(|| {
                    IngestError::meta(&ep_path, format!("line {}: episode_index missing", i + 1))
                })?;
            let length = v.get("length").and_then(|x| x.as_u64()).ok_or_else(|| {
                IngestError::meta(&ep_path, format!("line {}: length missing", i + 1))
            })?;
            let ep_tasks: Vec<String> = v
                .get("tasks")
                .and_then(|t| t.as_array())
                .map(|a| {
                    a.iter()
                        .filter_map(|x| x.as_str().map(String::from))
                        .collect()
                })
                .unwrap_or_default();
            let chunk = idx / chunks_size;
            let vars = |key: &str| {
                vec![
                    ("episode_chunk", Value::from(chunk)),
                    ("episode_index", Value::from(idx)),
                    ("video_key", Value::from(key)),
                ]
            };
            let data_file = format_template(data_path, &vars(""))
                .map_err(|r| IngestError::meta(root.join("meta/info.json"), r))?;
            let mut videos = Vec::new();
            if let Some(vp) = video_path {
                for cam in cameras {
                    let path = format_template(vp, &vars(cam))
                        .map_err(|r| IngestError::meta(root.join("meta/info.json"), r))?;
                    videos.push(VideoStream {
                        camera: cam.clone(),
                        path,
                        time_offset: 0.0,
                        fps,
                        recorded: Vec::new(),
                    });
                }
            }
            if meta
                .insert(
                    idx,
                    EpisodeMeta {
                        length,
                        tasks: ep_tasks,
                        data_file,
                        videos,
                    },
                )
                .is_some()
            {
                return Err(IngestError::meta(
                    &ep_path,
                    format!("line {}: episode {idx} listed twice", i + 1),
                ));
            }
        }
        meta_files.push(ep_path);
        Ok((tasks, meta))
    }

    #[allow(clippy::type_complexity)]
    fn v3_meta(
        root: &Path,
        data_path: &str,
        video_path: Option<&str>,
        cameras: &[String],
        fps: f64,
        meta_files: &mut Vec<PathBuf>,
    ) -> Result<(BTreeMap<i64, String>, BTreeMap<i64, EpisodeMeta>), IngestError> {
        let tasks_path = root.join("meta/tasks.parquet");
        let mut tasks = BTreeMap::new();
        for b in read_parquet_file(&tasks_path)? {
            let m = |r: String| IngestError::meta(&tasks_path, r);
            let mut idx = Vec::new();
            push_i64(column(&b, "task_index").map_err(m)?, "task_index", &mut idx).map_err(m)?;
            // pandas writes the task strings as the frame index.
            let col = if b.column_by_name("task").is_some() {
                "task"
            } else {
                "__index_level_0__"
            };
            let text = strings(column(&b, col).map_err(m)?, col).map_err(m)?;
            tasks.extend(idx.into_iter().zip(text));
        }
        meta_files.push(tasks_path);

        let ep_dir = root.join("meta/episodes");
        let mut files = Vec::new();
        let chunk_dirs = std::fs::read_dir(&ep_dir).map_err(|e| IngestError::io(&ep_dir, e))?;
        for d in chunk_dirs {
            let d = d.map_err(|e| IngestError::io(&ep_dir, e))?.path();
            if d.is_dir() {
                for f in std::fs::read_dir(&d).map_err(|e| IngestError::io(&d, e))? {
                    let f = f.map_err(|e| IngestError::io(&d, e))?.path();
                    if f.extension().is_some_and(|x| x == "parquet") {
                        files.push(f);
                    }
                }
            }
        }
        files.sort();
        if files.is_empty() {
            return Err(IngestError::meta(
                &ep_dir,
                "no episode metadata parquet files",
            ));
        }
        let mut meta = BTreeMap::new();
        for path in files {
            for b in read_parquet_file(&path)? {
                let m = |r: String| IngestError::meta(&path, r);
                let ints = |name: &str| -> Result<Vec<i64>, IngestError> {
                    let mut v = Vec::new();
                    push_i64(column(&b, name).map_err(m)?, name, &mut v).map_err(m)?;
                    Ok(v)
                };
                let idx = ints("episode_index")?;
                let length = ints("length")?;
                let chunk = ints("data/chunk_index")?;
                let file = ints("data/file_index")?;
                let ep_tasks = string_lists(column(&b, "tasks").map_err(m)?, "tasks").map_err(m)?;
                let mut cams = Vec::new();
                for cam in cameras {
                    let c = ints(&format!("videos/{cam}/chunk_index"))?;
                    let f = ints(&format!("videos/{cam}/file_index"))?;
                    let mut from = Vec::new();
                    let name = format!("videos/{cam}/from_timestamp");
                    push_f64(column(&b, &name).map_err(m)?, &name, &mut from).map_err(m)?;
                    cams.push((cam, c, f, from));
                }
                for row in 0..idx.len() {
                    let data_file = format_template(
                        data_path,
                        &[
                            ("chunk_index", Value::from(chunk[row])),
                            ("file_index", Value::from(file[row])),
                        ],
                    )
                    .map_err(|r| IngestError::meta(root.join("meta/info.json"), r))?;
                    let mut videos = Vec::new();
                    if let Some(vp) = video_path {
                        for (cam, c, f, from) in &cams {
                            let path = format_template(
                                vp,
                                &[
                                    ("video_key", Value::from(cam.as_str())),
                                    ("chunk_index", Value::from(c[row])),
                                    ("file_index", Value::from(f[row])),
                                ],
                            )
                            .map_err(|r| IngestError::meta(root.join("meta/info.json"), r))?;
                            videos.push(VideoStream {
                                camera: cam.to_string(),
                                path,
                                time_offset: from[row],
                                fps,
                                recorded: Vec::new(),
                            });
                        }
                    }
                    let len = u64::try_from(length[row]).map_err(|_| {
                        IngestError::meta(&path, format!("episode {}: negative length", idx[row]))
                    })?;
                    if meta
                        .insert(
                            idx[row],
                            EpisodeMeta {
                                length: len,
                                tasks: ep_tasks[row].clone(),
                                data_file,
                                videos,
                            },
                        )
                        .is_some()
                    {
                        return Err(IngestError::meta(
                            &path,
                            format!("episode {} listed twice", idx[row]),
                        ));
                    }
                }
            }
            meta_files.push(path);
        }
        Ok((tasks, meta))
    }

    /// Split one data file's rows into the requested episodes.
    fn read_file(
        &self,
        rel: &str,
        wanted: &[&EpisodeRef],
        inputs: &mut Vec<InputFile>,
        sink: &mut dyn FnMut(Episode) -> Result<(), IngestError>,
    ) -> Result<(), IngestError> {
        let path = self.cfg.path.join(rel);
        let bytes = std::fs::read(&path).map_err(|e| IngestError::io(&path, e))?;
        inputs.push(InputFile {
            path: format!("{}/{rel}", self.cfg.name),
            bytes: bytes.len() as u64,
            xxh3: shards::xxh3_hex(&bytes),
        });
        let batches = parquet_batches(&path, bytes.into())?;
        let cols = &self.cfg.columns;
        struct Acc {
            ts: Vec<f64>,
            action: Vec<f32>,
            state: Vec<f32>,
            task: Vec<i64>,
        }
        let mut acc: BTreeMap<i64, Acc> = wanted
            .iter()
            .map(|e| {
                (
                    e.index,
                    Acc {
                        ts: Vec::new(),
                        action: Vec::new(),
                        state: Vec::new(),
                        task: Vec::new(),
                    },
                )
            })
            .collect();
        let use_task_col = !cols.task_index.is_empty() && self.cfg.instruction.is_none();
        let mut rows_seen = 0usize;
        for b in &batches {
            let mut ep = Vec::new();
            let bad = |reason: String, row: usize, ep: &[i64]| IngestError::Episode {
                path: path.clone(),
                episode: ep.get(row).copied().unwrap_or(-1),
                frame: None,
                reason,
            };
            push_i64(
                column(b, &cols.episode_index).map_err(|r| bad(r, 0, &[]))?,
                &cols.episode_index,
                &mut ep,
            )
            .map_err(|r| bad(r, 0, &[]))?;
            let m = |r: String| bad(r, 0, &ep);
            let mut ts = Vec::new();
            push_f64(
                column(b, &cols.timestamp).map_err(m)?,
                &cols.timestamp,
                &mut ts,
            )
            .map_err(m)?;
            let mut action = Vec::new();
            push_matrix(
                column(b, &cols.action).map_err(m)?,
                &cols.action,
                self.action_dim,
                &mut action,
            )
            .map_err(|(row, r)| bad(r, row, &ep))?;
            let mut state = Vec::new();
            if self.state_dim > 0 {
                push_matrix(
                    column(b, &cols.state).map_err(m)?,
                    &cols.state,
                    self.state_dim,
                    &mut state,
                )
                .map_err(|(row, r)| bad(r, row, &ep))?;
            }
            let mut task = Vec::new();
            if use_task_col {
                if let Ok(c) = column(b, &cols.task_index) {
                    push_i64(c, &cols.task_index, &mut task).map_err(m)?;
                }
            }
            for (row, e) in ep.iter().enumerate() {
                if let Some(a) = acc.get_mut(e) {
                    a.ts.push(ts[row]);
                    let ad = self.action_dim;
                    a.action
                        .extend_from_slice(&action[row * ad..(row + 1) * ad]);
                    let sd = self.state_dim;
                    a.state.extend_from_slice(&state[row * sd..(row + 1) * sd]);
                    if let Some(t) = task.get(row) {
                        a.task.push(*t);
                    }
                }
            }
            rows_seen += ep.len();
        }
        tracing::debug!("{}: {rows_seen} rows", path.display());
        for e in wanted {
            let a = acc
                .remove(&e.index)
                .expect("initialized for every wanted episode");
            let meta = &self.meta[&e.index];
            let err = |reason: String| IngestError::Episode {
                path: path.clone(),
                episode: e.index,
                frame: None,
                reason,
            };
            if a.ts.is_empty() {
                return Err(err(format!(
                    "no rows for this episode in the data file (metadata says {} frames)",
                    meta.length
                )));
            }
            if a.ts.len() as u64 != meta.length {
                return Err(err(format!(
                    "data file has {} frames, episode metadata says {}",
                    a.ts.len(),
                    meta.length
                )));
            }
            // Instructions: config override, else per-frame task index, else
            // the episode's task list.
            let (instructions, frame_instruction) = if let Some(text) = &self.cfg.instruction {
                (vec![text.clone()], vec![0u32; a.ts.len()])
            } else if a.task.len() == a.ts.len() {
                let mut texts: Vec<String> = Vec::new();
                let mut ids = Vec::with_capacity(a.task.len());
                for (f, t) in a.task.iter().enumerate() {
                    let text = self.tasks.get(t).ok_or_else(|| IngestError::Episode {
                        path: path.clone(),
                        episode: e.index,
                        frame: Some(f),
                        reason: format!("task_index {t} is not in the task table"),
                    })?;
                    let id = match texts.iter().position(|x| x == text) {
                        Some(i) => i,
                        None => {
                            texts.push(text.clone());
                            texts.len() - 1
                        }
                    };
                    ids.push(id as u32);
                }
                (texts, ids)
            } else {
                (vec![meta.tasks.join(" ")], vec![0u32; a.ts.len()])
            };
            // LeRobot timestamps restart at 0 in each episode (v2) or are
            // episode-relative (v3); the video offset places them in the file.
            let episode = Episode {
                index: e.index,
                file: path.clone(),
                timestamps: a.ts,
                action: a.action,
                action_dim: self.action_dim,
                state: a.state,
                state_dim: self.state_dim,
                instructions,
                frame_instruction,
                segments: Vec::new(),
                videos: meta.videos.clone(),
                counts: Default::default(),
                timing: Vec::new(),
            };
            episode.validate()?;
            sink(episode)?;
        }
        Ok(())
    }
}

/// `total_episodes` and `total_frames` of `meta/info.json` beside what the
/// episode metadata lists (every episode, not only the selected ones).
fn declared_totals(
    info: &Value,
    info_path: &Path,
    root: &Path,
    meta: &BTreeMap<i64, EpisodeMeta>,
) -> Vec<super::DeclaredCount> {
    let file = info_path
        .strip_prefix(root)
        .unwrap_or(info_path)
        .display()
        .to_string();
    let listed = [
        ("total_episodes", meta.len() as u64),
        ("total_frames", meta.values().map(|m| m.length).sum()),
    ];
    listed
        .into_iter()
        .filter_map(|(key, counted)| {
            Some(super::DeclaredCount {
                file: file.clone(),
                key: key.to_string(),
                declared: info.get(key)?.as_u64()?,
                counted,
                counted_from: "the episode metadata".into(),
            })
        })
        .collect()
}

impl Source for LeRobot {
    fn declared_counts(&self) -> Vec<super::DeclaredCount> {
        self.declared.clone()
    }
    fn file_schemas(&self) -> Vec<(String, Vec<(String, String)>)> {
        let files: std::collections::BTreeSet<&str> =
            self.refs.iter().map(|r| r.file.as_str()).collect();
        files
            .into_iter()
            .filter_map(|f| {
                // An unreadable file is the read check's finding.
                let file = std::fs::File::open(self.cfg.path.join(f)).ok()?;
                let b = ParquetRecordBatchReaderBuilder::try_new(file).ok()?;
                let cols = b
                    .schema()
                    .fields()
                    .iter()
                    .map(|x| (x.name().clone(), x.data_type().to_string()))
                    .collect();
                Some((f.to_string(), cols))
            })
            .collect()
    }
    fn info(&self) -> SourceInfo<'_> {
        SourceInfo {
            cfg: &self.cfg,
            fps: self.fps,
            action_dim: self.action_dim,
            state_dim: self.state_dim,
        }
    }
    fn describe(&self) -> Value {
        let mut d = self.info().describe(
            "lerobot",
            Some(&self.refs),
            serde_json::json!({
                "codebase_version": self.codebase_version,
                "layout": match self.version { Version::V2 => "v2", Version::V3 => "v3" },
                "action_names": self.action_names,
            }),
        );
        // Only what differs from a plain dataset, so plain datasets keep
        // describing themselves as before.
        if let Some(v) = &self.cfg.video_path {
            d["video_path"] = Value::from(v.as_str());
        }
        if let Some(m) = &self.missing_videos {
            d["missing_videos"] = m.clone();
        }
        d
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
        // Group consecutive episodes that live in the same file, keeping order.
        let mut i = 0;
        while i < episodes.len() {
            let file = &episodes[i].file;
            let mut j = i;
            while j < episodes.len() && &episodes[j].file == file {
                j += 1;
            }
            let group: Vec<&EpisodeRef> = episodes[i..j].iter().collect();
            self.read_file(file, &group, inputs, sink)?;
            i = j;
        }
        Ok(())
    }
}

/// Checks that the video files the selected episodes reference exist. Per
/// `sources.missing_videos`: `warn` (one warning for the dataset, and the
/// counts for the manifest), `expected` (nothing) or `error`.
fn check_videos(
    cfg: &SourceConfig,
    info_path: &Path,
    template: Option<&str>,
    selected: &[i64],
    meta: &BTreeMap<i64, EpisodeMeta>,
) -> Result<Option<Value>, IngestError> {
    let policy = cfg.missing_videos.unwrap_or(MissingVideos::Warn);
    let Some(template) = template else {
        return Ok(None);
    };
    if policy == MissingVideos::Expected {
        return Ok(None);
    }
    let mut files: BTreeMap<&str, bool> = BTreeMap::new();
    let mut references = 0u64;
    let mut dangling = 0u64;
    for e in selected {
        for v in &meta[e].videos {
            references += 1;
            let there = *files
                .entry(v.path.as_str())
                .or_insert_with(|| cfg.path.join(&v.path).is_file());
            dangling += u64::from(!there);
        }
    }
    let missing: Vec<&str> = files
        .iter()
        .filter(|(_, &ok)| !ok)
        .map(|(p, _)| *p)
        .collect();
    let Some(first) = missing.first() else {
        return Ok(None);
    };
    let origin = if cfg.video_path.is_some() {
        format!("sources.{}.video_path", cfg.name)
    } else {
        format!("{} video_path", info_path.display())
    };
    let hint = match moved_video_dir(&cfg.path, first) {
        Some(dir) => format!(
            "; the file is under {dir}/ instead: set sources.video_path = {:?}",
            replace_top_dir(template, &dir)
        ),
        None => "; set sources.video_path to the template that matches the files, or \
                 sources.missing_videos = \"expected\" if the dataset is published without them"
            .to_string(),
    };
    let msg = format!(
        "{}: {} of {} video files ({dangling} of {references} references) named by {origin} \
         {template:?} do not exist (first: {first}){hint}",
        cfg.path.display(),
        missing.len(),
        files.len(),
    );
    if policy == MissingVideos::Error {
        return Err(IngestError::meta(info_path, msg));
    }
    tracing::warn!("{msg}");
    Ok(Some(serde_json::json!({
        "files": missing.len(),
        "of_files": files.len(),
        "references": dangling,
        "of_references": references,
        "template": template,
        "first": first,
    })))
}

/// A top-level directory of `root` that holds `rel` minus its own first
/// component (`videos/a/b.mp4` found as `video/a/b.mp4`).
fn moved_video_dir(root: &Path, rel: &str) -> Option<String> {
    let (_, rest) = rel.split_once('/')?;
    let mut dirs: Vec<String> = std::fs::read_dir(root)
        .ok()?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    dirs.sort();
    dirs.into_iter().find(|d| root.join(d).join(rest).is_file())
}

fn replace_top_dir(template: &str, dir: &str) -> String {
    match template.split_once('/') {
        Some((_, rest)) => format!("{dir}/{rest}"),
        None => template.to_string(),
    }
}

/// Policy for video references whose file does not exist.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MissingVideos {
    Warn,
    Expected,
    Error,
}

/// The rules of `type = "lerobot"`: rate, splits and instructions come
/// from the dataset's own metadata.
pub(crate) fn validate_config(
    s: &SourceConfig,
    f: &dyn Fn(&str) -> String,
) -> Result<(), IngestError> {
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
            return Err(config_err(
                f(name),
                format!("only for type = \"rlds\": {why}"),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates() {
        let v = format_template(
            "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            &[
                ("episode_chunk", Value::from(1)),
                ("episode_index", Value::from(1042)),
            ],
        )
        .unwrap();
        assert_eq!(v, "data/chunk-001/episode_001042.parquet");
        let v =
            format_template("videos/{video_key}/x", &[("video_key", Value::from("cam"))]).unwrap();
        assert_eq!(v, "videos/cam/x");
        assert!(format_template("{nope}", &[]).is_err());
        assert!(format_template("{a", &[]).is_err());
    }
}
