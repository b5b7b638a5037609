//! Sources: the shard datasets a stage draws from, opened, verified and held
//! as compact, materialized samples.
//!
//! Every shard is checksummed against its manifest before anything is
//! written, so a damaged input fails the mix up front instead of after
//! hours. Rows are materialized once (text, token ids and observation
//! references; images and video stay on disk), which keeps random access by
//! the stream O(1) per sample.

use std::path::{Path, PathBuf};

use arrow_array::{
    Array, FixedSizeListArray, Float64Array, Int64Array, ListArray, RecordBatch, StringArray,
    StructArray, UInt16Array, UInt64Array,
};
use serde::Serialize;
use shards::{OpenOptions, RecordKind, ShardDataset};

use crate::config::TokenConfig;
use crate::MixError;

/// What a stream sample points at for its visual input.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Observation {
    /// `image` (a file) or `video_frame` (a frame of a video file).
    pub kind: &'static str,
    pub camera: Option<String>,
    /// Relative to the source's data root (vqa) or the chunk dataset's
    /// source root (action codes).
    pub path: String,
    pub frame_index: Option<i64>,
    pub timestamp: Option<f64>,
}

/// One materialized sample of a source.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SampleBody {
    /// `general`, `embodied` or `action`.
    pub category: String,
    /// Record id inside the source (vqa id, or `dataset:episode:frame`).
    pub id: String,
    /// `(role, text)` turns.
    pub conversation: Vec<(String, String)>,
    pub observations: Vec<Observation>,
    /// VLM token ids of the action (empty for VQA).
    pub action_ids: Vec<u32>,
    /// Estimated tokens (FORMAT: ceil(chars / chars_per_token) + image_tokens
    /// per observation + action tokens).
    pub tokens: u64,
}

/// Kind-specific facts of a source.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ActionInfo {
    pub tokenizer: String,
    pub code_len: u64,
    pub code_vocab: u64,
    pub chunks_path: String,
}

/// An opened, verified, materialized source.
#[derive(Debug, Clone)]
pub struct LoadedSource {
    pub id: String,
    pub path: PathBuf,
    pub kind: RecordKind,
    pub manifest_xxh3: String,
    pub samples: Vec<SampleBody>,
    pub action: Option<ActionInfo>,
}

impl LoadedSource {
    pub fn len(&self) -> u64 {
        self.samples.len() as u64
    }
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }
    pub fn mean_tokens(&self) -> f64 {
        let t: u64 = self.samples.iter().map(|s| s.tokens).sum();
        t as f64 / self.samples.len().max(1) as f64
    }
}

pub(crate) fn text_tokens(chars: usize, cfg: &TokenConfig) -> u64 {
    (chars as u64).div_ceil(cfg.chars_per_token)
}

struct Cols<'a> {
    rb: &'a RecordBatch,
    id: &'a str,
    path: &'a Path,
}

impl<'a> Cols<'a> {
    fn get<T: 'static>(&self, name: &str) -> Result<&'a T, MixError> {
        let rb: &'a RecordBatch = self.rb;
        rb.column_by_name(name)
            .ok_or_else(|| self.err(format!("column `{name}` is missing")))?
            .as_any()
            .downcast_ref::<T>()
            .ok_or_else(|| self.err(format!("column `{name}` has an unexpected type")))
    }
    fn err(&self, reason: String) -> MixError {
        MixError::Source {
            source_id: self.id.to_string(),
            path: self.path.to_path_buf(),
            reason,
        }
    }
}

fn struct_strings<'a>(s: &'a StructArray, name: &str) -> Option<&'a StringArray> {
    s.column_by_name(name)?
        .as_any()
        .downcast_ref::<StringArray>()
}

