//! Multiple-choice embodied reasoning questions grounded in the episodes'
//! own annotations, in ERIQ's record format.
//!
//! Templates that answer "what task is this" with the task string teach a
//! model to copy text; ERIQ instead asks it to choose among plausible
//! alternatives, which only works when the distractors are real
//! annotations (other sub-tasks of the same episode first, then of other
//! episodes and tasks) and nothing but the frames gives the answer away:
//! the correct letter is balanced per sub-task (exactly, block by block),
//! options are deduplicated, and the report states how often the correct
//! option is the longest. Episodes are split with the tokenizer's hash rule
//! (`xxh3("dataset/episode")`), so questions of evaluation episodes never
//! appear in the training records.
//!
//! Generators (ERIQ sub-task ids; the first camera's frames, evenly spaced):
//! - `QA_ACTION_UNDERSTANDING`: frames of one sub-task segment (of the whole
//!   episode where none are annotated): which sub-task (task) is this?
//! - `QA_SUBTASK_PLANNING`: frames of one segment: what comes next?
//! - `QA_TASK_PROGRESS`: one frame: how far along is the task (quarters)?
//!   The quarter asked about is balanced, so its letter is too.
//! - `QA_SUCCESS_DETECTION`: frames up to the segment's end (Yes) or to a
//!   step in its first half (No), one of each per segment asked about.
//! - `QA_DUALVIEW_MATCHING` (episodes with a second camera): a frame of the
//!   main camera, then four of another camera at moments at least an
//!   eighth of the episode apart: which one is the same moment?
//! - `QA_TRAJ_UNDERSTANDING` (datasets given a camera-parameter root, with
//!   end-effector positions in their state): which sequence of image
//!   points is the end effector's next path ([`trajectory`]).

mod trajectory;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use records::perm::{epoch_key, FeistelPermutation};
use serde_json::{json, Value};

use super::embodied::{read_chunks, write_records, ChunkInfo, EmbodiedOptions, Generator, Rec};
use crate::IngestError;

const GENERATOR: &str = "embodied-mc-v1";
const LETTERS: [&str; 4] = ["A", "B", "C", "D"];
const QUARTERS: [&str; 4] = ["0-25%", "25-50%", "50-75%", "75-100%"];
const ANSWER_LETTER: &str =
    "Please answer directly with only the letter of the correct option and nothing else.";

/// Options of [`make_reasoning`].
#[derive(Debug, Clone, PartialEq)]
pub struct ReasoningOptions {
    pub seed: u64,
    /// Questions per episode and generator.
    pub per_episode: u64,
    /// Share of episodes (by the split hash) held out for evaluation.
    pub eval_fraction: f64,
    /// Frames shown for questions about a span.
    pub frames: usize,
    /// The camera whose frames are shown (default: each chunk's first).
    pub camera: Option<String>,
    /// Dataset name -> AgiBot World root whose `parameters/` calibrate its
    /// cameras: enables the trajectory questions for that dataset.
    pub camera_params: Vec<(String, PathBuf)>,
    /// Width and height of the calibrated camera's images: trajectory
    /// points are pixels of this grid.
    pub image_size: (u32, u32),
    pub source_tag: String,
    pub shards: shards::ShardLimits,
}

impl Default for ReasoningOptions {
    fn default() -> Self {
        ReasoningOptions {
            seed: 0,
            per_episode: 2,
            eval_fraction: 0.2,
            frames: 4,
            camera: None,
            camera_params: Vec::new(),
            image_size: (640, 480),
            source_tag: "embodied_mc".into(),
            shards: Default::default(),
        }
    }
}

/// What was generated: per sub-task id the counts, for the report.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ReasoningReport {
    pub seed: u64,
    pub eval_fraction: f64,
    pub episodes: u64,
    pub eval_episodes: Vec<String>,
    pub train_records: u64,
    pub eval_records: u64,
    /// Sub-task id -> {train, eval, answers: {letter or Yes/No: count},
    /// correct_is_longest, options}.
    pub by_subtask: BTreeMap<String, SubtaskCounts>,
}

#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct SubtaskCounts {
    pub train: u64,
    pub eval: u64,
    pub answers: BTreeMap<String, u64>,
    /// Multiple-choice questions whose correct option is strictly the
    /// longest (chance is about 1 / options).
    pub correct_is_longest: u64,
    pub multiple_choice: u64,
}

