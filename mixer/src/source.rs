//! Sources: the shard datasets a stage draws from, opened, verified and held
//! as compact, materialized samples.
//!
//! Every shard is checksummed against its manifest before anything is
//! written, so a damaged input fails the mix up front instead of after
//! hours. Rows are materialized once (text, token ids and observation
//! references; images and video stay on disk), which keeps random access by
//! the stream O(1) per sample.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{Array, RecordBatch};
use records::{CodeAttrs, CodeColumns, KindAttrs, VqaAttrs, VqaColumns};
pub use records::{Observation, SampleBody};
use serde::Serialize;
use shards::{OpenOptions, RecordKind, ShardDataset};

use crate::chat::{self, ChatEncoder, VisionRule};
use crate::config::{SourceDef, TokenConfig, VlmConfig};
use crate::{FrameSizes, MixError};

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
    /// The stored frame sizes of `sources[].images`, read for exact counts.
    pub frames: Option<Arc<FrameSizes>>,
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

/// Exact token counts: the VLM's tokenizer (with the action tokens added)
/// and its chat layout, loaded once per mix.
pub struct VlmCounter {
    encoder: ChatEncoder,
    system: String,
    vision: VisionRule,
    render_text: bool,
    /// xxh3 of the base `tokenizer.json`.
    pub tokenizer_xxh3: String,
    /// Ids the stream can hold: the base vocabulary and the action tokens
    /// after it (`action_offset + action_count`), the embedding rows the
    /// trainer's model must have.
    pub vocab_size: u64,
}

impl VlmCounter {
    pub fn open(v: &VlmConfig, tokens: &TokenConfig) -> Result<Self, MixError> {
        let t = crate::vocab::with_action_tokens(
            &v.tokenizer,
            tokens.action_offset,
            tokens.action_count,
        )?;
        let encoder = ChatEncoder::new(t).map_err(|reason| MixError::ConfigFile {
            path: v.tokenizer.clone(),
            reason,
        })?;
        let (_, tokenizer_xxh3) = shards::fsio::file_xxh3(&v.tokenizer)?;
        Ok(VlmCounter {
            encoder,
            system: v.system.clone(),
            vision: v.vision.rule(),
            render_text: tokens.render_text,
            tokenizer_xxh3,
            // with_action_tokens refuses an offset other than the base's first free id.
            vocab_size: tokens.action_offset + tokens.action_count,
        })
    }

    pub fn vision(&self) -> VisionRule {
        self.vision
    }

    pub fn encoder(&self) -> &ChatEncoder {
        &self.encoder
    }

    /// The sample as the VLM reads it, its images sized by `images`.
    pub fn render(
        &self,
        s: &SampleBody,
        images: &mut ImageTokens,
    ) -> Result<chat::Rendered, String> {
        let per: Vec<u64> = s
            .observations
            .iter()
            .map(|o| images.of(o))
            .collect::<Result<_, _>>()?;
        chat::render(&self.system, &s.conversation, &per)
    }

    /// Action ids that sit outside the rendered text (none when the
    /// assistant turn carries them as `<act_N>`).
    pub fn extra_ids<'a>(&self, s: &'a SampleBody) -> &'a [u32] {
        if self.render_text {
            &[]
        } else {
            &s.action_ids
        }
    }

    /// Sets every sample's `tokens` to its exact count.
    fn count_all(&self, src: &mut LoadedSource, def: &SourceDef) -> Result<(), MixError> {
        let mut images = ImageTokens::new(def, self.vision, src.frames.as_deref());
        for (row, s) in src.samples.iter_mut().enumerate() {
            let record = |reason: String| MixError::Record {
                source_id: def.id.clone(),
                path: def.path.clone(),
                row: row as u64,
                reason,
            };
            let r = self.render(s, &mut images).map_err(record)?;
            s.tokens = self.encoder.count(&r).map_err(record)? + self.extra_ids(s).len() as u64;
        }
        Ok(())
    }
}

