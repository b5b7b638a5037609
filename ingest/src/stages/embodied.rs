//! Embodied VQA from an action-chunk dataset: a simple template generator.
//!
//! Stage 3 needs embodied VQA beside the actions (without it the model
//! loses its reasoning); robot datasets already carry the text to build a
//! basic set from: the task, the sub-task segments and the frames. This is
//! a template generator, not a reasoning dataset: questions come from fixed
//! templates, answers are the dataset's own annotations, and which chunk of
//! an episode a question is asked about is a seeded, deterministic choice.
//!
//! Templates (one `<image>` tag per camera of the chosen chunk's first frame):
//! - `task`: "What task is the robot performing?" -> the episode's instruction.
//! - `progress`: "... is it near the beginning, the middle or the end of the
//!   task?" -> by the chunk's start frame within the episode (thirds).
//! - `current_subtask` / `next_subtask` (only where sub-tasks are annotated):
//!   "What is the robot doing now?" -> the active sub-task; "What should the
//!   robot do next?" -> the next different sub-task of the episode.
//!
//! Images are video-frame references `<video path>#frame=<N>` (relative to
//! the chunk dataset's source root); with a video root their size and xxh3
//! are those of the video file, without one they are 0 and "".

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use arrow_array::Array;
use records::perm::{epoch_key, FeistelPermutation};
use records::{
    vqa_schema, ChunkAttrs, ChunkColumns, ImageRow, KindAttrs, VqaAttrs, VqaBatchBuilder, VqaRow,
};
use serde_json::json;
use shards::{Manifest, RecordKind, ShardLimits, ShardWriter};

use crate::IngestError;

/// `attrs.generator` of the datasets this module writes.
const GENERATOR: &str = "embodied-templates-v1";

/// Options of [`make_embodied_vqa`].
#[derive(Debug, Clone, PartialEq)]
pub struct EmbodiedOptions {
    pub seed: u64,
    /// Chunks per episode each template is asked about.
    pub per_episode: u64,
    /// `source` tag of the records.
    pub source_tag: String,
    /// Root of the videos the chunks reference (for image size and xxh3).
    pub video_root: Option<PathBuf>,
    pub shards: ShardLimits,
}

impl Default for EmbodiedOptions {
    fn default() -> Self {
        EmbodiedOptions {
            seed: 0,
            per_episode: 2,
            source_tag: "embodied_templates".into(),
            video_root: None,
            shards: ShardLimits::default(),
        }
    }
}

pub(crate) struct ChunkInfo {
    pub start_frame: i64,
    pub instruction: String,
    pub subtask: Option<String>,
    /// Per camera: (video path, frame index).
    pub frames: Vec<(String, i64)>,
    /// Camera names, parallel to `frames`.
    pub cameras: Vec<String>,
    pub embodiment: String,
    /// Normalized state at `start_frame`, NaN in slots the row does not fill.
    pub state: Vec<f32>,
}

pub(crate) struct Rec {
    pub id: String,
    pub file: String,
    pub conversation: Vec<(&'static str, String)>,
    pub images: Vec<String>,
}

/// What wrote a dataset: `attrs.generator` and the provenance config.
pub(crate) struct Generator {
    pub name: &'static str,
    pub config: serde_json::Value,
}

/// Summary of a generated dataset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EmbodiedReport {
    pub episodes: u64,
    pub records: u64,
    pub by_template: BTreeMap<String, u64>,
}

/// The chunks of `dir` grouped by episode, in row order within an episode.
pub(crate) fn read_chunks(
    dir: &Path,
) -> Result<BTreeMap<(String, i64), Vec<ChunkInfo>>, IngestError> {
    let ds = ChunkAttrs::open(dir)?;
    if ds.shards.is_empty() {
        return Err(IngestError::meta(dir, "dataset has no chunks"));
    }
    let (h, s) = (ds.attrs.horizon, ds.attrs.slots);
    let mut episodes: BTreeMap<(String, i64), Vec<ChunkInfo>> = BTreeMap::new();
    for rb in ds.shards.iter() {
        let rb = rb?;
        let c = ChunkColumns::new(&rb, h, s).map_err(|e| records::RecordError::column(dir, e))?;
        for i in 0..rb.num_rows() {
            let sub = c.subtask;
            episodes
                .entry((c.dataset.value(i).to_string(), c.episode_index.value(i)))
                .or_default()
                .push(ChunkInfo {
                    start_frame: c.start_frame.value(i),
                    instruction: c.instruction.value(i).to_string(),
                    subtask: (sub.is_valid(i) && !sub.value(i).is_empty())
                        .then(|| sub.value(i).to_string()),
                    frames: c
                        .video
                        .row(i)
                        .map(|v| (v.path.to_string(), v.frame_index))
                        .collect(),
                    cameras: c.video.row(i).map(|v| v.camera.to_string()).collect(),
                    embodiment: c.embodiment.value(i).to_string(),
                    state: (i * s..(i + 1) * s)
                        .map(|k| {
                            if c.state_mask.value(k) {
                                c.state[k]
                            } else {
                                f32::NAN
                            }
                        })
                        .collect(),
                });
        }
    }
    Ok(episodes)
}

