//! `pipeline validate`: what is wrong with a dataset, found before a day of
//! training finds it. Every source type ingest reads is checked the same
//! way, through its [`Source`]: episodes are read in raw units (one at a
//! time, so one bad episode is one finding, not the end of the run) and
//! nothing is written.
//!
//! The checks and their thresholds follow lerobot-doctor's where it has
//! one (the tool people already run on LeRobot datasets), so the two agree
//! on the same data; the tests compare them on the bundled G1 dataset:
//!
//! * `read`: an episode that does not read (missing or damaged file, NaN or
//!   Inf, timestamps that go backwards, counts that disagree with the
//!   metadata), naming file, episode and frame. Error.
//! * `episodes`: shorter than the chunk horizon (its chunks are padded;
//!   warning); longer than the mean + 3 standard deviations of the lengths
//!   (warning, lerobot-doctor's rule).
//! * `temporal`: steps more than 1.5 control periods apart (gaps; warning)
//!   and step jitter above 10% of the period (info); for recordings, per
//!   mapped topic before resampling, steps longer than 1.5 times the
//!   topic's median step (warning) and messages out of time order or at a
//!   repeated time (info).
//! * `constant`: a dimension with one value in every frame of every
//!   episode (warning: an unused or dead channel, normalized to 0).
//! * `stuck`: a dimension that moves but is unchanged between more than 80%
//!   of consecutive frames, in more than 80% of the episodes
//!   (lerobot-doctor's rule; warning).
//! * `clipped`: more than 5% of a moving dimension's frames sit exactly at
//!   its minimum or its maximum (saturation, or a gripper's end stops;
//!   info; a warning above half the frames, where lerobot-doctor warns).
//! * `jumps`: a step larger than half the dimension's whole range (warning).
//! * `outliers`: values more than 10 standard deviations from the
//!   dimension's mean over the dataset (lerobot-doctor's rule; warning,
//!   listing the episodes).
//! * `frozen`: the whole action row repeats for 5% of an episode or more in
//!   one run (lerobot-doctor's rule; warning).
//! * `duplicates`: episodes whose first and last 10 action frames and length
//!   agree to 1e-6 (lerobot-doctor's fingerprint; warning).
//! * `shift`: a dimension whose mean over the last quarter of the episodes
//!   is more than 3 standard deviations of the first quarter away from the
//!   first quarter's mean (lerobot-doctor's rule; warning).
//! * `schema`: a data file whose columns (names and Arrow types, from its
//!   own footer) differ from the most common set among the dataset's files
//!   (LeRobot; warning).
//! * `metadata`: a total the metadata declares (`meta/info.json`'s
//!   `total_episodes`, `total_frames`) that its episode list contradicts
//!   (error).
//! * `videos`: an episode's video file that is not there (error, one
//!   finding per camera listing the episodes; frames stored inside the
//!   episode's own file, as RLDS and HDF5 store them, are read with it);
//!   each existing file probed with ffmpeg: a container that does not
//!   open, or a first or last shown frame that does not decode (error),
//!   fewer frames than the episodes show (error), a frame count more than
//!   2 off the episodes' frames or a rate more than 1 fps off the
//!   dataset's (warnings, lerobot-doctor's rules).
//!
//! Everything is accumulated per episode (sums, extremes, counts), so
//! memory is one episode plus a few numbers per episode and dimension.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::sources::{open_source, Episode, Source};

pub mod plots;
use crate::{IngestConfig, IngestError};

/// How bad a finding is. `Error`: the data is wrong or missing; `Warning`:
/// likely to hurt training; `Info`: worth a look.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    Info,
    Warning,
    Error,
}

/// One thing found, and where.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Finding {
    pub severity: Severity,
    pub check: &'static str,
    pub source: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub episode: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frame: Option<usize>,
    /// `action[3]`, `state[17]`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dimension: Option<String>,
    /// Episodes the finding covers, when it is about several.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub episodes: Vec<i64>,
    pub message: String,
}

/// What was read of one source.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SourceSummary {
    pub name: String,
    #[serde(rename = "type")]
    pub kind: String,
    pub fps: f64,
    pub episodes: usize,
    pub episodes_read: usize,
    pub frames: u64,
    pub action_dim: usize,
    pub state_dim: usize,
    /// Frames per episode read, for the report's plot.
    #[serde(skip)]
    pub lengths: Vec<u64>,
    /// Per field (action, state), each dimension's range, for the plot.
    #[serde(skip)]
    pub ranges: [Vec<plots::DimRange>; 2],
}

/// The whole result (`--json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ValidateReport {
    pub format: &'static str,
    pub version: u32,
    pub horizon: usize,
    pub sources: Vec<SourceSummary>,
    pub findings: Vec<Finding>,
}

