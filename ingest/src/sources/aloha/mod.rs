//! ALOHA / ACT-style HDF5 episodes: ALOHA, Mobile ALOHA, AgileX Cobot Magic
//! and Piper, ARX X7s. Read with the system libhdf5.
//!
//! # Layout
//!
//! `sources.path` is a folder of `episode_<N>.hdf5` files; **the episode
//! index is N**. Each file holds one episode of T frames:
//!
//! ```text
//! /observations/qpos         (T, D) float32 or float64   joint positions (the state)
//! /observations/qvel         (T, D)                      (not read unless mapped)
//! /observations/effort       (T, D)                      (not read unless mapped)
//! /observations/images/<cam> (>=T, H, W, 3) uint8        raw frames, or
//!                            (>=T, L) uint8              encoded (JPEG) rows, zero-padded to L
//! /compress_len              (cameras, >=T)              optional: bytes of each encoded row
//! /action                    (T, D)                      commanded joint positions
//! /base_action               (T, 2)                      optional (Mobile ALOHA, AgileX)
//! ```
//!
//! ALOHA's recorder writes D = 14: left arm (6), left gripper, right arm
//! (6), right gripper; ARX X7s writes 16-D state and action plus `eef`,
//! `robot_base` and base-velocity arrays at 60 Hz. Which dimension fills
//! which unified slot is the source's `slots.action` / `slots.state` (no
//! joint order is assumed here). `columns.action` and `columns.state` name
//! the datasets; their LeRobot-style defaults `action` and
//! `observation.state` mean `/action` and `/observations/qpos`, any other
//! name is a dataset path. `aloha.action_append` / `aloha.state_append`
//! list datasets whose per-frame values are appended to each row (e.g.
//! `/base_action`), mapped by the trailing slot entries. Float32 and float64
//! are both read (as f32 in the episode).
//!
//! # Actions from future states
//!
//! Some recorders (ARX X7s among them) store a copy of `qpos` as `action`.
//! With `aloha.action = "future_state"`, action_t = state_{t+k}
//! (`aloha.future_steps`, default 1) and the last k frames hold the final
//! state; appended action datasets are still read as recorded. In the
//! default `recorded` mode a warning is logged (once per source) when the
//! action dataset equals the state dataset.
//!
//! # Image references (the chunk `video` column)
//!
//! Images are not copied or decoded. Every dataset under
//! `/observations/images` (or the cameras listed in `aloha.cameras`, in that
//! order) becomes one `VideoStream` with
//!
//! * `camera` = the dataset name (`cam_high`, `cam_left_wrist`, ...);
//! * `path` = `<file>#/observations/images/<cam>`, the file relative to the
//!   source root, e.g. `episode_3.hdf5#/observations/images/cam_high`;
//! * `time_offset` = 0 and `fps` = the source fps, so a chunk's
//!   `frame_index` is the step index.
//!
//! To fetch the image of a chunk: open the file, read row `frame_index` of
//! the dataset. A 4-D dataset row is the raw H x W x 3 uint8 frame. A 2-D
//! dataset row is an encoded image zero-padded to the row length: when
//! `/compress_len` exists, its row `r` (the r-th camera in `aloha.cameras`
//! order, which is the recorder's camera order and is not stored in the
//! file) gives the encoded length at column `frame_index`; without it, pass
//! the whole row to the decoder (JPEG decoders stop at the end-of-image
//! marker). Image datasets may be longer than `qpos` (recorders preallocate):
//! frames past T are ignored; shorter ones fail the episode.
//!
//! # Timestamps, instruction, damage
//!
//! The files carry no clock: times are `step / fps` (`fps` from the config,
//! default 50, ARX X7s 60) and the instruction is the source's
//! `instruction` (required). A file that cannot be read (truncated,
//! missing or mis-shaped datasets, non-finite values, impossible sizes)
//! fails its own unit with the file, episode, dataset key and reason; the
//! episodes of other units still land.

pub mod options;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};

use hdf5::types::{IntSize, TypeDescriptor};
use serde_json::Value;
use shards::InputFile;

use crate::formats::hdf5::{episode_err, hash_file, shape_text, Matrix, H5};
use crate::sources::SourceInfo;
use crate::sources::{Episode, EpisodeRef, Source, VideoStream};
use crate::{IngestError, SourceConfig};
use options::{ActionSource, AlohaVariant};

const IMAGES: &str = "/observations/images";
const COMPRESS_LEN: &str = "/compress_len";