/// Builds a `vqa` dataset (category `embodied`) at `out` from the action
/// chunks at `chunks`.
pub fn make_embodied_vqa(
    chunks: &Path,
    out: &Path,
    opts: &EmbodiedOptions,
) -> Result<EmbodiedReport, IngestError> {
    if opts.per_episode == 0 {
        return Err(IngestError::config("per_episode", "must be >= 1"));
    }
    let mut episodes = read_chunks(chunks)?;
    let mut records = Vec::new();
    let mut by_template: BTreeMap<String, u64> = BTreeMap::new();
    for ((dataset, ep), chunks_of) in &mut episodes {
        chunks_of.sort_by_key(|c| c.start_frame);
        let n = chunks_of.len() as u64;
        let last = chunks_of.last().map(|c| c.start_frame).unwrap_or(0).max(1);
        let file = format!("{dataset}/episode_{ep}");
        let pick = |template: &str, k: u64, among: u64| -> u64 {
            let key = epoch_key(opts.seed, &format!("{dataset}/{ep}/{template}"), 0);
            FeistelPermutation::new(among, key).apply(k)
        };
        let images = |c: &ChunkInfo| -> Vec<String> {
            c.frames
                .iter()
                .map(|(p, f)| records::frame_key(p, *f))
                .collect()
        };
        let prompt = |c: &ChunkInfo, q: &str| {
            format!(
                "{}{q}",
                "<image>".repeat(c.frames.len()) + if c.frames.is_empty() { "" } else { "\n" }
            )
        };
        let mut push = |template: &str, c: &ChunkInfo, q: String, a: String| {
            *by_template.entry(template.to_string()).or_default() += 1;
            records.push(Rec {
                id: format!("{dataset}:{ep}:{}:{template}", c.start_frame),
                file: file.clone(),
                conversation: vec![("user", prompt(c, &q)), ("assistant", a)],
                images: images(c),
            });
        };
        for k in 0..opts.per_episode.min(n) {
            let c = &chunks_of[pick("task", k, n) as usize];
            push(
                "task",
                c,
                "What task is the robot performing?".into(),
                c.instruction.clone(),
            );
        }
        for k in 0..opts.per_episode.min(n) {
            let c = &chunks_of[pick("progress", k, n) as usize];
            let third = (c.start_frame * 3 / (last + 1)).clamp(0, 2);
            let a = ["near the beginning", "in the middle", "near the end"][third as usize];
            push(
                "progress",
                c,
                format!(
                    "The robot's task is: {} Is it near the beginning, in the middle or near the end of the task?",
                    c.instruction
                ),
                a.into(),
            );
        }
        // Sub-task templates: chunks with an active sub-task, and for
        // "next", a later different one.
        let with_sub: Vec<usize> = (0..chunks_of.len())
            .filter(|&i| chunks_of[i].subtask.is_some())
            .collect();
        if !with_sub.is_empty() {
            let m = with_sub.len() as u64;
            for k in 0..opts.per_episode.min(m) {
                let c = &chunks_of[with_sub[pick("current_subtask", k, m) as usize]];
                push(
                    "current_subtask",
                    c,
                    format!(
                        "The robot's task is: {} What is the robot doing now?",
                        c.instruction
                    ),
                    c.subtask.clone().expect("filtered"),
                );
            }
            let with_next: Vec<(usize, String)> = with_sub
                .iter()
                .filter_map(|&i| {
                    let cur = chunks_of[i].subtask.as_ref()?;
                    chunks_of[i + 1..]
                        .iter()
                        .filter_map(|c| c.subtask.as_ref())
                        .find(|s| *s != cur)
                        .map(|s| (i, s.clone()))
                })
                .collect();
            let m = with_next.len() as u64;
            for k in 0..opts.per_episode.min(m) {
                let (i, next) = &with_next[pick("next_subtask", k, m) as usize];
                let c = &chunks_of[*i];
                push(
                    "next_subtask",
                    c,
                    format!(
                        "The robot's task is: {} It is currently: {} What should the robot do next?",
                        c.instruction,
                        c.subtask.as_deref().unwrap_or_default()
                    ),
                    next.clone(),
                );
            }
        }
    }
    let generator = Generator {
        name: GENERATOR,
        config: json!({"per_episode": opts.per_episode}),
    };
    write_records(
        chunks,
        out,
        opts,
        &records,
        episodes.len() as u64,
        &by_template,
        &generator,
    )?;
    Ok(EmbodiedReport {
        episodes: episodes.len() as u64,
        records: records.len() as u64,
        by_template,
    })
}