impl ValidateReport {
    pub fn count(&self, s: Severity) -> usize {
        self.findings.iter().filter(|f| f.severity == s).count()
    }
    /// The worst severity found, if any.
    pub fn worst(&self) -> Option<Severity> {
        self.findings.iter().map(|f| f.severity).max()
    }
}

/// How `validate` runs.
#[derive(Debug, Clone, Default)]
pub struct ValidateOptions {
    /// The ffmpeg that probes video files (none: videos are checked for
    /// existence only, and an info finding says so).
    pub ffmpeg: Option<PathBuf>,
    pub decode: VideoDecode,
}

/// How much of each existing video file is decoded.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum VideoDecode {
    /// Header and packet count only.
    None,
    /// Also the first and the last frame the episodes show.
    #[default]
    Sample,
    /// Every frame (about a second per minute of 640x480 AV1).
    All,
}

/// Checks every source of `cfg`, reading each episode once.
pub fn validate(cfg: &IngestConfig, opts: &ValidateOptions) -> Result<ValidateReport, IngestError> {
    let mut sources = Vec::new();
    let mut findings = Vec::new();
    for sc in &cfg.sources {
        let src = open_source(sc)?;
        let mut v = SourceChecks::new(src.as_ref(), cfg.chunk.horizon);
        v.declared(src.as_ref());
        v.schemas(src.as_ref());
        v.read_all(src.as_ref(), &sc.path);
        v.probe_videos(&sc.path, opts);
        // The `type =` spelling of the config.
        let kind = serde_json::to_value(sc.kind)
            .ok()
            .and_then(|k| k.as_str().map(String::from))
            .unwrap_or_default();
        let (summary, found) = v.finish(src.as_ref(), kind);
        sources.push(summary);
        findings.extend(found);
    }
    findings.sort_by(|a, b| {
        b.severity
            .cmp(&a.severity)
            .then_with(|| a.source.cmp(&b.source))
            .then_with(|| a.check.cmp(b.check))
            .then_with(|| a.episode.cmp(&b.episode))
    });
    Ok(ValidateReport {
        format: "vla-validate",
        version: 1,
        horizon: cfg.chunk.horizon,
        sources,
        findings,
    })
}

/// Per-episode, per-dimension facts of one field (action or state).
#[derive(Default, Clone)]
struct DimStats {
    min: f64,
    max: f64,
    at_min: u64,
    at_max: u64,
    sum: f64,
    sumsq: f64,
    /// Largest |step| and the frame it lands on.
    max_step: f64,
    max_step_frame: usize,
    /// Share of consecutive frames with no change.
    unchanged: f64,
}

struct EpisodeFacts {
    index: i64,
    frames: usize,
    /// Longest run of steps whose whole action row repeats the previous one.
    frozen_run: usize,
    fields: [Vec<DimStats>; 2],
    fingerprint: Vec<f64>,
}

struct SourceChecks {
    name: String,
    fps: f64,
    horizon: usize,
    dims: [usize; 2],
    episodes: Vec<EpisodeFacts>,
    findings: Vec<Finding>,
    missing_videos: BTreeMap<String, Vec<i64>>,
    /// Existing video files, by path under the source root.
    video_files: BTreeMap<String, VideoUse>,
}

/// What the episodes read from one video file.
#[derive(Debug, Default)]
struct VideoUse {
    camera: String,
    fps: f64,
    episodes: Vec<i64>,
    /// Frames of those episodes, summed (lerobot-doctor's expectation).
    frames: u64,
    /// One past the last frame any of them shows, and which episode.
    end: u64,
    end_episode: i64,
    /// The file time of the first frame of the first episode.
    first_time: f64,
}

const FIELDS: [&str; 2] = ["action", "state"];

impl SourceChecks {
    fn new(src: &dyn Source, horizon: usize) -> Self {
        SourceChecks {
            name: src.name().to_string(),
            fps: src.fps(),
            horizon,
            dims: [src.action_dim(), src.state_dim()],
            episodes: Vec::new(),
            findings: Vec::new(),
            missing_videos: BTreeMap::new(),
            video_files: BTreeMap::new(),
        }
    }