/// One sub-task segment: consecutive chunks with the same sub-task text.
struct Segment<'a> {
    text: &'a str,
    /// Chunk positions, `[start, end)`.
    start: usize,
    end: usize,
}

struct Episode<'a> {
    camera: Option<&'a str>,
    dataset: &'a str,
    index: i64,
    chunks: &'a [ChunkInfo],
    segments: Vec<Segment<'a>>,
}

impl Episode<'_> {
    fn key(&self) -> String {
        format!("{}/{}", self.dataset, self.index)
    }

    fn instruction(&self) -> &str {
        &self.chunks[0].instruction
    }

    /// `n` chunk positions spread evenly over `[a, b]` (inclusive), distinct.
    fn spread(a: usize, b: usize, n: usize) -> Vec<usize> {
        let n = n.clamp(1, b - a + 1);
        let mut out: Vec<usize> = (0..n)
            .map(|i| if n == 1 { b } else { a + i * (b - a) / (n - 1) })
            .collect();
        out.dedup();
        out
    }

    /// The chosen camera's frame of each chunk position.
    fn images(&self, at: &[usize]) -> Vec<String> {
        at.iter()
            .filter_map(|&i| self.frame(i, self.camera))
            .collect()
    }

    /// Chunk `i`'s frame of `camera` (default the first) as an image path.
    fn frame(&self, i: usize, camera: Option<&str>) -> Option<String> {
        let c = &self.chunks[i];
        let k = match camera {
            Some(name) => c.cameras.iter().position(|n| n == name)?,
            None => 0,
        };
        c.frames.get(k).map(|(p, f)| records::frame_key(p, *f))
    }
}

fn segments(chunks: &[ChunkInfo]) -> Vec<Segment<'_>> {
    let mut out: Vec<Segment> = Vec::new();
    for (i, c) in chunks.iter().enumerate() {
        let Some(t) = c.subtask.as_deref() else {
            continue;
        };
        match out.last_mut() {
            Some(s) if s.text == t && s.end == i => s.end = i + 1,
            _ => out.push(Segment {
                text: t,
                start: i,
                end: i + 1,
            }),
        }
    }
    out
}

/// Where a question's answer is.
enum Answer {
    /// `options[0]`, to be placed at a balanced position.
    Placed,
    /// `options[i]`, options in their natural order (quarters).
    Fixed(usize),
    YesNo(bool),
}

/// A question before its options are placed.
struct Draft {
    subtask: &'static str,
    question: String,
    options: Vec<String>,
    answer: Answer,
    /// Chunk positions whose frames are shown.
    at: Vec<usize>,
    /// Image options: shown after `at`'s frames.
    views: Option<Views>,
    /// What the question was built from, beyond its frames (recorded in
    /// the ERIQ record's `source`).
    note: Option<Value>,
}

/// The frames of another camera offered as options (dual-view matching).
struct Views {
    /// The camera of `at`'s frame, and the one the options come from.
    main: String,
    other: String,
    /// Chunk positions of the options, the correct one first.
    at: Vec<usize>,
}

/// Option labels of image options (the first image is the reference).
const IMAGE_LABELS: [&str; 4] = [
    "the 2nd image",
    "the 3rd image",
    "the 4th image",
    "the 5th image",
];

/// The generator's state across episodes: seeded picks and the letter
/// counters that keep each sub-task's correct letters balanced.
struct Gen<'a> {
    opts: &'a ReasoningOptions,
    counters: BTreeMap<(&'static str, usize), u64>,
    /// Every sub-task text and every instruction, sorted, for distractors.
    pool_subtasks: Vec<&'a str>,
    pool_tasks: Vec<&'a str>,
}

impl<'a> Gen<'a> {
    fn pick(&self, what: &str, ep: &Episode, k: u64, among: u64) -> usize {
        let key = epoch_key(self.opts.seed, &format!("{}/{what}", ep.key()), 0);
        FeistelPermutation::new(among, key).apply(k) as usize
    }