/// Vision tokens per observation, image sizes read once per file.
pub struct ImageTokens<'a> {
    def: &'a SourceDef,
    rule: VisionRule,
    frames: Option<&'a FrameSizes>,
    seen: std::collections::HashMap<String, u64>,
}

impl<'a> ImageTokens<'a> {
    /// Video frames are sized by `frames` (the source's `images` dataset)
    /// when given, else by the declared `frame_size`.
    pub fn new(def: &'a SourceDef, rule: VisionRule, frames: Option<&'a FrameSizes>) -> Self {
        ImageTokens {
            def,
            rule,
            frames,
            seen: Default::default(),
        }
    }

    pub fn of(&mut self, o: &Observation) -> Result<u64, String> {
        if let (Some(f), "video_frame") = (self.frames, o.kind) {
            let key = records::frame_key(&o.path, o.frame_index.unwrap_or(0));
            let (h, w) = f.get(&key)?;
            return self
                .rule
                .image_tokens(h, w)
                .map_err(|e| format!("frame {key}: {e}"));
        }
        if o.kind == "video_frame" {
            let [h, w] = self.def.frame_size.ok_or_else(|| {
                format!(
                    "samples refer to video frames: set sources.{}.frame_size = [height, width] for exact token counts",
                    self.def.id
                )
            })?;
            return self.rule.image_tokens(h, w);
        }
        if let Some(&n) = self.seen.get(&o.path) {
            return Ok(n);
        }
        let root = self.def.image_root.as_ref().ok_or_else(|| {
            format!(
                "samples refer to image files: set sources.{}.image_root (the ingest-vqa data_root) for exact token counts",
                self.def.id
            )
        })?;
        let file = root.join(&o.path);
        let size = imagesize::size(&file)
            .map_err(|e| format!("image {}: cannot read its size: {e}", file.display()))?;
        let n = self
            .rule
            .image_tokens(size.height as u64, size.width as u64)
            .map_err(|e| format!("image {}: {e}", file.display()))?;
        self.seen.insert(o.path.clone(), n);
        Ok(n)
    }
}

/// Opens source `def` and, with a counter, counts its tokens exactly.
pub fn load_counted(
    def: &SourceDef,
    tokens: &TokenConfig,
    counter: Option<&VlmCounter>,
) -> Result<LoadedSource, MixError> {
    let mut src = load_source(&def.id, &def.path, tokens)?;
    if let Some(c) = counter {
        if let Some(p) = &def.images {
            let f = FrameSizes::open(&def.id, p)?;
            if let Some(declared) = def.frame_size {
                f.check_declared(declared).map_err(|reason| {
                    MixError::config(format!("sources.{}.frame_size", def.id), reason)
                })?;
            }
            src.frames = Some(Arc::new(f));
        }
        c.count_all(&mut src, def)?;
    }
    Ok(src)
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
    let rec_err = |e: records::RecordError| err(e.to_string());
    if kind == RecordKind::Vqa {
        let d = VqaAttrs::opened(path, ds).map_err(rec_err)?;
        return materialize(id, path, d.shards, d.manifest_xxh3, None, tokens);
    }
    let d = CodeAttrs::opened(path, ds).map_err(rec_err)?;
    let a = &d.attrs;
    if a.vocab > tokens.action_count {
        return Err(err(format!(
            "code vocabulary {} does not fit the {} reserved action token ids (tokens.action_count); raise action_count or use a tokenizer with fewer code bits",
            a.vocab, tokens.action_count
        )));
    }
    let info = ActionInfo {
        tokenizer: a.tokenizer.clone(),
        code_len: a.code_len as u64,
        code_vocab: a.vocab,
        chunks_path: a.chunks.path.clone(),
    };
    materialize(id, path, d.shards, d.manifest_xxh3, Some(info), tokens)
}