    /// Data files whose columns differ from the most common set: a column
    /// missing, added, or of another type (schema drift across episodes).
    fn schemas(&mut self, src: &dyn Source) {
        let files = src.file_schemas();
        let mut counts: BTreeMap<&Vec<(String, String)>, usize> = BTreeMap::new();
        for (_, s) in &files {
            *counts.entry(s).or_default() += 1;
        }
        let Some((&common, _)) = counts.iter().max_by_key(|(_, n)| **n) else {
            return;
        };
        let types: BTreeMap<&str, &str> = common
            .iter()
            .map(|(n, t)| (n.as_str(), t.as_str()))
            .collect();
        for (file, cols) in files.iter().filter(|(_, s)| s != common) {
            let mine: BTreeMap<&str, &str> =
                cols.iter().map(|(n, t)| (n.as_str(), t.as_str())).collect();
            let mut diff = Vec::new();
            for (n, t) in &types {
                match mine.get(n) {
                    None => diff.push(format!("no column {n}")),
                    Some(m) if m != t => diff.push(format!("{n} is {m}, not {t}")),
                    _ => {}
                }
            }
            diff.extend(
                mine.keys()
                    .filter(|n| !types.contains_key(*n))
                    .map(|n| format!("extra column {n}")),
            );
            if diff.is_empty() {
                diff.push("the same columns in another order".into());
            }
            let mut f = self.finding(
                Severity::Warning,
                "schema",
                format!(
                    "columns differ from the other {} file(s): {}",
                    counts[common],
                    diff.join("; ")
                ),
            );
            f.file = Some(file.clone());
            self.findings.push(f);
        }
    }

    /// The metadata's declared totals against what it lists.
    fn declared(&mut self, src: &dyn Source) {
        for c in src.declared_counts() {
            if c.declared != c.counted {
                let mut f = self.finding(
                    Severity::Error,
                    "metadata",
                    format!(
                        "{} is {}, but {} counts {}",
                        c.key, c.declared, c.counted_from, c.counted
                    ),
                );
                f.file = Some(c.file);
                self.findings.push(f);
            }
        }
    }

    fn finding(&self, severity: Severity, check: &'static str, message: String) -> Finding {
        Finding {
            severity,
            check,
            source: self.name.clone(),
            file: None,
            episode: None,
            frame: None,
            dimension: None,
            episodes: Vec::new(),
            message,
        }
    }

    fn read_all(&mut self, src: &dyn Source, root: &Path) {
        for r in src.episodes() {
            let mut inputs = Vec::new();
            // A recording is one listed entry and reads as its segments.
            let mut got = Vec::new();
            let res = src.read(std::slice::from_ref(r), &mut inputs, &mut |ep| {
                got.push(ep);
                Ok(())
            });
            match res {
                Ok(()) if !got.is_empty() => got.iter().for_each(|ep| self.episode(ep, root)),
                Ok(()) => {
                    let mut f = self.finding(
                        Severity::Warning,
                        "read",
                        format!(
                            "listed in the metadata ({} frames) but read as no episode",
                            r.frames
                        ),
                    );
                    f.episode = Some(r.index);
                    f.file = Some(r.file.clone());
                    self.findings.push(f);
                }
                Err(e) => self.read_error(&e, r.index),
            }
        }
    }

    fn read_error(&mut self, e: &IngestError, index: i64) {
        let mut f = self.finding(Severity::Error, "read", e.to_string());
        f.episode = Some(index);
        // The file, where the error names one, beside the message.
        let parts = e.to_failure();
        if let Some(file) = parts.file {
            f.file = Some(file);
            f.message = match parts.record {
                Some(r) => format!("{r}: {}", parts.reason),
                None => parts.reason,
            };
        }
        if let IngestError::Episode {
            path,
            episode,
            frame,
            reason,
        } = e
        {
            f.file = Some(path.display().to_string());
            f.episode = Some(*episode);
            f.frame = *frame;
            f.message = reason.clone();
        }
        self.findings.push(f);
    }

    fn episode(&mut self, ep: &Episode, root: &Path) {
        let n = ep.frames();
        self.timing(ep);
        self.topic_timing(ep);
        for v in &ep.videos {
            // A file reference (`videos/.../episode_000001.mp4`, a bag); RLDS
            // and HDF5 frames are records inside the episode's own file.
            let is_file = Path::new(&v.path).extension().is_some();
            if is_file && !root.join(&v.path).exists() {
                self.missing_videos
                    .entry(v.camera.clone())
                    .or_default()
                    .push(ep.index);
            } else if is_file && v.recorded.is_empty() {
                let u = self.video_files.entry(v.path.clone()).or_default();
                if u.episodes.is_empty() {
                    (u.camera, u.fps, u.first_time) = (v.camera.clone(), v.fps, v.time_offset);
                }
                u.episodes.push(ep.index);
                u.frames += n as u64;
                let end = (v.time_offset * v.fps).round() as u64 + n as u64;
                if end > u.end {
                    (u.end, u.end_episode) = (end, ep.index);
                }
            }
        }
        let fields = [
            dim_stats(&ep.action, ep.action_dim, n),
            dim_stats(&ep.state, ep.state_dim, n),
        ];
        let k = n.min(10) * ep.action_dim;
        let mut fingerprint: Vec<f64> = ep.action[..k].iter().take(20).map(|&v| v as f64).collect();
        fingerprint.extend(
            ep.action[ep.action.len() - k..]
                .iter()
                .take(20)
                .map(|&v| v as f64),
        );
        fingerprint.push(n as f64);
        self.episodes.push(EpisodeFacts {
            index: ep.index,
            frames: n,
            frozen_run: frozen_run(&ep.action, ep.action_dim),
            fields,
            fingerprint,
        });
    }