    /// Up to three distractors: `near` (same episode) first, then `pool`,
    /// each distinct from the answer and each other (case and spacing
    /// ignored), in a seeded order.
    fn distractors(&self, answer: &str, near: &[&str], pool: &[&str], id: &str) -> Vec<String> {
        let norm = |s: &str| {
            s.split_whitespace()
                .collect::<Vec<_>>()
                .join(" ")
                .to_lowercase()
        };
        let mut seen: BTreeSet<String> = [norm(answer)].into();
        let mut out = Vec::new();
        for group in [near, pool] {
            let mut cands: Vec<&str> = Vec::new();
            for s in group {
                if seen.insert(norm(s)) {
                    cands.push(s);
                }
            }
            let key = epoch_key(self.opts.seed, id, 1);
            let perm = FeistelPermutation::new(cands.len() as u64, key);
            for k in 0..cands.len() as u64 {
                if out.len() == 3 {
                    return out;
                }
                out.push(cands[perm.apply(k) as usize].to_string());
            }
        }
        out
    }

    /// The correct option's position among `n`: block by block a seeded
    /// permutation of `0..n`, so every letter is correct equally often.
    /// `options` (correct one first) with the correct one moved to its
    /// balanced position, and that position.
    fn placed<T>(&mut self, subtask: &'static str, mut options: Vec<T>) -> (Vec<T>, usize) {
        let pos = self.place(subtask, options.len());
        let right = options.remove(0);
        options.insert(pos, right);
        (options, pos)
    }

    fn place(&mut self, subtask: &'static str, n: usize) -> usize {
        let c = self.counters.entry((subtask, n)).or_default();
        let (block, k) = (*c / n as u64, *c % n as u64);
        *c += 1;
        let key = epoch_key(self.opts.seed, &format!("{subtask}/{n}"), block);
        FeistelPermutation::new(n as u64, key).apply(k) as usize
    }

    fn action_understanding(&self, ep: &Episode<'a>, out: &mut Vec<Draft>) {
        let n = self.opts.frames;
        let spans: Vec<(usize, usize, &str)> = if ep.segments.is_empty() {
            vec![(0, ep.chunks.len() - 1, ep.instruction())]
        } else {
            ep.segments
                .iter()
                .map(|s| (s.start, s.end - 1, s.text))
                .collect()
        };
        let near: Vec<&str> = ep.segments.iter().map(|s| s.text).collect();
        let pool = if ep.segments.is_empty() {
            &self.pool_tasks
        } else {
            &self.pool_subtasks
        };
        for k in 0..self.opts.per_episode.min(spans.len() as u64) {
            let (a, b, text) =
                spans[self.pick("QA_ACTION_UNDERSTANDING", ep, k, spans.len() as u64)];
            let id = format!("{}/au/{k}", ep.key());
            let d = self.distractors(text, &near, pool, &id);
            if d.is_empty() {
                continue;
            }
            out.push(Draft {
                subtask: "QA_ACTION_UNDERSTANDING",
                question: "In the video, what action is robot performing?".into(),
                options: std::iter::once(text.to_string()).chain(d).collect(),
                answer: Answer::Placed,
                at: Episode::spread(a, b, n),
                views: None,
                note: None,
            });
        }
    }

    fn subtask_planning(&self, ep: &Episode<'a>, out: &mut Vec<Draft>) {
        let pairs: Vec<(&Segment, &Segment)> = ep
            .segments
            .windows(2)
            .map(|w| (&w[0], &w[1]))
            .filter(|(a, b)| a.text != b.text)
            .collect();
        let near: Vec<&str> = ep.segments.iter().map(|s| s.text).collect();
        for k in 0..self.opts.per_episode.min(pairs.len() as u64) {
            let (cur, next) = pairs[self.pick("QA_SUBTASK_PLANNING", ep, k, pairs.len() as u64)];
            let id = format!("{}/sp/{k}", ep.key());
            let d = self.distractors(next.text, &near, &self.pool_subtasks, &id);
            if d.is_empty() {
                continue;
            }
            out.push(Draft {
                subtask: "QA_SUBTASK_PLANNING",
                question: format!(
                    "The robot's task is: {} Based on the video, what should the robot do next?",
                    ep.instruction()
                ),
                options: std::iter::once(next.text.to_string()).chain(d).collect(),
                answer: Answer::Placed,
                at: Episode::spread(cur.start, cur.end - 1, self.opts.frames),
                views: None,
                note: None,
            });
        }
    }