/// Opens `path` as source `id`: checksums every shard, refuses empty
/// datasets and kinds other than `vqa` / `action_codes`, and materializes
/// every row.
pub fn load_source(id: &str, path: &Path, tokens: &TokenConfig) -> Result<LoadedSource, MixError> {
    let err = |reason: String| MixError::Source {
        source_id: id.to_string(),
        path: path.to_path_buf(),
        reason,
    };
    if !path.join(shards::MANIFEST_FILE).exists() {
        return Err(err(format!(
            "no {} here: build the dataset first (pipeline tokenize / ingest-vqa / make-embodied-vqa)",
            shards::MANIFEST_FILE
        )));
    }
    let ds = ShardDataset::open_with(
        path,
        OpenOptions {
            verify: true,
            expect_kind: None,
        },
    )
    .map_err(|e| err(e.to_string()))?;
    let kind = ds.manifest().kind;
    if !matches!(kind, RecordKind::Vqa | RecordKind::ActionCodes) {
        return Err(err(format!(
            "dataset holds {kind}; a mix source must hold vqa or action_codes"
        )));
    }
    if ds.is_empty() {
        return Err(err(
            "dataset has no rows: an empty source cannot be mixed".into()
        ));
    }
    let (_, manifest_xxh3) = shards::fsio::file_xxh3(&path.join(shards::MANIFEST_FILE))?;
    let attrs = &ds.manifest().attrs;
    let action = if kind == RecordKind::ActionCodes {
        let num = |k: &str| {
            attrs
                .get(k)
                .and_then(|v| v.as_u64())
                .ok_or_else(|| err(format!("manifest attrs.{k} is missing")))
        };
        let vocab = num("vocab")?;
        if vocab > tokens.action_count {
            return Err(err(format!(
                "code vocabulary {vocab} does not fit the {} reserved action token ids (tokens.action_count); raise action_count or use a tokenizer with fewer code bits",
                tokens.action_count
            )));
        }
        Some(ActionInfo {
            tokenizer: attrs
                .get("tokenizer")
                .and_then(|v| v.as_str())
                .unwrap_or_default()
                .to_string(),
            code_len: num("code_len")?,
            code_vocab: vocab,
            chunks_path: attrs
                .get("chunks")
                .and_then(|c| c.get("path"))
                .and_then(|v| v.as_str())
                .unwrap_or_default()
                .to_string(),
        })
    } else {
        None
    };
    let mut samples = Vec::with_capacity(ds.len().min(1 << 24) as usize);
    let mut row = 0u64;
    for rb in ds.iter() {
        let rb = rb?;
        let c = Cols { rb: &rb, id, path };
        match kind {
            RecordKind::Vqa => read_vqa(&c, tokens, &mut samples)?,
            _ => read_codes(&c, tokens, row, &mut samples)?,
        }
        row += rb.num_rows() as u64;
    }
    Ok(LoadedSource {
        id: id.to_string(),
        path: path.to_path_buf(),
        kind,
        manifest_xxh3,
        samples,
        action,
    })
}

fn read_vqa(c: &Cols, tokens: &TokenConfig, out: &mut Vec<SampleBody>) -> Result<(), MixError> {
    let category = c.get::<StringArray>("category")?;
    let ids = c.get::<StringArray>("id")?;
    let conv = c.get::<ListArray>("conversation")?;
    let images = c.get::<ListArray>("images")?;
    for i in 0..c.rb.num_rows() {
        let turns = conv.value(i);
        let turns = turns
            .as_any()
            .downcast_ref::<StructArray>()
            .ok_or_else(|| c.err("conversation is not a list of structs".into()))?;
        let (role, text) = (
            struct_strings(turns, "role")
                .ok_or_else(|| c.err("conversation.role missing".into()))?,
            struct_strings(turns, "text")
                .ok_or_else(|| c.err("conversation.text missing".into()))?,
        );
        let conversation: Vec<(String, String)> = (0..turns.len())
            .map(|k| (role.value(k).to_string(), text.value(k).to_string()))
            .collect();
        let imgs = images.value(i);
        let imgs = imgs
            .as_any()
            .downcast_ref::<StructArray>()
            .ok_or_else(|| c.err("images is not a list of structs".into()))?;
        let ipath =
            struct_strings(imgs, "path").ok_or_else(|| c.err("images.path missing".into()))?;
        let observations: Vec<Observation> = (0..imgs.len())
            .map(|k| image_observation(ipath.value(k)))
            .collect();
        let chars: usize = conversation.iter().map(|t| t.1.chars().count()).sum();
        let tokens = text_tokens(chars, tokens) + tokens.image_tokens * observations.len() as u64;
        out.push(SampleBody {
            category: category.value(i).to_string(),
            id: ids.value(i).to_string(),
            conversation,
            observations,
            action_ids: Vec::new(),
            tokens,
        });
    }
    Ok(())
}