/// Size and xxh3 of the video files the template records point at (0 and
/// "" without a video root), each file hashed once; files missing under
/// the root are collected for one warning and `attrs.missing_videos`.
struct VideoFacts<'a> {
    root: Option<&'a Path>,
    seen: BTreeMap<String, (u64, String)>,
    missing: std::collections::BTreeSet<String>,
}

impl VideoFacts<'_> {
    fn of(&mut self, image: &str) -> Result<(u64, String), IngestError> {
        let Some(root) = self.root else {
            return Ok((0, String::new()));
        };
        let file = image.split('#').next().unwrap_or(image).to_string();
        if let Some(h) = self.seen.get(&file) {
            return Ok(h.clone());
        }
        let full = root.join(&file);
        // Datasets often publish only some of their videos: a missing one
        // is recorded (attrs.missing_videos) rather than fatal.
        let h = if full.is_file() {
            shards::fsio::file_xxh3(&full)?
        } else {
            self.missing.insert(file.clone());
            (0, String::new())
        };
        self.seen.insert(file, h.clone());
        Ok(h)
    }
}

/// The records as `vqa` rows, in blocks of 4096 per write.
fn write_shards(
    out: &Path,
    opts: &EmbodiedOptions,
    records: &[Rec],
    videos: &mut VideoFacts,
) -> Result<Vec<shards::WrittenShard>, IngestError> {
    let mut w = ShardWriter::new(out, "embodied", vqa_schema(), opts.shards.clone())?;
    let mut builder = VqaBatchBuilder::new();
    for (b, block) in records.chunks(4096).enumerate() {
        for (i, r) in block.iter().enumerate() {
            let facts = r
                .images
                .iter()
                .map(|im| videos.of(im))
                .collect::<Result<Vec<_>, _>>()?;
            let images: Vec<ImageRow> = r
                .images
                .iter()
                .zip(&facts)
                .map(|(path, (bytes, xxh3))| ImageRow {
                    path,
                    bytes: *bytes,
                    xxh3,
                    data: None,
                })
                .collect();
            let turns: Vec<(&str, &str)> = r
                .conversation
                .iter()
                .map(|(role, text)| (*role, text.as_str()))
                .collect();
            builder.push(&VqaRow {
                source: &opts.source_tag,
                category: "embodied",
                file: &r.file,
                record_index: (b * 4096 + i) as i64,
                id: &r.id,
                conversation: &turns,
                images: &images,
                answer: None,
            });
        }
        w.write(&builder.finish())?;
    }
    Ok(w.finish()?)
}

pub(crate) fn write_records(
    chunks: &Path,
    out: &Path,
    opts: &EmbodiedOptions,
    records: &[Rec],
    episodes: u64,
    by_template: &BTreeMap<String, u64>,
    generator: &Generator,
) -> Result<(), IngestError> {
    let manifest_path = out.join(shards::MANIFEST_FILE);
    if manifest_path.exists() {
        std::fs::remove_file(&manifest_path).map_err(|e| IngestError::io(&manifest_path, e))?;
    }
    shards::fsio::remove_shards_with_prefix(out, "embodied")?;
    let mut videos = VideoFacts {
        root: opts.video_root.as_deref(),
        seen: BTreeMap::new(),
        missing: Default::default(),
    };
    let written = write_shards(out, opts, records, &mut videos)?;
    let missing = videos.missing;
    if !missing.is_empty() {
        tracing::warn!(
            "{} referenced videos are not under the video root (size and xxh3 left empty), e.g. {}",
            missing.len(),
            missing.iter().next().expect("non-empty")
        );
    }
    let mut m = Manifest::new(RecordKind::Vqa, shards::schema_fingerprint(&vqa_schema()));
    m.push_shards(written);
    let (mb, mx) = shards::fsio::file_xxh3(&chunks.join(shards::MANIFEST_FILE))?;
    let mut config = json!({
        "generator": generator.name,
        "seed": opts.seed,
        "source": opts.source_tag,
        "chunks_manifest_xxh3": mx,
        "video_root": opts.video_root.as_ref().map(|p| p.display().to_string()),
    });
    if let (Some(c), Some(extra)) = (config.as_object_mut(), generator.config.as_object()) {
        c.extend(extra.clone());
    }
    VqaAttrs {
        records: records.len() as u64,
        skipped: 0,
        sources: json!([{"source": opts.source_tag, "files": episodes, "records": records.len(), "skipped": 0}]),
        bad_records: None,
        failed_units: None,
        generator: Some(generator.name.into()),
        episodes: Some(episodes),
        templates: Some(by_template.clone()),
        seed: Some(opts.seed),
        missing_videos: Some(missing.len() as u64),
        chunks: Some(json!({"path": chunks.display().to_string(), "manifest_xxh3": mx})),
    }
    .write_into(&mut m);
    m.provenance = jobs::provenance(
        &config,
        vec![shards::InputFile {
            path: "chunks/manifest.json".into(),
            bytes: mb,
            xxh3: mx,
        }],
    );
    m.store(out)?;
    Ok(())
}