    fn task_progress(&mut self, ep: &Episode<'a>, out: &mut Vec<Draft>) {
        let frames = ep.chunks.last().map_or(1, |c| c.start_frame + 1);
        let quarter = |c: &ChunkInfo| ((c.start_frame * 4) / frames).clamp(0, 3) as usize;
        for k in 0..self.opts.per_episode {
            // The quarter asked about comes from the balanced counter.
            let q = self.place("QA_TASK_PROGRESS", 4);
            let inside: Vec<usize> = (0..ep.chunks.len())
                .filter(|&i| quarter(&ep.chunks[i]) == q)
                .collect();
            if inside.is_empty() {
                continue;
            }
            let i = inside[self.pick("QA_TASK_PROGRESS", ep, k, inside.len() as u64)];
            out.push(Draft {
                subtask: "QA_TASK_PROGRESS",
                question: format!(
                    "The robot's task is: {} How much of the task has the robot completed?",
                    ep.instruction()
                ),
                options: QUARTERS.iter().map(|s| s.to_string()).collect(),
                answer: Answer::Fixed(q),
                at: vec![i],
                views: None,
                note: None,
            });
        }
    }

    fn success_detection(&self, ep: &Episode<'a>, out: &mut Vec<Draft>) {
        let spans: Vec<(usize, usize, &str)> = if ep.segments.is_empty() {
            vec![(0, ep.chunks.len(), ep.instruction())]
        } else {
            ep.segments
                .iter()
                .map(|s| (s.start, s.end, s.text))
                .collect()
        };
        for k in 0..self.opts.per_episode.min(spans.len() as u64) {
            let (a, b, text) = spans[self.pick("QA_SUCCESS_DETECTION", ep, k, spans.len() as u64)];
            if b - a < 4 {
                continue;
            }
            let mid = a + (b - a) / 2 - 1;
            let early = a + self.pick("QA_SUCCESS_DETECTION/no", ep, k, (mid - a + 1) as u64);
            for (yes, to) in [(true, b - 1), (false, early)] {
                out.push(Draft {
                    subtask: "QA_SUCCESS_DETECTION",
                    question: format!(
                        "In the video, has the robot finished the action: \"{text}\"?(Yes/No)"
                    ),
                    options: Vec::new(),
                    answer: Answer::YesNo(yes),
                    at: Episode::spread(a, to, self.opts.frames),
                    views: None,
                    note: None,
                });
            }
        }
    }
}

impl<'a> Gen<'a> {
    fn dual_view(&self, ep: &Episode<'a>, out: &mut Vec<Draft>) {
        let n = ep.chunks.len();
        let first = &ep.chunks[0];
        let main = match ep.camera {
            Some(name) => first.cameras.iter().position(|c| c == name),
            None => Some(0),
        };
        // Another camera whose frames are different images (not a second
        // name for the same stream).
        let other = main.and_then(|m| {
            (0..first.cameras.len()).find(|&k| k != m && first.frames[k] != first.frames[m])
        });
        let (Some(main), Some(other), true) = (main, other, n >= 16) else {
            return;
        };
        let gap = n / 8;
        for k in 0..self.opts.per_episode {
            let s = self.pick("QA_DUALVIEW_MATCHING", ep, k, n as u64);
            // Distractor moments at least n/8 steps from it and each other.
            let far: Vec<usize> = (0..8)
                .map(|j| j * gap + gap / 2)
                .filter(|&i| i.abs_diff(s) >= gap)
                .collect();
            let key = epoch_key(self.opts.seed, &format!("{}/dv/{k}", ep.key()), 0);
            let order = FeistelPermutation::new(far.len() as u64, key);
            let mut picked = vec![s];
            for j in 0..far.len() as u64 {
                let i = far[order.apply(j) as usize];
                if picked.len() < 4 && picked.iter().all(|&p| p.abs_diff(i) >= gap) {
                    picked.push(i);
                }
            }
            if picked.len() < 2 {
                continue;
            }
            let (a, b) = (&first.cameras[main], &first.cameras[other]);
            out.push(Draft {
                subtask: "QA_DUALVIEW_MATCHING",
                question: format!(
                    "The first image is from the {a} camera. Which of the other images, from the {b} camera, was taken at the same moment?"
                ),
                options: Vec::new(),
                answer: Answer::Placed,
                at: vec![s],
                views: Some(Views {
                    main: a.clone(),
                    other: b.clone(),
                    at: picked,
                }),
                note: None,
            });
        }
    }
}