pub struct Aloha {
    cfg: SourceConfig,
    fps: f64,
    variant: AlohaVariant,
    mode: ActionSource,
    k: usize,
    action_key: String,
    state_key: Option<String>,
    action_append: Vec<String>,
    state_append: Vec<String>,
    cameras: Option<Vec<String>>,
    action_dim: usize,
    state_dim: usize,
    refs: Vec<EpisodeRef>,
    warned_copy: AtomicBool,
}

fn key_path(name: &str, alias: &str, default: &str) -> String {
    if name == alias {
        default.to_string()
    } else if name.starts_with('/') {
        name.to_string()
    } else {
        format!("/{name}")
    }
}

impl Aloha {
    pub fn open(cfg: &SourceConfig) -> Result<Self, IngestError> {
        let root = &cfg.path;
        let o = cfg.aloha.clone().unwrap_or_default();
        let variant = o.variant.unwrap_or(AlohaVariant::Aloha);
        let fps = cfg.fps.unwrap_or(match variant {
            AlohaVariant::Aloha => 50.0,
            AlohaVariant::ArxX7s => 60.0,
        });
        let mode = o.action.unwrap_or(ActionSource::Recorded);
        let action_key = key_path(&cfg.columns.action, "action", "/action");
        let state_key = (!cfg.columns.state.is_empty()).then(|| {
            key_path(
                &cfg.columns.state,
                "observation.state",
                "/observations/qpos",
            )
        });
        let slots_len = |field: &str, list: &[String]| {
            records::slots::resolve(list)
                .map(|v| v.len())
                .map_err(|r| IngestError::config(format!("sources.{}.{field}", cfg.name), r))
        };
        let action_dim = slots_len("slots.action", &cfg.slots.action)?;
        let state_dim = match &state_key {
            Some(_) => slots_len(
                "slots.state",
                cfg.slots.state.as_ref().unwrap_or(&cfg.slots.action),
            )?,
            None => 0,
        };
        let mut files = BTreeMap::new();
        for e in std::fs::read_dir(root).map_err(|e| IngestError::io(root, e))? {
            let e = e.map_err(|e| IngestError::io(root, e))?;
            let name = e.file_name().to_string_lossy().to_string();
            let Some(n) = name
                .strip_prefix("episode_")
                .and_then(|n| n.strip_suffix(".hdf5"))
                .and_then(|n| n.parse::<i64>().ok())
            else {
                continue;
            };
            if !e.path().is_file() {
                continue;
            }
            if let Some(prev) = files.insert(n, name.clone()) {
                return Err(IngestError::meta(
                    root,
                    format!("{prev} and {name} are both episode {n}"),
                ));
            }
        }
        if files.is_empty() {
            return Err(IngestError::meta(root, "no episode_<N>.hdf5 files"));
        }
        let selected = super::select_episodes(cfg, &files, root)?;
        let frames_key = state_key.as_deref().unwrap_or(&action_key);
        let refs = selected
            .into_iter()
            .map(|(index, file)| {
                // Planning only: an unreadable file is planned with 0 frames
                // and its unit reports the precise reason.
                let frames = H5::open(&root.join(&file))
                    .and_then(|h| h.shape(frames_key))
                    .ok()
                    .flatten()
                    .map_or(0, |(s, _)| s[0] as u64);
                EpisodeRef {
                    index,
                    frames,
                    file,
                }
            })
            .collect();
        Ok(Aloha {
            cfg: cfg.clone(),
            fps,
            variant,
            mode,
            k: o.future_steps.unwrap_or(1),
            action_key,
            state_key,
            action_append: o.action_append.clone().unwrap_or_default(),
            state_append: o.state_append.clone().unwrap_or_default(),
            cameras: o.cameras.clone(),
            action_dim,
            state_dim,
            refs,
            warned_copy: AtomicBool::new(false),
        })
    }