/// Every row of an opened source as a sample.
fn materialize(
    id: &str,
    path: &Path,
    ds: ShardDataset,
    manifest_xxh3: String,
    action: Option<ActionInfo>,
    tokens: &TokenConfig,
) -> Result<LoadedSource, MixError> {
    let kind = ds.manifest().kind;
    let mut samples = Vec::with_capacity(ds.len().min(1 << 24) as usize);
    let mut row = 0u64;
    for rb in ds.iter() {
        let rb = rb?;
        let c = Batch { rb: &rb, id, path };
        match kind {
            RecordKind::Vqa => vqa_samples(&c, tokens, &mut samples)?,
            _ => action_samples(&c, tokens, row, &mut samples)?,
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
        frames: None,
    })
}

/// One batch of a source, for error messages.
struct Batch<'a> {
    rb: &'a RecordBatch,
    id: &'a str,
    path: &'a Path,
}

impl Batch<'_> {
    fn err(&self, e: records::ColumnError) -> MixError {
        MixError::Source {
            source_id: self.id.to_string(),
            path: self.path.to_path_buf(),
            reason: e.to_string(),
        }
    }
}

/// VQA rows as samples: the turns as ingested, one observation per image.
fn vqa_samples(c: &Batch, tokens: &TokenConfig, out: &mut Vec<SampleBody>) -> Result<(), MixError> {
    let v = VqaColumns::new(c.rb).map_err(|e| c.err(e))?;
    for i in 0..c.rb.num_rows() {
        let conversation: Vec<(String, String)> = v
            .turns(i)
            .map(|(r, t)| (r.to_string(), t.to_string()))
            .collect();
        let observations: Vec<Observation> = v.image_paths(i).map(image_observation).collect();
        let chars: usize = conversation.iter().map(|t| t.1.chars().count()).sum();
        let tokens = text_tokens(chars, tokens) + tokens.image_tokens * observations.len() as u64;
        out.push(SampleBody {
            category: v.category.value(i).to_string(),
            id: v.id.value(i).to_string(),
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
    if let Some((file, f)) = records::split_frame_key(path) {
        return Observation {
            kind: "video_frame",
            camera: None,
            path: file.to_string(),
            frame_index: Some(f),
            timestamp: None,
        };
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

/// Code rows as action samples: a user turn of one `<image>` per camera
/// and the instruction (the active sub-task where annotated), the codes as
/// VLM token ids.
fn action_samples(
    c: &Batch,
    tokens: &TokenConfig,
    first_row: u64,
    out: &mut Vec<SampleBody>,
) -> Result<(), MixError> {
    let k = CodeColumns::new(c.rb).map_err(|e| c.err(e))?;
    let l = k.code_len;
    for i in 0..c.rb.num_rows() {
        let text = if k.subtask.is_valid(i) && !k.subtask.value(i).is_empty() {
            k.subtask.value(i)
        } else {
            k.instruction.value(i)
        };
        let observations: Vec<Observation> = k
            .video
            .row(i)
            .map(|f| Observation {
                kind: "video_frame",
                camera: Some(f.camera.to_string()),
                path: f.path.to_string(),
                frame_index: Some(f.frame_index),
                timestamp: Some(f.timestamp),
            })
            .collect();
        let action_ids: Vec<u32> = k
            .codes_of(i)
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
                k.dataset.value(i),
                k.episode_index.value(i),
                k.start_frame.value(i)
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
        .map(|&i| crate::vocab::action_token(i as u64 - offset))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_paths_with_a_frame_suffix_are_video_frames() {
        let o = image_observation("videos/chunk-000/cam/episode_000001.mp4#frame=12");
        assert_eq!(
            (o.kind, o.path.as_str(), o.frame_index),
            (
                "video_frame",
                "videos/chunk-000/cam/episode_000001.mp4",
                Some(12)
            )
        );
        let o = image_observation("images/coco/0001.jpg");
        assert_eq!(
            (o.kind, o.path.as_str(), o.frame_index),
            ("image", "images/coco/0001.jpg", None)
        );
        // A suffix that is not a frame number is part of the file name.
        let o = image_observation("odd#frame=x.png");
        assert_eq!((o.kind, o.path.as_str()), ("image", "odd#frame=x.png"));
        assert_eq!(
            render_actions(&[151_669, 151_671], 151_669),
            "<act_0><act_2>"
        );
    }
}