/// A finished question: the prompt as ERIQ writes it and its answer.
struct Question {
    subtask: &'static str,
    prompt: String,
    answer: String,
    images: Vec<String>,
    start_frames: Vec<i64>,
    /// Cameras of the frames shown, where they are not all the same one.
    cameras: Vec<String>,
    /// Multiple choice with the correct option strictly the longest.
    longest: Option<bool>,
    note: Option<Value>,
}

impl Gen<'_> {
    fn finish(&mut self, ep: &Episode, d: Draft) -> Question {
        let mut at = d.at;
        let mut images = ep.images(&at);
        let mut cameras = Vec::new();
        let (options, correct) = match (d.answer, d.views) {
            (Answer::YesNo(yes), _) => {
                let tags = "<image>\n".repeat(images.len());
                return Question {
                    subtask: d.subtask,
                    prompt: format!("{tags}{}", d.question),
                    answer: if yes { "Yes" } else { "No" }.into(),
                    images,
                    start_frames: at.iter().map(|&i| ep.chunks[i].start_frame).collect(),
                    cameras,
                    longest: None,
                    note: d.note,
                };
            }
            (Answer::Placed, Some(v)) => {
                let (views, pos) = self.placed(d.subtask, v.at);
                cameras = std::iter::once(v.main)
                    .chain(views.iter().map(|_| v.other.clone()))
                    .collect();
                images.extend(views.iter().filter_map(|&i| ep.frame(i, Some(&v.other))));
                at.extend(views.iter().copied());
                let labels = IMAGE_LABELS[..views.len()].iter();
                (labels.map(|s| s.to_string()).collect(), pos)
            }
            (Answer::Fixed(i), _) => (d.options, i),
            (Answer::Placed, None) => self.placed(d.subtask, d.options),
        };
        let tags = "<image>\n".repeat(images.len());
        let listed: String = options
            .iter()
            .zip(LETTERS)
            .map(|(o, l)| format!("{l}. {o}\n"))
            .collect();
        let len = |s: &String| s.chars().count();
        let longest = options
            .iter()
            .enumerate()
            .all(|(i, o)| i == correct || len(o) < len(&options[correct]));
        Question {
            subtask: d.subtask,
            prompt: format!("{tags}{}\n{listed}{ANSWER_LETTER}", d.question),
            answer: LETTERS[correct].into(),
            images,
            start_frames: at.iter().map(|&i| ep.chunks[i].start_frame).collect(),
            cameras,
            longest: Some(longest),
            note: d.note,
        }
    }
}

/// Whether an episode is held out: the tokenizer's split rule (its
/// position in [0, 1) from xxh3 of "dataset/episode") below the fraction.
fn split_point(key: &str) -> f64 {
    (xxhash_rust::xxh3::xxh3_64(key.as_bytes()) >> 11) as f64 / (1u64 << 53) as f64
}