    fn read_episode(
        &self,
        r: &EpisodeRef,
        inputs: &mut Vec<InputFile>,
    ) -> Result<Episode, IngestError> {
        let path = self.cfg.path.join(&r.file);
        let err = |frame: Option<usize>, reason: String| episode_err(&path, r.index, frame, reason);
        let h5 = H5::open(&path).map_err(|reason| err(None, reason))?;
        // A 2-D numeric dataset, finite, with `rows` rows when given.
        let matrix = |key: &str, rows: Option<usize>| -> Result<Matrix, IngestError> {
            let m = h5
                .read_f64(key)
                .map_err(|r| err(None, r))?
                .ok_or_else(|| err(None, format!("{key} is missing or empty")))?;
            if m.shape.len() != 2 {
                return Err(err(
                    None,
                    format!(
                        "{key} has shape {}, expected (frames, values)",
                        shape_text(&m.shape)
                    ),
                ));
            }
            if let Some(t) = rows.filter(|&t| t != m.rows()) {
                return Err(err(
                    None,
                    format!("{key} has {} rows for {t} frames", m.rows()),
                ));
            }
            if let Some((f, c, v)) = m.first_non_finite() {
                return Err(err(Some(f), format!("{key} value {c} is {v}")));
            }
            Ok(m)
        };
        let state = self
            .state_key
            .as_deref()
            .map(|k| matrix(k, None))
            .transpose()?;
        let t = match &state {
            Some(s) => s.rows(),
            None => matrix(&self.action_key, None)?.rows(),
        };
        let main_action = match self.mode {
            ActionSource::Recorded => matrix(&self.action_key, Some(t))?,
            ActionSource::FutureState => {
                let s = state
                    .as_ref()
                    .expect("validated: future_state needs a state");
                let w = s.width();
                let mut data = Vec::with_capacity(s.data.len());
                for f in 0..t {
                    data.extend_from_slice(s.row((f + self.k).min(t - 1)));
                }
                Matrix {
                    shape: vec![t, w],
                    data,
                }
            }
        };
        if let (ActionSource::Recorded, Some(s)) = (self.mode, &state) {
            if s.shape == main_action.shape
                && s.data == main_action.data
                && !self.warned_copy.swap(true, Ordering::Relaxed)
            {
                tracing::warn!(
                    "{}: {} equals {} (the recorder stored the state as the action); set \
                     sources.aloha.action = \"future_state\" to use future states as actions \
                     (reported once per source)",
                    path.display(),
                    self.action_key,
                    self.state_key.as_deref().unwrap_or("")
                );
            }
        }
        let join = |what: &str,
                    main: &Matrix,
                    append: &[String],
                    dim: usize,
                    field: &str|
         -> Result<Vec<f32>, IngestError> {
            let mut parts = vec![main.clone()];
            for k in append {
                parts.push(matrix(k, Some(t))?);
            }
            let width: usize = parts.iter().map(|p| p.width()).sum();
            if width != dim {
                let shapes: Vec<String> = std::iter::once(what.to_string())
                    .chain(append.iter().cloned())
                    .zip(&parts)
                    .map(|(k, p)| format!("{k} {}", shape_text(&p.shape)))
                    .collect();
                return Err(err(
                    None,
                    format!(
                        "{} give {width} values per frame but sources.{}.{field} maps {dim}{}",
                        shapes.join(" + "),
                        self.cfg.name,
                        records::slots::unmapped_dims(dim, width, &[])
                    ),
                ));
            }
            let mut out = Vec::with_capacity(t * dim);
            for f in 0..t {
                for p in &parts {
                    out.extend(p.row(f).iter().map(|&v| v as f32));
                }
            }
            Ok(out)
        };
        let action_name = match self.mode {
            ActionSource::Recorded => self.action_key.clone(),
            ActionSource::FutureState => format!(
                "{} (future state, k = {})",
                self.state_key.as_deref().unwrap_or(""),
                self.k
            ),
        };
        let action = join(
            &action_name,
            &main_action,
            &self.action_append,
            self.action_dim,
            "slots.action",
        )?;
        let state = match &state {
            Some(s) => join(
                self.state_key.as_deref().unwrap_or(""),
                s,
                &self.state_append,
                self.state_dim,
                "slots.state",
            )?,
            None => Vec::new(),
        };
        let videos = self.images(&h5, &r.file, t).map_err(|r| err(None, r))?;
        drop(h5);
        let episode = Episode {
            index: r.index,
            file: path.clone(),
            timestamps: (0..t).map(|i| i as f64 / self.fps).collect(),
            action,
            action_dim: self.action_dim,
            state,
            state_dim: self.state_dim,
            instructions: vec![self.cfg.instruction.clone().unwrap_or_default()],
            frame_instruction: vec![0; t],
            segments: Vec::new(),
            videos,
            counts: Default::default(),
            timing: Vec::new(),
        };
        episode.validate()?;
        if t as u64 != r.frames {
            return Err(err(
                None,
                format!(
                    "has {t} frames but had {} when the source was opened (file changed?)",
                    r.frames
                ),
            ));
        }
        inputs.push(hash_file(&path, format!("{}/{}", self.cfg.name, r.file))?);
        Ok(episode)
    }