    /// A recording's topics before resampling: gaps against each topic's
    /// own median step (warning) and messages out of time order or at a
    /// repeated time (info; they are sorted, the later of a repeat kept).
    fn topic_timing(&mut self, ep: &Episode) {
        for t in &ep.timing {
            let mut found = Vec::new();
            if t.gaps > 0 {
                found.push((
                    Severity::Warning,
                    format!(
                        "{} gap(s) longer than 1.5 times its median step ({:.2} ms); the longest {:.4} s",
                        t.gaps,
                        t.median_step_s * 1e3,
                        t.max_step_s
                    ),
                ));
            }
            if t.out_of_order + t.repeated > 0 {
                found.push((
                    Severity::Info,
                    format!(
                        "{} of {} messages out of time order, {} at a repeated time",
                        t.out_of_order, t.messages, t.repeated
                    ),
                ));
            }
            for (severity, message) in found {
                let mut f = self.finding(
                    severity,
                    "temporal",
                    format!("topic {}: {message}", t.topic),
                );
                f.episode = Some(ep.index);
                f.file = Some(ep.file.display().to_string());
                f.dimension = Some(t.topic.clone());
                self.findings.push(f);
            }
        }
    }

    /// Gaps and jitter of one episode's timestamps.
    fn timing(&mut self, ep: &Episode) {
        let period = 1.0 / self.fps;
        let dts: Vec<f64> = ep.timestamps.windows(2).map(|w| w[1] - w[0]).collect();
        let gaps: Vec<usize> = (0..dts.len()).filter(|&i| dts[i] > 1.5 * period).collect();
        if let Some(&first) = gaps.first() {
            let mut f = self.finding(
                Severity::Warning,
                "temporal",
                format!(
                    "{} gap(s) longer than 1.5 control periods ({:.4} s at {} fps); the first, {:.4} s, before frame {}",
                    gaps.len(),
                    1.5 * period,
                    self.fps,
                    dts[first],
                    first + 1
                ),
            );
            f.episode = Some(ep.index);
            f.frame = Some(first + 1);
            self.findings.push(f);
        }
        if dts.len() >= 2 {
            let mean = dts.iter().sum::<f64>() / dts.len() as f64;
            let sd =
                (dts.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / dts.len() as f64).sqrt();
            if sd > 0.1 * period {
                let mut f = self.finding(
                    Severity::Info,
                    "temporal",
                    format!(
                        "step jitter {:.2} ms (standard deviation) is {:.0}% of the {:.2} ms period",
                        sd * 1e3,
                        100.0 * sd / period,
                        period * 1e3
                    ),
                );
                f.episode = Some(ep.index);
                self.findings.push(f);
            }
        }
    }

    fn finish(mut self, src: &dyn Source, kind: String) -> (SourceSummary, Vec<Finding>) {
        self.lengths();
        for (field, name) in FIELDS.iter().enumerate() {
            for d in 0..self.dims[field] {
                self.dimension(field, d, &format!("{name}[{d}]"));
            }
        }
        self.frozen();
        self.duplicates();
        self.videos();
        let summary = SourceSummary {
            name: self.name.clone(),
            kind,
            fps: self.fps,
            episodes: src.episodes().len(),
            episodes_read: self.episodes.len(),
            frames: self.episodes.iter().map(|e| e.frames as u64).sum(),
            action_dim: self.dims[0],
            state_dim: self.dims[1],
            lengths: self.episodes.iter().map(|e| e.frames as u64).collect(),
            ranges: [0, 1].map(|field| self.ranges(field)),
        };
        (summary, self.findings)
    }

    /// Each dimension of `field` over every episode read.
    fn ranges(&self, field: usize) -> Vec<plots::DimRange> {
        let frames: u64 = self.episodes.iter().map(|e| e.frames as u64).sum();
        (0..self.dims[field])
            .map(|d| {
                let label = format!("{}[{d}]", FIELDS[field]);
                let st = self.episodes.iter().map(|e| &e.fields[field][d]);
                let (min, max, sum) = st
                    .fold((f64::INFINITY, f64::NEG_INFINITY, 0.0), |(lo, hi, s), x| {
                        (lo.min(x.min), hi.max(x.max), s + x.sum)
                    });
                plots::DimRange {
                    flagged: self
                        .findings
                        .iter()
                        .any(|f| f.dimension.as_deref() == Some(label.as_str())),
                    label,
                    min,
                    max,
                    mean: sum / frames.max(1) as f64,
                }
            })
            .collect()
    }