/// Builds the multiple-choice set from the chunk dataset at `chunks`:
/// `out/train` (a `vqa` dataset of the training episodes' questions) and
/// `out/eriq` (the evaluation episodes' questions as ERIQ JSON, one file
/// per sub-task, and its `subtasks.yaml`), plus `out/report.json`.
pub fn make_reasoning(
    chunks: &Path,
    out: &Path,
    opts: &ReasoningOptions,
) -> Result<ReasoningReport, IngestError> {
    if opts.per_episode == 0 || opts.frames == 0 {
        return Err(IngestError::config(
            "per_episode",
            "per_episode and frames must be >= 1",
        ));
    }
    if !(0.0..1.0).contains(&opts.eval_fraction) {
        return Err(IngestError::config("eval_fraction", "must be in [0, 1)"));
    }
    let mut by_episode = read_chunks(chunks)?;
    for c in by_episode.values_mut() {
        c.sort_by_key(|c| c.start_frame);
    }
    let episodes: Vec<Episode> = by_episode
        .iter()
        .map(|((d, i), c)| Episode {
            camera: opts.camera.as_deref(),
            dataset: d,
            index: *i,
            chunks: c,
            segments: segments(c),
        })
        .collect();
    if let Some(name) = &opts.camera {
        let known: BTreeSet<&str> = episodes
            .iter()
            .flat_map(|e| {
                e.chunks
                    .iter()
                    .flat_map(|c| c.cameras.iter().map(String::as_str))
            })
            .collect();
        if !known.contains(name.as_str()) {
            return Err(IngestError::config(
                "camera",
                format!(
                    "no chunk has camera {name:?} (cameras: {})",
                    known.into_iter().collect::<Vec<_>>().join(", ")
                ),
            ));
        }
    }
    let traj = trajectory_data(chunks, opts, &episodes)?;
    let held_out = held_out(&episodes, opts.eval_fraction);
    let mut gen = Gen {
        opts,
        counters: BTreeMap::new(),
        pool_subtasks: sorted_unique(
            episodes
                .iter()
                .flat_map(|e| e.segments.iter().map(|s| s.text)),
        ),
        pool_tasks: sorted_unique(episodes.iter().map(|e| e.instruction())),
    };
    let mut report = ReasoningReport {
        seed: opts.seed,
        eval_fraction: opts.eval_fraction,
        episodes: episodes.len() as u64,
        eval_episodes: held_out.iter().map(|&i| episodes[i].key()).collect(),
        ..Default::default()
    };
    let (mut train, mut eval) = (Vec::new(), BTreeMap::<&str, Vec<Value>>::new());
    for (e, ep) in episodes.iter().enumerate() {
        let mut drafts = Vec::new();
        gen.action_understanding(ep, &mut drafts);
        gen.subtask_planning(ep, &mut drafts);
        gen.task_progress(ep, &mut drafts);
        gen.success_detection(ep, &mut drafts);
        gen.dual_view(ep, &mut drafts);
        if let Some(t) = &traj {
            gen.trajectory(ep, t, &mut drafts)?;
        }
        let is_eval = held_out.contains(&e);
        for d in drafts {
            let q = gen.finish(ep, d);
            count(&mut report, &q, is_eval);
            if is_eval {
                let list = eval.entry(q.subtask).or_default();
                list.push(eriq_record(ep, &q, list.len() + 1));
            } else {
                train.push(train_record(ep, &q, train.len()));
            }
        }
    }
    report.train_records = train.len() as u64;
    report.eval_records = eval.values().map(|v| v.len() as u64).sum();
    write_train(chunks, out, opts, &train, &report)?;
    write_eriq(out, &eval)?;
    let path = out.join("report.json");
    let text = serde_json::to_string_pretty(&report).expect("report serializes") + "\n";
    std::fs::write(&path, text).map_err(|e| IngestError::io(&path, e))?;
    Ok(report)
}

/// The calibration roots, statistics and arm slots trajectory questions
/// need; `None` when no root is given. A root for a dataset the chunks do
/// not have is a config error naming the ones they have.
fn trajectory_data(
    chunks: &Path,
    opts: &ReasoningOptions,
    episodes: &[Episode],
) -> Result<Option<trajectory::TrajData>, IngestError> {
    if opts.camera_params.is_empty() {
        return Ok(None);
    }
    let known: BTreeSet<&str> = episodes.iter().map(|e| e.dataset).collect();
    for (name, _) in &opts.camera_params {
        if !known.contains(name.as_str()) {
            return Err(IngestError::config(
                "camera_params",
                format!(
                    "the chunks have no dataset {name:?} (datasets: {})",
                    known.iter().copied().collect::<Vec<_>>().join(", ")
                ),
            ));
        }
    }
    use records::KindAttrs;
    let ds = records::ChunkAttrs::open(chunks)?;
    let stats_path = chunks.join("stats.json");
    Ok(Some(trajectory::TrajData {
        roots: opts.camera_params.iter().cloned().collect(),
        stats: records::StatsFile::load(&stats_path)?,
        stats_path,
        arms: trajectory::TrajData::arms(&ds.attrs.slot_names),
        horizon: ds.attrs.horizon,
        image_size: opts.image_size,
    }))
}

fn sorted_unique<'a>(it: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let set: BTreeSet<&str> = it.collect();
    set.into_iter().collect()
}

