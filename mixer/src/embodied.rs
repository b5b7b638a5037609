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
use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, BinaryArray, Int64Array, ListArray, RecordBatch, StringArray, StructArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields};
use serde_json::json;
use shards::{Manifest, OpenOptions, RecordKind, ShardDataset, ShardLimits, ShardWriter};

use crate::perm::{epoch_key, FeistelPermutation};
use crate::MixError;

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

struct ChunkInfo {
    start_frame: i64,
    instruction: String,
    subtask: Option<String>,
    frames: Vec<(String, i64)>,
}

struct Rec {
    id: String,
    file: String,
    conversation: Vec<(&'static str, String)>,
    images: Vec<String>,
}

/// Summary of a generated dataset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EmbodiedReport {
    pub episodes: u64,
    pub records: u64,
    pub by_template: BTreeMap<String, u64>,
}

fn str_col<'a>(rb: &'a RecordBatch, name: &str, dir: &Path) -> Result<&'a StringArray, MixError> {
    rb.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<StringArray>())
        .ok_or_else(|| MixError::Source {
            source_id: "chunks".into(),
            path: dir.to_path_buf(),
            reason: format!("column `{name}` is missing or not utf8"),
        })
}

/// Builds a `vqa` dataset (category `embodied`) at `out` from the action
/// chunks at `chunks`.
pub fn make_embodied_vqa(
    chunks: &Path,
    out: &Path,
    opts: &EmbodiedOptions,
) -> Result<EmbodiedReport, MixError> {
    if opts.per_episode == 0 {
        return Err(MixError::config("per_episode", "must be >= 1"));
    }
    let ds = ShardDataset::open_with(
        chunks,
        OpenOptions {
            verify: true,
            expect_kind: Some(RecordKind::ActionChunks),
        },
    )?;
    if ds.is_empty() {
        return Err(MixError::Source {
            source_id: "chunks".into(),
            path: chunks.to_path_buf(),
            reason: "dataset has no chunks".into(),
        });
    }
    let mut episodes: BTreeMap<(String, i64), Vec<ChunkInfo>> = BTreeMap::new();
    for rb in ds.iter() {
        let rb = rb?;
        let dataset = str_col(&rb, "dataset", chunks)?;
        let instr = str_col(&rb, "instruction", chunks)?;
        let sub = str_col(&rb, "subtask", chunks)?;
        let bad = |c: &str| MixError::Source {
            source_id: "chunks".into(),
            path: chunks.to_path_buf(),
            reason: format!("column `{c}` is missing or has an unexpected type"),
        };
        let ep = rb
            .column_by_name("episode_index")
            .and_then(|c| c.as_any().downcast_ref::<Int64Array>())
            .ok_or_else(|| bad("episode_index"))?;
        let sf = rb
            .column_by_name("start_frame")
            .and_then(|c| c.as_any().downcast_ref::<Int64Array>())
            .ok_or_else(|| bad("start_frame"))?;
        let video = rb
            .column_by_name("video")
            .and_then(|c| c.as_any().downcast_ref::<ListArray>())
            .ok_or_else(|| bad("video"))?;
        for i in 0..rb.num_rows() {
            let v = video.value(i);
            let v = v
                .as_any()
                .downcast_ref::<StructArray>()
                .ok_or_else(|| bad("video"))?;
            let vp = v
                .column_by_name("path")
                .and_then(|c| c.as_any().downcast_ref::<StringArray>())
                .ok_or_else(|| bad("video.path"))?;
            let fi = v
                .column_by_name("frame_index")
                .and_then(|c| c.as_any().downcast_ref::<Int64Array>())
                .ok_or_else(|| bad("video.frame_index"))?;
            episodes
                .entry((dataset.value(i).to_string(), ep.value(i)))
                .or_default()
                .push(ChunkInfo {
                    start_frame: sf.value(i),
                    instruction: instr.value(i).to_string(),
                    subtask: (sub.is_valid(i) && !sub.value(i).is_empty())
                        .then(|| sub.value(i).to_string()),
                    frames: (0..v.len())
                        .map(|k| (vp.value(k).to_string(), fi.value(k)))
                        .collect(),
                });
        }
    }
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
                .map(|(p, f)| format!("{p}#frame={f}"))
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
    write_records(
        chunks,
        out,
        opts,
        &records,
        episodes.len() as u64,
        &by_template,
    )?;
    Ok(EmbodiedReport {
        episodes: episodes.len() as u64,
        records: records.len() as u64,
        by_template,
    })
}