    fn lengths(&mut self) {
        let lens: Vec<f64> = self.episodes.iter().map(|e| e.frames as f64).collect();
        if lens.is_empty() {
            return;
        }
        let short: Vec<i64> = self
            .episodes
            .iter()
            .filter(|e| e.frames < self.horizon)
            .map(|e| e.index)
            .collect();
        if !short.is_empty() {
            let mut f = self.finding(
                Severity::Warning,
                "episodes",
                format!(
                    "{} episode(s) shorter than the chunk horizon ({} steps): their chunks are padded",
                    short.len(),
                    self.horizon
                ),
            );
            f.episodes = short;
            self.findings.push(f);
        }
        let mean = lens.iter().sum::<f64>() / lens.len() as f64;
        let sd = (lens.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / lens.len() as f64).sqrt();
        let long: Vec<i64> = self
            .episodes
            .iter()
            .filter(|e| sd > 0.0 && e.frames as f64 > mean + 3.0 * sd)
            .map(|e| e.index)
            .collect();
        if !long.is_empty() {
            let mut f = self.finding(
                Severity::Warning,
                "episodes",
                format!(
                    "{} episode(s) longer than the mean + 3 standard deviations of the lengths ({mean:.0} + 3 x {sd:.1} frames)",
                    long.len()
                ),
            );
            f.episodes = long;
            self.findings.push(f);
        }
    }

    /// The dataset-level checks of one dimension.
    fn dimension(&mut self, field: usize, d: usize, label: &str) {
        let eps = &self.episodes;
        let stats: Vec<&DimStats> = eps.iter().map(|e| &e.fields[field][d]).collect();
        if stats.is_empty() {
            return;
        }
        let min = stats.iter().map(|s| s.min).fold(f64::INFINITY, f64::min);
        let max = stats
            .iter()
            .map(|s| s.max)
            .fold(f64::NEG_INFINITY, f64::max);
        let frames: u64 = eps.iter().map(|e| e.frames as u64).sum();
        let mut out = Vec::new();
        let mut f = |severity, check, message: String, episodes: Vec<i64>| {
            let mut x = self.finding(severity, check, message);
            x.dimension = Some(label.to_string());
            x.episodes = episodes;
            out.push(x);
        };
        if min == max {
            f(
                Severity::Warning,
                "constant",
                format!("{label} is {min} in every frame of every episode"),
                Vec::new(),
            );
            self.findings.extend(out);
            return;
        }
        let stuck: Vec<i64> = eps
            .iter()
            .zip(&stats)
            .filter(|(e, s)| s.max > s.min && e.frames > 11 && s.unchanged > 0.8)
            .map(|(e, _)| e.index)
            .collect();
        if stuck.len() as f64 > 0.8 * eps.len() as f64 {
            f(
                Severity::Warning,
                "stuck",
                format!(
                    "{label} is unchanged between more than 80% of consecutive frames in {} of {} episodes: a stuck actuator or an unused degree of freedom",
                    stuck.len(),
                    eps.len()
                ),
                stuck,
            );
        }
        let at_min: u64 = stats
            .iter()
            .filter(|s| s.min == min)
            .map(|s| s.at_min)
            .sum();
        let at_max: u64 = stats
            .iter()
            .filter(|s| s.max == max)
            .map(|s| s.at_max)
            .sum();
        for (what, v, at) in [("minimum", min, at_min), ("maximum", max, at_max)] {
            if at as f64 > 0.05 * frames as f64 {
                // lerobot-doctor warns from half the frames on.
                let half = at as f64 > 0.5 * frames as f64;
                f(
                    if half { Severity::Warning } else { Severity::Info },
                    "clipped",
                    format!(
                        "{:.1}% of the frames of {label} sit exactly at its {what} {v}: saturation or an end stop",
                        100.0 * at as f64 / frames as f64
                    ),
                    Vec::new(),
                );
            }
        }
        let range = max - min;
        let jumps: Vec<(i64, usize, f64)> = eps
            .iter()
            .zip(&stats)
            .filter(|(_, s)| s.max_step > 0.5 * range)
            .map(|(e, s)| (e.index, s.max_step_frame, s.max_step))
            .collect();
        if let Some(&(ep, frame, step)) = jumps.first() {
            f(
                Severity::Warning,
                "jumps",
                format!(
                    "{label} jumps by more than half its range ({:.4}) in {} episode(s); the first, {step:.4}, at episode {ep} frame {frame}",
                    0.5 * range,
                    jumps.len()
                ),
                jumps.iter().map(|j| j.0).collect(),
            );
        }
        let n = frames as f64;
        let mean = stats.iter().map(|s| s.sum).sum::<f64>() / n;
        let sd = (stats.iter().map(|s| s.sumsq).sum::<f64>() / n - mean * mean)
            .max(0.0)
            .sqrt();
        let outliers: Vec<i64> = eps
            .iter()
            .zip(&stats)
            .filter(|(_, s)| sd > 0.0 && (s.max - mean).abs().max((s.min - mean).abs()) > 10.0 * sd)
            .map(|(e, _)| e.index)
            .collect();
        if !outliers.is_empty() {
            f(
                Severity::Warning,
                "outliers",
                format!(
                    "{label} has values more than 10 standard deviations ({:.4}) from its mean {mean:.4} in {} episode(s)",
                    10.0 * sd,
                    outliers.len()
                ),
                outliers,
            );
        }
        if let Some((shift, first_mean, last_mean)) = quarter_shift(eps, &stats) {
            if shift > 3.0 {
                f(
                    Severity::Warning,
                    "shift",
                    format!(
                        "{label}: the last quarter of the episodes averages {last_mean:.4} against {first_mean:.4} in the first, {shift:.1} standard deviations of the first quarter: a changed setup or operator drift"
                    ),
                    Vec::new(),
                );
            }
        }
        self.findings.extend(out);
    }