/// Episode positions held out for evaluation: split point below the
/// fraction, and with two or more episodes at least one each way.
fn held_out(episodes: &[Episode], fraction: f64) -> BTreeSet<usize> {
    let points: Vec<f64> = episodes.iter().map(|e| split_point(&e.key())).collect();
    let mut out: BTreeSet<usize> = (0..points.len())
        .filter(|&i| points[i] < fraction)
        .collect();
    let lowest = (0..points.len()).min_by(|&a, &b| points[a].total_cmp(&points[b]));
    if fraction > 0.0 && out.is_empty() && points.len() >= 2 {
        out.extend(lowest);
    }
    if out.len() == points.len() && points.len() >= 2 {
        let highest = (0..points.len()).max_by(|&a, &b| points[a].total_cmp(&points[b]));
        if let Some(h) = highest {
            out.remove(&h);
        }
    }
    out
}

fn count(report: &mut ReasoningReport, q: &Question, is_eval: bool) {
    let c = report.by_subtask.entry(q.subtask.to_string()).or_default();
    if is_eval {
        c.eval += 1;
    } else {
        c.train += 1;
    }
    *c.answers.entry(q.answer.clone()).or_default() += 1;
    if let Some(l) = q.longest {
        c.multiple_choice += 1;
        c.correct_is_longest += l as u64;
    }
}

fn eriq_record(ep: &Episode, q: &Question, n: usize) -> Value {
    json!({
        "id": format!("{}:{n}", q.subtask),
        "image": q.images,
        "conversations": [
            {"from": "human", "value": q.prompt},
            {"from": "gpt", "value": q.answer},
        ],
        "gt_answer": q.answer,
        "source": source(ep, q),
    })
}

fn source(ep: &Episode, q: &Question) -> Value {
    let mut s =
        json!({"dataset": ep.dataset, "episode_index": ep.index, "start_frames": q.start_frames});
    if !q.cameras.is_empty() {
        s["cameras"] = json!(q.cameras);
    }
    if let Some(n) = &q.note {
        s["trajectory"] = n.clone();
    }
    s
}

fn train_record(ep: &Episode, q: &Question, n: usize) -> Rec {
    Rec {
        id: format!("{}:{}:{}:{n}", q.subtask, ep.dataset, ep.index),
        file: format!("{}/episode_{}", ep.dataset, ep.index),
        conversation: vec![("user", q.prompt.clone()), ("assistant", q.answer.clone())],
        images: q.images.clone(),
    }
}

fn write_train(
    chunks: &Path,
    out: &Path,
    opts: &ReasoningOptions,
    records: &[Rec],
    report: &ReasoningReport,
) -> Result<(), IngestError> {
    let dir = out.join("train");
    std::fs::create_dir_all(&dir).map_err(|e| IngestError::io(&dir, e))?;
    let by_subtask: BTreeMap<String, u64> = report
        .by_subtask
        .iter()
        .map(|(k, c)| (k.clone(), c.train))
        .collect();
    let emb = EmbodiedOptions {
        seed: opts.seed,
        per_episode: opts.per_episode,
        source_tag: opts.source_tag.clone(),
        video_root: None,
        shards: opts.shards.clone(),
    };
    let generator = Generator {
        name: GENERATOR,
        config: json!({
            "per_episode": opts.per_episode,
            "eval_fraction": opts.eval_fraction,
            "frames": opts.frames,
            "eval_episodes": report.eval_episodes,
        }),
    };
    let train_episodes = report.episodes - report.eval_episodes.len() as u64;
    write_records(
        chunks,
        &dir,
        &emb,
        records,
        train_episodes,
        &by_subtask,
        &generator,
    )
}

/// One ERIQ JSON file per sub-task and the `subtasks.yaml` listing them.
fn write_eriq(out: &Path, eval: &BTreeMap<&str, Vec<Value>>) -> Result<(), IngestError> {
    let dir = out.join("eriq");
    std::fs::create_dir_all(&dir).map_err(|e| IngestError::io(&dir, e))?;
    let mut yaml = String::from("datasets:\n");
    for (subtask, records) in eval {
        let file = format!("{subtask}.json");
        let path = dir.join(&file);
        let text = serde_json::to_string_pretty(records).expect("records serialize") + "\n";
        std::fs::write(&path, text).map_err(|e| IngestError::io(&path, e))?;
        yaml.push_str(&format!(
            "- json_path: {file}\n  sampling_strategy: all\n  data_modality: video\n"
        ));
    }
    let path = dir.join("subtasks.yaml");
    std::fs::write(&path, yaml).map_err(|e| IngestError::io(&path, e))
}