    /// Check the image datasets against T frames and reference them.
    fn images(&self, h5: &H5, rel: &str, t: usize) -> Result<Vec<VideoStream>, String> {
        let in_file = if h5.has_group(IMAGES) {
            h5.members(IMAGES)?
        } else {
            Vec::new()
        };
        let cams = match &self.cameras {
            Some(c) => c.clone(),
            None => in_file.clone(),
        };
        let mut encoded_len = BTreeMap::new();
        for cam in &cams {
            let key = format!("{IMAGES}/{cam}");
            let (shape, dtype) = h5
                .shape(&key)?
                .ok_or_else(|| format!("{key} is missing or empty"))?;
            if dtype != TypeDescriptor::Unsigned(IntSize::U1) {
                return Err(format!("{key} has element type {dtype}, expected uint8"));
            }
            if shape[0] < t {
                return Err(format!(
                    "{key} has {} images for {t} frames (shape {})",
                    shape[0],
                    shape_text(&shape)
                ));
            }
            match shape.len() {
                2 => {
                    encoded_len.insert(cam.clone(), shape[1]);
                }
                3 | 4 => {}
                _ => {
                    return Err(format!(
                        "{key} has shape {}: expected (frames, H, W, C) raw images or \
                         (frames, bytes) encoded rows",
                        shape_text(&shape)
                    ))
                }
            }
        }
        if !encoded_len.is_empty() {
            if let Some(m) = h5.read_f64(COMPRESS_LEN)? {
                if m.shape.len() != 2 || m.shape[0] != in_file.len() || m.shape[1] < t {
                    return Err(format!(
                        "{COMPRESS_LEN} has shape {}, expected ({}, >={t}) for the file's {} \
                         cameras",
                        shape_text(&m.shape),
                        in_file.len(),
                        in_file.len()
                    ));
                }
                // Row r is the r-th configured camera; unconfigured, only
                // the longest row bounds the lengths.
                let max_len = encoded_len.values().copied().max().unwrap_or(0);
                for row in 0..m.shape[0] {
                    let limit = match &self.cameras {
                        Some(c) => c.get(row).and_then(|c| encoded_len.get(c)).copied(),
                        None => Some(max_len),
                    };
                    let Some(limit) = limit else { continue };
                    let vals = &m.row(row)[..t];
                    if let Some((f, v)) = vals.iter().enumerate().find(|(_, &v)| {
                        !(v.is_finite() && v >= 1.0 && v.fract() == 0.0 && v <= limit as f64)
                    }) {
                        return Err(format!(
                            "{COMPRESS_LEN}[{row}, {f}] = {v}: not a byte count in 1..={limit}"
                        ));
                    }
                }
            }
        }
        Ok(cams
            .iter()
            .map(|cam| VideoStream {
                camera: cam.clone(),
                path: format!("{rel}#{IMAGES}/{cam}"),
                time_offset: 0.0,
                fps: self.fps,
                recorded: Vec::new(),
            })
            .collect())
    }
}

impl Source for Aloha {
    fn info(&self) -> SourceInfo<'_> {
        SourceInfo {
            cfg: &self.cfg,
            fps: self.fps,
            action_dim: self.action_dim,
            state_dim: self.state_dim,
        }
    }
    fn describe(&self) -> Value {
        self.info().describe(
            "aloha",
            Some(&self.refs),
            serde_json::json!({
                "codebase_version": self.variant,
                "layout": "episode_<N>.hdf5",
                "action_names": Vec::<String>::new(),
                "action_source": self.mode,
                "future_steps": (self.mode == ActionSource::FutureState).then_some(self.k),
                "action_key": self.action_key,
                "state_key": self.state_key,
                "action_append": self.action_append,
                "state_append": self.state_append,
                "cameras": self.cameras,
                "image_reference": "<file>#/observations/images/<camera>, frame_index = step",
            }),
        )
    }
    fn meta_inputs(&self) -> Result<Vec<InputFile>, IngestError> {
        Ok(Vec::new())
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
    fn lerobot_style_defaults_name_the_aloha_datasets() {
        assert_eq!(key_path("action", "action", "/action"), "/action");
        assert_eq!(
            key_path(
                "observation.state",
                "observation.state",
                "/observations/qpos"
            ),
            "/observations/qpos"
        );
        assert_eq!(
            key_path(
                "observations/qvel",
                "observation.state",
                "/observations/qpos"
            ),
            "/observations/qvel"
        );
    }
}