    /// Episodes where the whole action row repeats for at least 5% of the
    /// episode in one run (lerobot-doctor's rule): a controller that hung.
    fn frozen(&mut self) {
        let frozen: Vec<(i64, f64)> = self
            .episodes
            .iter()
            .map(|e| (e.index, e.frozen_run as f64 / e.frames.max(1) as f64))
            .filter(|(_, share)| *share >= 0.05)
            .collect();
        if let Some(&(ep, share)) = frozen.iter().max_by(|a, b| a.1.total_cmp(&b.1)) {
            let mut f = self.finding(
                Severity::Warning,
                "frozen",
                format!(
                    "{} episode(s) repeat the same action row for at least 5% of their steps in one run; the longest, {:.0}% of episode {ep}",
                    frozen.len(),
                    100.0 * share
                ),
            );
            f.episodes = frozen.iter().map(|x| x.0).collect();
            self.findings.push(f);
        }
    }

    fn duplicates(&mut self) {
        let mut pairs = Vec::new();
        for (i, a) in self.episodes.iter().enumerate() {
            for b in &self.episodes[i + 1..] {
                let same = a.fingerprint.len() == b.fingerprint.len()
                    && a.fingerprint
                        .iter()
                        .zip(&b.fingerprint)
                        .all(|(x, y)| (x - y).abs() <= 1e-6 + 1e-5 * y.abs());
                if same {
                    pairs.push((a.index, b.index));
                }
            }
        }
        if let Some(&(a, b)) = pairs.first() {
            let mut f = self.finding(
                Severity::Warning,
                "duplicates",
                format!(
                    "{} near-duplicate episode pair(s) (same length, first and last 10 action frames within 1e-6); the first: {a} and {b}",
                    pairs.len()
                ),
            );
            f.episodes = pairs.iter().flat_map(|p| [p.0, p.1]).collect();
            self.findings.push(f);
        }
    }

    /// Each existing video file: its header and packet count, and a decode
    /// of the first and the last frame the episodes show.
    fn probe_videos(&mut self, root: &Path, opts: &ValidateOptions) {
        let files = std::mem::take(&mut self.video_files);
        if files.is_empty() {
            return;
        }
        let Some(ffmpeg) = opts.ffmpeg.as_deref() else {
            let f = self.finding(
                Severity::Info,
                "videos",
                format!(
                    "{} video file(s) not probed: no ffmpeg (--ffmpeg or PIPELINE_FFMPEG)",
                    files.len()
                ),
            );
            self.findings.push(f);
            return;
        };
        for (rel, u) in &files {
            let found = self.probe_one(ffmpeg, &root.join(rel), u, opts.decode);
            for (severity, message) in found {
                let mut f = self.finding(severity, "videos", format!("{}: {message}", u.camera));
                f.file = Some(rel.clone());
                f.episodes = u.episodes.clone();
                self.findings.push(f);
            }
        }
    }