fn write_records(
    chunks: &Path,
    out: &Path,
    opts: &EmbodiedOptions,
    records: &[Rec],
    episodes: u64,
    by_template: &BTreeMap<String, u64>,
) -> Result<(), MixError> {
    let schema = ingest::vqa_schema();
    let manifest_path = out.join(shards::MANIFEST_FILE);
    if manifest_path.exists() {
        std::fs::remove_file(&manifest_path).map_err(|e| MixError::Io {
            path: manifest_path.clone(),
            source: e,
        })?;
    }
    shards::fsio::remove_shards_with_prefix(out, "embodied")?;
    let mut hashes: BTreeMap<String, (u64, String)> = BTreeMap::new();
    let mut missing: std::collections::BTreeSet<String> = std::collections::BTreeSet::new();
    let mut image_meta = |path: &str| -> Result<(u64, String), MixError> {
        let Some(root) = &opts.video_root else {
            return Ok((0, String::new()));
        };
        let file = path.split('#').next().unwrap_or(path).to_string();
        if let Some(h) = hashes.get(&file) {
            return Ok(h.clone());
        }
        let full = root.join(&file);
        // Datasets often publish only some of their videos: a missing one
        // is recorded (attrs.missing_videos) rather than fatal.
        let h = if full.is_file() {
            shards::fsio::file_xxh3(&full)?
        } else {
            missing.insert(file.clone());
            (0, String::new())
        };
        hashes.insert(file, h.clone());
        Ok(h)
    };
    let mut w = ShardWriter::new(out, "embodied", schema.clone(), opts.shards.clone())?;
    for (b, block) in records.chunks(4096).enumerate() {
        let mut img_bytes = Vec::new();
        let mut img_hash = Vec::new();
        for r in block {
            for i in &r.images {
                let (bytes, h) = image_meta(i)?;
                img_bytes.push(bytes as i64);
                img_hash.push(h);
            }
        }
        let turn_fields = Fields::from(vec![
            Field::new("role", DataType::Utf8, false),
            Field::new("text", DataType::Utf8, false),
        ]);
        let img_fields = Fields::from(vec![
            Field::new("path", DataType::Utf8, false),
            Field::new("bytes", DataType::Int64, false),
            Field::new("xxh3", DataType::Utf8, false),
            Field::new("data", DataType::Binary, true),
        ]);
        let turns = block.iter().flat_map(|r| r.conversation.iter());
        let turns_arr = StructArray::new(
            turn_fields.clone(),
            vec![
                Arc::new(StringArray::from_iter_values(turns.clone().map(|t| t.0))),
                Arc::new(StringArray::from_iter_values(turns.map(|t| t.1.as_str()))),
            ],
            None,
        );
        let n_img: usize = block.iter().map(|r| r.images.len()).sum();
        let imgs_arr = StructArray::new(
            img_fields.clone(),
            vec![
                Arc::new(StringArray::from_iter_values(
                    block
                        .iter()
                        .flat_map(|r| r.images.iter().map(|s| s.as_str())),
                )),
                Arc::new(Int64Array::from(img_bytes)),
                Arc::new(StringArray::from_iter_values(img_hash.iter())),
                Arc::new(BinaryArray::from(vec![None::<&[u8]>; n_img])),
            ],
            None,
        );
        let base = (b * 4096) as i64;
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(
                block.iter().map(|_| opts.source_tag.as_str()),
            )),
            Arc::new(StringArray::from_iter_values(
                block.iter().map(|_| "embodied"),
            )),
            Arc::new(StringArray::from_iter_values(
                block.iter().map(|r| r.file.as_str()),
            )),
            Arc::new(Int64Array::from_iter_values(
                (0..block.len() as i64).map(|i| base + i),
            )),
            Arc::new(StringArray::from_iter_values(
                block.iter().map(|r| r.id.as_str()),
            )),
            Arc::new(ListArray::new(
                Arc::new(Field::new("item", DataType::Struct(turn_fields), true)),
                OffsetBuffer::from_lengths(block.iter().map(|r| r.conversation.len())),
                Arc::new(turns_arr),
                None,
            )),
            Arc::new(ListArray::new(
                Arc::new(Field::new("item", DataType::Struct(img_fields), true)),
                OffsetBuffer::from_lengths(block.iter().map(|r| r.images.len())),
                Arc::new(imgs_arr),
                None,
            )),
            Arc::new(StringArray::from(vec![None::<&str>; block.len()])),
        ];
        let rb = RecordBatch::try_new(schema.clone(), cols)
            .map_err(|e| MixError::Invalid(format!("building embodied vqa records: {e}")))?;
        w.write(&rb)?;
    }
    let written = w.finish()?;
    if !missing.is_empty() {
        tracing::warn!(
            "{} referenced videos are not under the video root (size and xxh3 left empty), e.g. {}",
            missing.len(),
            missing.iter().next().expect("non-empty")
        );
    }
    let mut m = Manifest::new(RecordKind::Vqa, shards::schema_fingerprint(&schema));
    for s in written {
        m.push_shard(s.file, s.rows, s.bytes, s.xxh3);
    }
    let (mb, mx) = shards::fsio::file_xxh3(&chunks.join(shards::MANIFEST_FILE))?;
    let config = json!({
        "generator": "embodied-templates-v1",
        "seed": opts.seed,
        "per_episode": opts.per_episode,
        "source": opts.source_tag,
        "chunks_manifest_xxh3": mx,
        "video_root": opts.video_root.as_ref().map(|p| p.display().to_string()),
    });
    m.attrs
        .insert("generator".into(), json!("embodied-templates-v1"));
    m.attrs.insert("records".into(), json!(records.len()));
    m.attrs.insert("episodes".into(), json!(episodes));
    m.attrs.insert("templates".into(), json!(by_template));
    m.attrs.insert("seed".into(), json!(opts.seed));
    m.attrs
        .insert("missing_videos".into(), json!(missing.len()));
    m.attrs.insert("skipped".into(), json!(0));
    m.attrs.insert(
        "chunks".into(),
        json!({"path": chunks.display().to_string(), "manifest_xxh3": mx}),
    );
    m.attrs.insert(
        "sources".into(),
        json!([{"source": opts.source_tag, "files": episodes, "records": records.len(), "skipped": 0}]),
    );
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