/// A vqa image path; `<video>#frame=<N>` (embodied templates) is a frame
/// of a video file.
fn image_observation(path: &str) -> Observation {
    if let Some((file, frame)) = path.rsplit_once("#frame=") {
        if let Ok(f) = frame.parse::<i64>() {
            return Observation {
                kind: "video_frame",
                camera: None,
                path: file.to_string(),
                frame_index: Some(f),
                timestamp: None,
            };
        }
    }
    Observation {
        kind: "image",
        camera: None,
        path: path.to_string(),
        frame_index: None,
        timestamp: None,
    }
}

/// The user turn of an action sample: one `<image>` tag per camera frame,
/// then the instruction.
pub(crate) fn action_prompt(instruction: &str, cameras: usize) -> String {
    let mut s = "<image>".repeat(cameras);
    if cameras > 0 {
        s.push('\n');
    }
    s.push_str(instruction);
    s
}

fn read_codes(
    c: &Cols,
    tokens: &TokenConfig,
    first_row: u64,
    out: &mut Vec<SampleBody>,
) -> Result<(), MixError> {
    let dataset = c.get::<StringArray>("dataset")?;
    let episode = c.get::<Int64Array>("episode_index")?;
    let frame = c.get::<Int64Array>("start_frame")?;
    let codes = c.get::<FixedSizeListArray>("codes")?;
    let _ = c.get::<UInt64Array>("chunk_row")?;
    let instr = c.get::<StringArray>("instruction")?;
    let subtask = c.get::<StringArray>("subtask")?;
    let video = c.get::<ListArray>("video")?;
    let l = codes.value_length() as usize;
    let ids = codes
        .values()
        .as_any()
        .downcast_ref::<UInt16Array>()
        .ok_or_else(|| c.err("column `codes` does not hold u16".into()))?;
    for i in 0..c.rb.num_rows() {
        let text = if subtask.is_valid(i) && !subtask.value(i).is_empty() {
            subtask.value(i)
        } else {
            instr.value(i)
        };
        let v = video.value(i);
        let v = v
            .as_any()
            .downcast_ref::<StructArray>()
            .ok_or_else(|| c.err("video is not a list of structs".into()))?;
        let cam =
            struct_strings(v, "camera").ok_or_else(|| c.err("video.camera missing".into()))?;
        let vp = struct_strings(v, "path").ok_or_else(|| c.err("video.path missing".into()))?;
        let fi = v
            .column_by_name("frame_index")
            .and_then(|a| a.as_any().downcast_ref::<Int64Array>())
            .ok_or_else(|| c.err("video.frame_index missing".into()))?;
        let ts = v
            .column_by_name("timestamp")
            .and_then(|a| a.as_any().downcast_ref::<Float64Array>())
            .ok_or_else(|| c.err("video.timestamp missing".into()))?;
        let observations: Vec<Observation> = (0..v.len())
            .map(|k| Observation {
                kind: "video_frame",
                camera: Some(cam.value(k).to_string()),
                path: vp.value(k).to_string(),
                frame_index: Some(fi.value(k)),
                timestamp: Some(ts.value(k)),
            })
            .collect();
        let action_ids: Vec<u32> = ids.values()[i * l..(i + 1) * l]
            .iter()
            .map(|&x| (tokens.action_offset + x as u64) as u32)
            .collect();
        if action_ids
            .iter()
            .any(|&a| (a as u64) >= tokens.action_offset + tokens.action_count)
        {
            return Err(MixError::Record {
                source_id: c.id.to_string(),
                path: c.path.to_path_buf(),
                row: first_row + i as u64,
                reason: format!("a code is >= tokens.action_count {}", tokens.action_count),
            });
        }
        let user = action_prompt(text, observations.len());
        let assistant = if tokens.render_text {
            render_actions(&action_ids, tokens.action_offset)
        } else {
            String::new()
        };
        let tk = text_tokens(user.chars().count(), tokens)
            + tokens.image_tokens * observations.len() as u64
            + l as u64;
        out.push(SampleBody {
            category: "action".into(),
            id: format!(
                "{}:{}:{}",
                dataset.value(i),
                episode.value(i),
                frame.value(i)
            ),
            conversation: vec![("user".into(), user), ("assistant".into(), assistant)],
            observations,
            action_ids,
            tokens: tk,
        });
    }
    Ok(())
}

/// `<act_N>` text of action token ids (N = code, id - offset).
pub fn render_actions(ids: &[u32], offset: u64) -> String {
    ids.iter()
        .map(|&i| format!("<act_{}>", i as u64 - offset))
        .collect()
}