    fn probe_one(
        &self,
        ffmpeg: &Path,
        path: &Path,
        u: &VideoUse,
        decode: VideoDecode,
    ) -> Vec<(Severity, String)> {
        use crate::formats::video;
        let p = match video::probe(ffmpeg, path) {
            Ok(p) => p,
            Err(e) => return vec![(Severity::Error, format!("unreadable: {e}"))],
        };
        let mut out = Vec::new();
        let last = (u.end.max(1) - 1) as f64 / u.fps.max(1e-9);
        let decoded = match decode {
            VideoDecode::None => Ok(()),
            VideoDecode::Sample => [u.first_time, last].into_iter().try_for_each(|t| {
                video::decodes_at(ffmpeg, path, t)
                    .map_err(|e| format!("the frame at {t:.3} s does not decode: {e}"))
            }),
            VideoDecode::All => video::decodes_all(ffmpeg, path)
                .map_err(|e| format!("does not decode to the end: {e}")),
        };
        if let Err(e) = decoded {
            out.push((Severity::Error, e));
        }
        if p.frames < u.end {
            out.push((
                Severity::Error,
                format!(
                    "has {} frames, but episode {} shows frames up to {}",
                    p.frames,
                    u.end_episode,
                    u.end - 1
                ),
            ));
        } else if p.frames.abs_diff(u.frames) > 2 {
            out.push((
                Severity::Warning,
                format!(
                    "has {} frames, {} from its {} episode(s)",
                    p.frames,
                    u.frames,
                    u.episodes.len()
                ),
            ));
        }
        let fps = p.header.fps;
        if fps > 0.0 && (fps - u.fps).abs() > 1.0 {
            out.push((
                Severity::Warning,
                format!("is {fps} fps, the dataset {} fps", u.fps),
            ));
        }
        out
    }

    fn videos(&mut self) {
        let missing = std::mem::take(&mut self.missing_videos);
        for (camera, eps) in missing {
            let mut f = self.finding(
                Severity::Error,
                "videos",
                format!("{camera}: {} video file(s) missing", eps.len()),
            );
            f.episodes = eps;
            self.findings.push(f);
        }
    }
}

/// The longest run of consecutive frames equal to the frame before, whole
/// rows compared.
fn frozen_run(data: &[f32], dim: usize) -> usize {
    if dim == 0 {
        return 0;
    }
    let rows: Vec<&[f32]> = data.chunks(dim).collect();
    let (mut best, mut run) = (0, 0);
    for w in rows.windows(2) {
        run = if w[0] == w[1] { run + 1 } else { 0 };
        best = best.max(run);
    }
    best
}

/// Per-dimension facts of a [frames x dim] field.
fn dim_stats(data: &[f32], dim: usize, n: usize) -> Vec<DimStats> {
    (0..dim)
        .map(|d| {
            let col = |t: usize| data[t * dim + d] as f64;
            let mut s = DimStats {
                min: f64::INFINITY,
                max: f64::NEG_INFINITY,
                ..Default::default()
            };
            let mut unchanged = 0usize;
            for t in 0..n {
                let v = col(t);
                s.min = s.min.min(v);
                s.max = s.max.max(v);
                s.sum += v;
                s.sumsq += v * v;
                if t > 0 {
                    let step = (v - col(t - 1)).abs();
                    unchanged += usize::from(step == 0.0);
                    if step > s.max_step {
                        s.max_step = step;
                        s.max_step_frame = t;
                    }
                }
            }
            s.at_min = (0..n).filter(|&t| col(t) == s.min).count() as u64;
            s.at_max = (0..n).filter(|&t| col(t) == s.max).count() as u64;
            s.unchanged = unchanged as f64 / (n.max(2) - 1) as f64;
            s
        })
        .collect()
}

/// |mean(last quarter) - mean(first quarter)| / std(first quarter), over
/// the frames of the first and last n/4 episodes (at least 10 episodes).
fn quarter_shift(eps: &[EpisodeFacts], stats: &[&DimStats]) -> Option<(f64, f64, f64)> {
    let q = eps.len() / 4;
    if eps.len() < 10 || q == 0 {
        return None;
    }
    let moments = |r: std::ops::Range<usize>| {
        let n: f64 = eps[r.clone()].iter().map(|e| e.frames as f64).sum();
        let s: f64 = stats[r.clone()].iter().map(|x| x.sum).sum();
        let ss: f64 = stats[r].iter().map(|x| x.sumsq).sum();
        (n, s / n, (ss / n - (s / n).powi(2)).max(0.0).sqrt())
    };
    let (_, m0, sd0) = moments(0..q);
    let (_, m1, _) = moments(eps.len() - q..eps.len());
    let sd = if sd0 > 0.0 { sd0 } else { 1.0 };
    Some(((m1 - m0).abs() / sd, m0, m1))
}

/// The terminal summary: counts by severity, then every finding.
pub fn summary_text(r: &ValidateReport) -> String {
    let mut s = String::new();
    for src in &r.sources {
        s.push_str(&format!(
            "{} ({}): {} episodes read ({} listed), {} frames at {} fps, action {} dims, state {} dims\n",
            src.name,
            src.kind,
            src.episodes_read,
            src.episodes,
            src.frames,
            src.fps,
            src.action_dim,
            src.state_dim
        ));
    }
    for f in &r.findings {
        s.push_str(&format!(
            "{:<7} {:<10} {}\n",
            format!("{:?}", f.severity).to_lowercase(),
            f.check,
            locate(f)
        ));
    }
    s.push_str(&format!(
        "{} error(s), {} warning(s), {} info\n",
        r.count(Severity::Error),
        r.count(Severity::Warning),
        r.count(Severity::Info)
    ));
    s
}

/// "source: file: episode E, frame F: dimension: message"; episode lists
/// shortened to their first 10.
fn locate(f: &Finding) -> String {
    let mut parts = vec![f.source.clone()];
    if let Some(x) = &f.file {
        parts.push(x.clone());
    }
    match (f.episode, f.frame) {
        (Some(e), Some(fr)) => parts.push(format!("episode {e}, frame {fr}")),
        (Some(e), None) => parts.push(format!("episode {e}")),
        _ => {}
    }
    parts.push(format!("{}{}", f.message, episode_list(&f.episodes, 10)));
    parts.join(": ")
}

/// " (episodes 0, 3, ...)" showing at most `max`; "" for none.
fn episode_list(episodes: &[i64], max: usize) -> String {
    if episodes.is_empty() {
        return String::new();
    }
    let shown: Vec<String> = episodes.iter().take(max).map(|e| e.to_string()).collect();
    let more = if episodes.len() > max { ", ..." } else { "" };
    format!(" (episodes {}{more})", shown.join(", "))
}

/// The report's plots (plots.rs) as `(file name, SVG)`, each named
/// `<prefix>-<source>-lengths.svg` / `-action.svg` / `-state.svg`.
pub fn plot_files(r: &ValidateReport, prefix: &str) -> Vec<(String, String)> {
    let mut out = Vec::new();
    for src in &r.sources {
        out.push((
            format!("{prefix}-{}-lengths.svg", src.name),
            plots::lengths_svg(&src.name, &src.lengths, r.horizon),
        ));
        for (field, dims) in FIELDS.iter().zip(&src.ranges) {
            if !dims.is_empty() {
                out.push((
                    format!("{prefix}-{}-{field}.svg", src.name),
                    plots::ranges_svg(&src.name, field, dims),
                ));
            }
        }
    }
    out
}

/// The Markdown report: the sources, their plots (the files of
/// [`plot_files`] with `prefix`, when given), then a table of the findings.
pub fn markdown(r: &ValidateReport, plots_prefix: Option<&str>) -> String {
    let mut s = String::from("# Dataset validation\n\n");
    s.push_str("| source | type | episodes read (listed) | frames | fps | action dims | state dims |\n|---|---|---|---|---|---|---|\n");
    for x in &r.sources {
        s.push_str(&format!(
            "| {} | {} | {} ({}) | {} | {} | {} | {} |\n",
            x.name, x.kind, x.episodes_read, x.episodes, x.frames, x.fps, x.action_dim, x.state_dim
        ));
    }
    s.push_str(&format!(
        "\n{} error(s), {} warning(s), {} info. Chunk horizon {}.\n\n",
        r.count(Severity::Error),
        r.count(Severity::Warning),
        r.count(Severity::Info),
        r.horizon
    ));
    if let Some(prefix) = plots_prefix {
        for (name, _) in plot_files(r, prefix) {
            s.push_str(&format!("![{name}]({name})\n\n"));
        }
    }
    s.push_str("| severity | check | where | finding |\n|---|---|---|---|\n");
    for f in &r.findings {
        let mut at = Vec::new();
        if let Some(d) = &f.dimension {
            at.push(d.clone());
        }
        if let Some(e) = f.episode {
            at.push(format!("episode {e}"));
        }
        if let Some(fr) = f.frame {
            at.push(format!("frame {fr}"));
        }
        let msg = format!(
            "{}{}",
            f.message.replace('|', "\\|"),
            episode_list(&f.episodes, 20)
        );
        s.push_str(&format!(
            "| {:?} | {} | {} | {} |\n",
            f.severity,
            f.check,
            at.join(", "),
            msg
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dimension_facts_are_hand_computed() {
        // Two dims over 4 frames: [0, 0, 0, 3] and [1, 2, 3, 4].
        let data = [0.0f32, 1.0, 0.0, 2.0, 0.0, 3.0, 3.0, 4.0];
        let s = dim_stats(&data, 2, 4);
        assert_eq!(
            (s[0].min, s[0].max, s[0].at_min, s[0].at_max),
            (0.0, 3.0, 3, 1)
        );
        assert!((s[0].unchanged - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!((s[0].max_step, s[0].max_step_frame), (3.0, 3));
        assert_eq!((s[1].sum, s[1].sumsq, s[1].unchanged), (10.0, 30.0, 0.0));
        // Rows 1 and 2 equal row 0, row 3 differs, row 4 equals row 3.
        let rows = [1.0f32, 2.0, 1.0, 2.0, 1.0, 2.0, 5.0, 2.0, 5.0, 2.0];
        assert_eq!(frozen_run(&rows, 2), 2);
    }
}
