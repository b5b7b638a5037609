//! Robot recordings (ROS 1 bags, ROS 2 bags, MCAP) as a [`Source`].
//!
//! A recording is a set of topics at their own rates, not a table of
//! frames; the config's topic map says which message fields fill which
//! unified slots, and every stream is resampled onto one control rate (see
//! [`crate::transform::resample`]). One recording becomes one episode, or several when a
//! marker topic or a gap in any mapped stream splits it: a dropped-message
//! gap is never bridged by interpolation.
//!
//! Episode indices are `recording ordinal * 1000 + segment`, so the segments
//! of one recording stay together and ordinals stay stable when a recording
//! is split differently under another gap rule.

pub mod options;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value as Json;
use shards::InputFile;

use crate::sources::{RecordedFrame, SourceInfo, VideoStream};
use crate::transform::resample::{self, Grid, Signal};
use crate::{Episode, EpisodeRef, IngestError, Source, SourceConfig};
use options::{BagOptions, Clock, TopicMap, DEFAULT_MAX_GAP};
use recordings::decoder::{Decoder, DefinitionSource};
use recordings::projection::{Fields, Projection, Scratch};
use recordings::{self as ros, RosError, Value};

/// Segments per recording (the episode index reserves three digits).
pub const MAX_SEGMENTS: usize = 1000;

/// Recordings found under `root`, relative names in order.
fn discover(root: &Path) -> Result<Vec<String>, IngestError> {
    if root.is_file() || root.join("metadata.yaml").is_file() {
        return Ok(vec![String::new()]);
    }
    let rd = std::fs::read_dir(root).map_err(|e| IngestError::io(root, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| IngestError::io(root, e))?;
        let p = entry.path();
        let name = entry.file_name().to_string_lossy().to_string();
        let is_rec = if p.is_dir() {
            p.join("metadata.yaml").is_file()
        } else {
            matches!(
                p.extension().and_then(|e| e.to_str()),
                Some("bag" | "mcap" | "db3")
            )
        };
        if is_rec {
            out.push(name);
        }
    }
    out.sort();
    Ok(out)
}

/// The connections a recording is read through: per connection its decoder
/// and the mapped streams it feeds.
struct Subscriptions {
    wanted: BTreeMap<u32, (Decoder, Vec<usize>)>,
    /// Connections that only feed mapped streams and whose fields a typed
    /// extractor reads without decoding the whole message.
    projected: BTreeMap<u32, Projection>,
    split_conn: Option<u32>,
    text_conn: Option<u32>,
    /// Camera connections and their position in `BagOptions::cameras`.
    cameras: BTreeMap<u32, usize>,
    /// Topic of every connection, for errors.
    topics: BTreeMap<u32, String>,
}

impl Subscriptions {
    /// Whether connection `id` is the split marker or the instruction text.
    fn is_marker(&self, id: u32) -> bool {
        Some(id) == self.split_conn || Some(id) == self.text_conn
    }

    /// Camera connections that feed nothing else, under the log clock: the
    /// log time is all their messages give, so they are read without bytes.
    fn bare(&self, clock: Clock) -> Vec<u32> {
        if clock != Clock::LogTime {
            return Vec::new();
        }
        self.cameras
            .keys()
            .copied()
            .filter(|&c| {
                self.wanted.get(&c).is_some_and(|(_, t)| t.is_empty()) && !self.is_marker(c)
            })
            .collect()
    }
}

/// What one pass over a recording collected, before resampling.
struct Recorded {
    streams: Vec<Signal>,
    splits: Vec<f64>,
    texts: Vec<(f64, String)>,
    /// Per camera topic its messages, `time` on the recording clock.
    frames: Vec<Vec<RecordedFrame>>,
}

/// A camera message at its time on the recording clock.
fn recorded_frame(msg: &ros::RawMessage, time: f64) -> RecordedFrame {
    RecordedFrame {
        time,
        index: msg.index as i64,
        log_time: msg.log_time as f64 * 1e-9,
    }
}

/// The camera frames of one segment `[t0, t_end]` on the episode clock: from
/// the latest at or before its start (else the first) to the last at or
/// before its end.
fn segment_frames(frames: &[RecordedFrame], t0: f64, t_end: f64) -> Vec<RecordedFrame> {
    let start = frames
        .partition_point(|f| f.time <= t0 + 1e-9)
        .saturating_sub(1);
    let end = frames.partition_point(|f| f.time <= t_end + 1e-9);
    frames[start..end.max(start + 1).min(frames.len())]
        .iter()
        .map(|f| RecordedFrame {
            time: f.time - t0,
            ..*f
        })
        .collect()
}

fn missing_topic(
    path: &Path,
    topic: &str,
    by_topic: &BTreeMap<&str, &ros::Connection>,
) -> IngestError {
    let have: Vec<&str> = by_topic.keys().copied().collect();
    let reason = if have.is_empty() {
        format!(
            "topic {topic} is not in the recording: it has no readable topics \
             (empty, or damaged before its first connection: see the reader's warning)"
        )
    } else {
        format!(
            "topic {topic} is not in the recording (it has: {})",
            have.join(", ")
        )
    };
    IngestError::meta(path, reason)
}

/// Every mapped stream in time order (one warning per topic when the
/// recording was not), and none empty.
/// Sorts each stream by time; returns each topic's timing (once per topic).
fn sort_streams(
    path: &Path,
    episode: i64,
    maps: &[&TopicMap],
    streams: &mut [Signal],
) -> Result<Vec<crate::sources::StreamTiming>, IngestError> {
    let mut timing: Vec<crate::sources::StreamTiming> = Vec::new();
    for (j, s) in streams.iter_mut().enumerate() {
        if s.is_empty() {
            return Err(IngestError::Episode {
                path: path.to_path_buf(),
                episode,
                frame: None,
                reason: format!("topic {} has no messages", maps[j].topic),
            });
        }
        let (dup, ooo) = resample::sort_samples(&mut s.times, &mut s.values, s.dim);
        if !timing.iter().any(|t| t.topic == maps[j].topic) {
            timing.push(crate::sources::StreamTiming::of(
                &maps[j].topic,
                &s.times,
                ooo as u64,
                dup as u64,
            ));
        }
        if dup + ooo > 0 {
            // Every map of the topic sees the same messages, and both
            // passes read the recording: one warning per topic.
            let topic = &maps[j].topic;
            if crate::once::first_time(format!("{}#{topic}", path.display())) {
                tracing::warn!(
                    "{}: topic {topic}: {ooo} messages out of time order (sorted), {dup} \
                     with a repeated time (the later kept)",
                    path.display(),
                );
            }
        }
    }
    Ok(timing)
}

pub struct BagSource {
    cfg: SourceConfig,
    opts: BagOptions,
    fps: f64,
    refs: Vec<EpisodeRef>,
    action_dim: usize,
    state_dim: usize,
    definitions: Option<Box<dyn DefinitionSource + Send + Sync>>,
}

impl BagSource {
    pub fn open(cfg: &SourceConfig) -> Result<Self, IngestError> {
        let opts = cfg.bag.clone().unwrap_or_default();
        let fps = cfg.fps.ok_or_else(|| {
            IngestError::config(
                "sources.fps",
                "recordings have no frame rate: set the control rate to resample onto",
            )
        })?;
        let root = &cfg.path;
        if !root.exists() {
            return Err(IngestError::meta(root, "no such file or directory"));
        }
        let names = match &opts.files {
            Some(f) => f.clone(),
            None => discover(root)?,
        };
        if names.is_empty() {
            return Err(IngestError::meta(
                root,
                "no recordings (.bag, .mcap, .db3 or ROS 2 bag directories) found",
            ));
        }
        let topics: Vec<&str> = opts.action.iter().map(|t| t.topic.as_str()).collect();
        // `episodes` and `max_episodes` select recordings (by ordinal):
        // their segments are only known once a recording is read.
        let listed: BTreeMap<i64, String> = (0..).zip(names).collect();
        let mut refs = Vec::new();
        for (i, name) in super::select_episodes(cfg, &listed, root)? {
            let path = if name.is_empty() {
                root.clone()
            } else {
                root.join(&name)
            };
            if !path.exists() {
                return Err(IngestError::meta(
                    &path,
                    "recording listed in files does not exist",
                ));
            }
            // Planning weight: the message count of the busiest action
            // topic where the index states it, else the size in KiB.
            // A recording that does not open is weighed by its size and
            // planned anyway: its own unit fails with the error (naming the
            // file), and the other recordings of the job still land.
            let frames = match ros::open_bag(&path) {
                Ok(bag) => bag
                    .connections()
                    .iter()
                    .filter(|c| topics.contains(&c.topic.as_str()))
                    .filter_map(|c| c.count)
                    .max()
                    .unwrap_or_else(|| {
                        bag.files()
                            .iter()
                            .filter_map(|f| std::fs::metadata(f).ok())
                            .map(|m| m.len() / 1024)
                            .sum()
                    }),
                Err(e) => {
                    tracing::warn!("{e}; its unit will fail");
                    std::fs::metadata(&path).map_or(1, |m| (m.len() / 1024).max(1))
                }
            };
            refs.push(EpisodeRef {
                index: i * MAX_SEGMENTS as i64,
                frames,
                file: name,
            });
        }
        let definitions = match &opts.typestore {
            None => None,
            Some(distro) => Some(typestore(distro)?),
        };
        Ok(BagSource {
            action_dim: opts.action.iter().map(TopicMap::width).sum(),
            state_dim: opts.state.iter().map(TopicMap::width).sum(),
            cfg: cfg.clone(),
            opts,
            fps,
            refs,
            definitions,
        })
    }

    fn path_of(&self, r: &EpisodeRef) -> PathBuf {
        if r.file.is_empty() {
            self.cfg.path.clone()
        } else {
            self.cfg.path.join(&r.file)
        }
    }

    fn read_recording(
        &self,
        r: &EpisodeRef,
        inputs: &mut Vec<InputFile>,
        sink: &mut dyn FnMut(Episode) -> Result<(), IngestError>,
    ) -> Result<(), IngestError> {
        let path = self.path_of(r);
        let bag = ros::open_bag(&path)?;
        // Streams: action maps, then state maps, each one stream.
        let maps: Vec<&TopicMap> = self.opts.action.iter().chain(&self.opts.state).collect();
        // The checksums read every byte of the recording once more; a
        // worker with nothing else to do reads them beside the messages.
        let (hashed, read) = rayon::join(
            || self.hash_inputs(bag.as_ref(), inputs),
            || {
                let subs = self.subscribe(bag.as_ref(), &path, &maps)?;
                self.collect(bag.as_ref(), &path, &maps, &subs)
            },
        );
        hashed?;
        let mut rec = read?;
        let mut timing = sort_streams(&path, r.index, &maps, &mut rec.streams)?;
        rec.texts.sort_by(|a, b| a.0.total_cmp(&b.0));
        self.sort_frames(&path, r.index, &mut rec.frames)?;
        let grid = Grid {
            fps: self.fps,
            max_gap: self.opts.max_gap.unwrap_or(DEFAULT_MAX_GAP),
        };
        let segments = resample::resample(&rec.streams, grid, &rec.splits);
        if segments.len() > MAX_SEGMENTS {
            return Err(IngestError::Episode {
                path: path.clone(),
                episode: r.index,
                frame: None,
                reason: format!(
                    "split into {} segments (more than {MAX_SEGMENTS}): check max_gap and \
                     split_topic",
                    segments.len()
                ),
            });
        }
        let fixed_text = self.fixed_instruction(bag.as_ref(), &path, &rec.texts)?;
        let min_frames = self.opts.min_frames.unwrap_or(1);
        for (k, seg) in segments.into_iter().enumerate() {
            if seg.times.len() < min_frames {
                continue;
            }
            let mut ep = self.segment_episode(r.index + k as i64, &path, &rec, &seg, &fixed_text);
            ep.videos = self.segment_videos(r, &rec, &seg);
            ep.timing = std::mem::take(&mut timing);
            ep.validate()?;
            sink(ep)?;
        }
        Ok(())
    }

    /// Checksums of the recording's files, named under the source root (a
    /// root that is itself one recording file is named by its file name).
    fn hash_inputs(
        &self,
        bag: &dyn ros::BagFile,
        inputs: &mut Vec<InputFile>,
    ) -> Result<(), IngestError> {
        for f in bag.files() {
            let (bytes, xxh3) = shards::fsio::file_xxh3(&f)?;
            let base = if self.cfg.path.is_file() {
                self.cfg.path.parent().unwrap_or(Path::new(""))
            } else {
                self.cfg.path.as_path()
            };
            let rel = f.strip_prefix(base).unwrap_or(&f);
            inputs.push(InputFile {
                path: format!("{}/{}", self.cfg.name, rel.display()),
                bytes,
                xxh3,
            });
        }
        Ok(())
    }

    /// The connections to read and what each feeds: mapped streams, the
    /// split marker, the instruction text. A topic the recording lacks is
    /// an error that lists the topics it has.
    fn subscribe(
        &self,
        bag: &dyn ros::BagFile,
        path: &Path,
        maps: &[&TopicMap],
    ) -> Result<Subscriptions, IngestError> {
        let conns = bag.connections();
        let by_topic: BTreeMap<&str, &ros::Connection> =
            conns.iter().map(|c| (c.topic.as_str(), c)).collect();
        let defs = self
            .definitions
            .as_deref()
            .map(|d| d as &dyn DefinitionSource);
        let mut subs = Subscriptions {
            wanted: BTreeMap::new(),
            projected: BTreeMap::new(),
            split_conn: None,
            text_conn: None,
            cameras: BTreeMap::new(),
            topics: conns
                .iter()
                .rev()
                .map(|c| (c.id, c.topic.clone()))
                .collect(),
        };
        let mut add = |topic: &str, stream: Option<usize>| -> Result<u32, IngestError> {
            let c = by_topic
                .get(topic)
                .ok_or_else(|| missing_topic(path, topic, &by_topic))?;
            if let std::collections::btree_map::Entry::Vacant(e) = subs.wanted.entry(c.id) {
                e.insert((Decoder::new(c, path, defs)?, Vec::new()));
            }
            if let (Some(s), Some(w)) = (stream, subs.wanted.get_mut(&c.id)) {
                w.1.push(s);
            }
            Ok(c.id)
        };
        for (j, m) in maps.iter().enumerate() {
            add(&m.topic, Some(j))?;
        }
        let split_conn = match &self.opts.split_topic {
            Some(t) => Some(add(t, None)?),
            None => None,
        };
        let text_conn = match &self.opts.instruction_topic {
            Some(t) => Some(add(t, None)?),
            None => None,
        };
        for (k, topic) in self.opts.cameras.iter().enumerate() {
            let c = add(topic, None)?;
            subs.cameras.insert(c, k);
        }
        subs.split_conn = split_conn;
        subs.text_conn = text_conn;
        self.project(&mut subs, maps);
        Ok(subs)
    }

    /// Typed extractors for the connections that feed only mapped streams:
    /// the paths their maps take (and the header stamp under the header
    /// clock).
    fn project(&self, subs: &mut Subscriptions, maps: &[&TopicMap]) {
        for (&id, (decoder, targets)) in &subs.wanted {
            if targets.is_empty() || subs.cameras.contains_key(&id) || subs.is_marker(id) {
                continue;
            }
            let mut paths: Vec<&str> = targets.iter().flat_map(|&j| maps[j].paths()).collect();
            if self.opts.clock == Clock::Header {
                paths.push(STAMP);
            }
            if let Some(p) = decoder.projection(&paths) {
                subs.projected.insert(id, p);
            }
        }
    }

    /// One pass over the subscribed messages: every mapped stream's samples,
    /// the split marker times and the instruction texts.
    fn collect(
        &self,
        bag: &dyn ros::BagFile,
        path: &Path,
        maps: &[&TopicMap],
        subs: &Subscriptions,
    ) -> Result<Recorded, IngestError> {
        let mut rec = Recorded {
            streams: maps
                .iter()
                .map(|m| Signal {
                    times: Vec::new(),
                    values: Vec::new(),
                    dim: m.width(),
                    interp: m.interp,
                })
                .collect(),
            splits: Vec::new(),
            texts: Vec::new(),
            frames: vec![Vec::new(); self.opts.cameras.len()],
        };
        let mut name_cache: Vec<Option<(Vec<String>, Vec<usize>)>> = vec![None; maps.len()];
        let mut scratch = Scratch::default();
        let ids: Vec<u32> = subs.wanted.keys().copied().collect();
        let bare = subs.bare(self.opts.clock);
        for msg in bag.messages_bare(&ids, &bare)? {
            let msg = msg?;
            let Some((decoder, targets)) = subs.wanted.get(&msg.conn) else {
                continue;
            };
            let bad = |reason: String| RosError::Message {
                path: path.to_path_buf(),
                topic: subs.topics.get(&msg.conn).cloned().unwrap_or_default(),
                index: msg.index,
                reason,
            };
            if let Some(p) = subs.projected.get(&msg.conn) {
                // A message the extractor cannot read goes to the decoder
                // below, which names what is wrong with it.
                if let Ok(view) = p.read(&msg.data, &mut scratch) {
                    let t = self.message_time(&msg, &view, false).map_err(bad)?;
                    take_streams(maps, targets, &view, t, &mut rec.streams, &mut name_cache)
                        .map_err(bad)?;
                    continue;
                }
            }
            let camera = subs.cameras.get(&msg.conn).copied();
            if let (Some(k), true) = (camera, bare.contains(&msg.conn)) {
                // The log time is all a frame reference needs: no bytes.
                rec.frames[k].push(recorded_frame(&msg, msg.log_time as f64 * 1e-9));
                continue;
            }
            let value = decoder.decode(&msg)?;
            let t = self
                .message_time(&msg, &value, targets.is_empty() && camera.is_none())
                .map_err(bad)?;
            if let Some(k) = camera {
                rec.frames[k].push(recorded_frame(&msg, t));
            }
            if Some(msg.conn) == subs.split_conn {
                rec.splits.push(t);
            }
            if Some(msg.conn) == subs.text_conn {
                let s = value
                    .field("data")
                    .and_then(Value::as_str)
                    .ok_or_else(|| bad("instruction topic message has no string `data`".into()))?;
                rec.texts.push((t, s.to_string()));
            }
            take_streams(maps, targets, &value, t, &mut rec.streams, &mut name_cache)
                .map_err(bad)?;
        }
        Ok(rec)
    }

    /// A message's time on the configured clock. Under the header clock,
    /// mapped streams must carry a stamp; markers and instruction strings
    /// (std_msgs/String has no header) fall back to the log time.
    fn message_time(
        &self,
        msg: &ros::RawMessage,
        value: &impl Fields,
        unmapped: bool,
    ) -> Result<f64, String> {
        let log_t = msg.log_time as f64 * 1e-9;
        let stamp = value.stamp_ns(STAMP).map(|ns| ns as f64 * 1e-9);
        match (self.opts.clock, stamp) {
            (Clock::LogTime, _) => Ok(log_t),
            (Clock::Header, Some(s)) => Ok(s),
            (Clock::Header, None) if unmapped => Ok(log_t),
            (Clock::Header, None) => {
                Err("clock = \"header\" but the message has no header.stamp".into())
            }
        }
    }

    /// The one instruction of every episode of the recording, when it does
    /// not come from an instruction topic.
    fn fixed_instruction(
        &self,
        bag: &dyn ros::BagFile,
        path: &Path,
        texts: &[(f64, String)],
    ) -> Result<Option<String>, IngestError> {
        match (&self.cfg.instruction, &self.opts.instruction_metadata) {
            (Some(t), _) => Ok(Some(t.clone())),
            (None, Some(key)) => Ok(Some(bag.metadata().get(key).cloned().ok_or_else(|| {
                IngestError::meta(path, format!("recording metadata has no key {key:?}"))
            })?)),
            (None, None) if texts.is_empty() => Err(IngestError::meta(
                path,
                "no instruction: set sources.instruction, bag.instruction_metadata or \
                 bag.instruction_topic (with messages)",
            )),
            (None, None) => Ok(None),
        }
    }

    /// Camera frames in time order (by message index on ties); a camera
    /// topic without messages is an error like an empty mapped topic.
    fn sort_frames(
        &self,
        path: &Path,
        episode: i64,
        frames: &mut [Vec<RecordedFrame>],
    ) -> Result<(), IngestError> {
        for (k, f) in frames.iter_mut().enumerate() {
            if f.is_empty() {
                return Err(IngestError::Episode {
                    path: path.to_path_buf(),
                    episode,
                    frame: None,
                    reason: format!("camera topic {} has no messages", self.opts.cameras[k]),
                });
            }
            f.sort_by(|a, b| a.time.total_cmp(&b.time).then(a.index.cmp(&b.index)));
        }
        Ok(())
    }

    /// Per camera topic the frames a segment's chunks reference, as
    /// `<recording>#<topic>` with the recording named as the manifest's
    /// inputs name it.
    fn segment_videos(
        &self,
        r: &EpisodeRef,
        rec: &Recorded,
        seg: &resample::Segment,
    ) -> Vec<VideoStream> {
        let file = if r.file.is_empty() {
            let name = self.cfg.path.file_name().unwrap_or_default();
            name.to_string_lossy().into_owned()
        } else {
            r.file.clone()
        };
        let (t0, t_end) = (seg.times[0], seg.times[seg.times.len() - 1]);
        self.opts
            .cameras
            .iter()
            .zip(&rec.frames)
            .map(|(topic, frames)| VideoStream {
                camera: topic.clone(),
                // The recording and the topic, like an HDF5 file and its
                // image dataset: one string names the frame's stream.
                path: format!("{file}#{topic}"),
                time_offset: 0.0,
                fps: 0.0,
                recorded: segment_frames(frames, t0, t_end),
            })
            .collect()
    }

    /// One resampled segment as an episode: action streams then state
    /// streams side by side per frame, times from the segment's start.
    fn segment_episode(
        &self,
        index: i64,
        path: &Path,
        rec: &Recorded,
        seg: &resample::Segment,
        fixed_text: &Option<String>,
    ) -> Episode {
        let n = seg.times.len();
        let n_action = self.opts.action.len();
        let t0 = seg.times[0];
        let mut action = Vec::with_capacity(n * self.action_dim);
        let mut state = Vec::with_capacity(n * self.state_dim);
        for f in 0..n {
            for (j, vals) in seg.values.iter().enumerate() {
                let d = rec.streams[j].dim;
                let row = vals[f * d..(f + 1) * d].iter().map(|&v| v as f32);
                if j < n_action {
                    action.extend(row);
                } else {
                    state.extend(row);
                }
            }
        }
        let (instructions, frame_instruction) = match fixed_text {
            Some(t) => (vec![t.clone()], vec![0; n]),
            None => per_frame_text(&rec.texts, &seg.times),
        };
        Episode {
            index,
            file: path.to_path_buf(),
            timestamps: seg.times.iter().map(|t| t - t0).collect(),
            action,
            action_dim: self.action_dim,
            state,
            state_dim: self.state_dim,
            instructions,
            frame_instruction,
            segments: Vec::new(),
            videos: Vec::new(),
            counts: Default::default(),
            timing: Vec::new(),
        }
    }
}

/// The distinct texts and, per step, the latest one at or before it (the
/// first one for steps before any arrived).
fn per_frame_text(texts: &[(f64, String)], times: &[f64]) -> (Vec<String>, Vec<u32>) {
    let mut distinct: Vec<String> = Vec::new();
    let mut ids = Vec::with_capacity(times.len());
    let mut i = 0;
    for &t in times {
        while i + 1 < texts.len() && texts[i + 1].0 <= t {
            i += 1;
        }
        let s = &texts[i].1;
        let id = match distinct.iter().position(|d| d == s) {
            Some(p) => p,
            None => {
                distinct.push(s.clone());
                distinct.len() - 1
            }
        };
        ids.push(id as u32);
    }
    (distinct, ids)
}

/// The stamp a message's time comes from under the header clock.
const STAMP: &str = "header.stamp";

/// One message's samples for each mapped stream it feeds, at time `t`.
fn take_streams(
    maps: &[&TopicMap],
    targets: &[usize],
    msg: &impl Fields,
    t: f64,
    streams: &mut [Signal],
    name_cache: &mut [Option<(Vec<String>, Vec<usize>)>],
) -> Result<(), String> {
    for &j in targets {
        let s = &mut streams[j];
        extract(maps[j], msg, &mut name_cache[j], &mut s.values)?;
        s.times.push(t);
    }
    Ok(())
}

/// Append the values `m` takes from one message.
fn extract(
    m: &TopicMap,
    msg: &impl Fields,
    names_cache: &mut Option<(Vec<String>, Vec<usize>)>,
    out: &mut Vec<f64>,
) -> Result<(), String> {
    let no_field = |f: &str| format!("no field `{f}`");
    if let Some(fields) = &m.fields {
        for f in fields {
            if !msg.has(f) {
                return Err(no_field(f));
            }
            let v = msg
                .number(f)
                .ok_or_else(|| format!("field `{f}` is not a number"))?;
            out.push(v);
        }
        return Ok(());
    }
    let field = m.field.as_deref().unwrap_or_default();
    if !msg.has(field) {
        return Err(no_field(field));
    }
    let arr = msg
        .numbers(field)
        .ok_or_else(|| format!("field `{field}` is not numeric"))?;
    let pick = |i: usize, what: &dyn Fn() -> String| -> Result<f64, String> {
        arr.get(i).copied().ok_or_else(|| {
            format!(
                "`{field}` has {} values, {} needs index {i}",
                arr.len(),
                what()
            )
        })
    };
    if let Some(names) = &m.names {
        let nf = m.names_field.as_deref().unwrap_or("name");
        let have = msg
            .strings(nf)
            .ok_or_else(|| format!("no string array `{nf}` to look joint names up in"))?;
        let cached = names_cache.as_ref().is_some_and(|(h, _)| {
            h.len() == have.len() && h.iter().zip(&have).all(|(a, b)| a == b)
        });
        if !cached {
            let mut idx = Vec::with_capacity(names.len());
            for n in names {
                let p = have
                    .iter()
                    .position(|h| h == n)
                    .ok_or_else(|| format!("joint {n:?} is not in `{nf}` ({})", have.join(", ")))?;
                idx.push(p);
            }
            *names_cache = Some((have.iter().map(|s| s.to_string()).collect(), idx));
        }
        let idx = &names_cache
            .as_ref()
            .map(|c| c.1.clone())
            .unwrap_or_default();
        for (k, &i) in idx.iter().enumerate() {
            out.push(pick(i, &|| format!("joint {:?}", names[k]))?);
        }
        return Ok(());
    }
    if let Some(ix) = &m.indices {
        for &i in ix {
            out.push(pick(i, &|| "the index map".to_string())?);
        }
        return Ok(());
    }
    let width = m.width();
    if arr.len() != width {
        return Err(format!(
            "`{field}` has {} values, {width} slots are mapped (select with names or indices)",
            arr.len()
        ));
    }
    out.extend_from_slice(&arr);
    Ok(())
}

#[cfg(feature = "python")]
fn typestore(distro: &str) -> Result<Box<dyn DefinitionSource + Send + Sync>, IngestError> {
    Ok(Box::new(recordings::python::RosbagsTypestore::new(distro)?))
}

#[cfg(not(feature = "python"))]
fn typestore(distro: &str) -> Result<Box<dyn DefinitionSource + Send + Sync>, IngestError> {
    Err(IngestError::config(
        "sources.bag.typestore",
        format!(
            "typestore {distro:?} needs the rosbags typestores, which this build leaves out \
             (build with the `python` feature)"
        ),
    ))
}

impl Source for BagSource {
    fn keep_between_passes(&self) -> bool {
        true
    }
    fn info(&self) -> SourceInfo<'_> {
        SourceInfo {
            cfg: &self.cfg,
            fps: self.fps,
            action_dim: self.action_dim,
            state_dim: self.state_dim,
        }
    }
    fn describe(&self) -> Json {
        let mut desc = serde_json::json!({
                "clock": self.opts.clock,
                "resample": {
                    "rate_hz": self.fps,
                    "grid": "t0 + k / rate, t0 = latest first message of any mapped topic",
                    "interpolation": self.opts.action.iter().chain(&self.opts.state)
                        .map(|m| serde_json::json!({"topic": m.topic, "interp": m.interp}))
                        .collect::<Vec<_>>(),
                    "split": {
                        "max_gap_s": self.opts.max_gap.unwrap_or(DEFAULT_MAX_GAP),
                        "split_topic": self.opts.split_topic,
                        "min_frames": self.opts.min_frames.unwrap_or(1),
                        "episode_index": "recording ordinal * 1000 + segment",
                    },
                },
                "action": self.opts.action,
                "state": self.opts.state,
                "typestore": self.opts.typestore,
                "recordings": self.refs.iter().map(|r| &r.file).collect::<Vec<_>>(),
        });
        if !self.opts.cameras.is_empty() {
            desc["cameras"] = serde_json::json!(self.opts.cameras);
        }
        self.info().describe("bag", None, desc)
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
            self.read_recording(r, inputs, sink)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Franka recordings' config (joint names, an index map, pose
    /// fields, header clock) on the MCAP and the ROS 1 copies.
    fn franka(file: &str) -> (BagSource, PathBuf) {
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let cfg = crate::IngestConfig::load(&repo.join("configs/bag-franka.toml")).unwrap();
        let mut src = cfg.sources[0].clone();
        src.bag.as_mut().unwrap().files = Some(vec![file.to_string()]);
        let path = src.path.join(file);
        (BagSource::open(&src).unwrap(), path)
    }

    #[test]
    fn mapped_cdr_topics_are_read_by_typed_extraction() {
        let subscribed = |file: &str| {
            let (s, path) = franka(file);
            let bag = ros::open_bag(&path).unwrap();
            let maps: Vec<&TopicMap> = s.opts.action.iter().chain(&s.opts.state).collect();
            let subs = s.subscribe(bag.as_ref(), &path, &maps).unwrap();
            let topic = |id: &u32| subs.topics[id].clone();
            let projected: Vec<String> = subs.projected.keys().map(topic).collect();
            (projected, subs.wanted.keys().map(topic).collect::<Vec<_>>())
        };
        let (projected, wanted) = subscribed("franka_mcap_zstd/franka_mcap_zstd.mcap");
        // Every mapped topic; the instruction topic is decoded whole.
        assert_eq!(
            projected,
            ["/franka/joint_states", "/franka/gripper", "/ee_pose"],
            "{wanted:?}"
        );
        assert!(wanted.contains(&"/task".to_string()), "{wanted:?}");
        // ROS 1 messages keep the ROS 1 decoder.
        assert!(subscribed("franka_ros1.bag").0.is_empty());
    }

    fn joint_state(names: &[&str], pos: &[f64]) -> Value {
        Value::Struct(vec![
            (
                "name".into(),
                Value::Array(names.iter().map(|n| Value::String(n.to_string())).collect()),
            ),
            ("position".into(), Value::F64s(pos.to_vec())),
        ])
    }

    fn map(toml_text: &str) -> TopicMap {
        toml::from_str(toml_text).unwrap()
    }

    #[test]
    fn joints_are_taken_by_name_whatever_their_order() {
        let m = map(r#"topic = "/j"
               field = "position"
               names = ["b", "a"]
               slots = ["right_arm.0-1"]"#);
        m.validate("t").unwrap();
        let mut cache = None;
        let mut out = Vec::new();
        extract(
            &m,
            &joint_state(&["a", "b", "c"], &[1.0, 2.0, 3.0]),
            &mut cache,
            &mut out,
        )
        .unwrap();
        extract(
            &m,
            &joint_state(&["c", "b", "a"], &[3.0, 2.0, 1.0]),
            &mut cache,
            &mut out,
        )
        .unwrap();
        assert_eq!(out, [2.0, 1.0, 2.0, 1.0]);
        let e = extract(&m, &joint_state(&["a"], &[1.0]), &mut cache, &mut out).unwrap_err();
        assert!(e.contains("joint \"b\" is not in `name`"), "{e}");
    }

    #[test]
    fn widths_must_match_the_slots() {
        let m = map(r#"topic = "/j"
               field = "position"
               slots = ["right_arm.0-2"]"#);
        let mut out = Vec::new();
        let e = extract(&m, &joint_state(&["a"], &[1.0, 2.0]), &mut None, &mut out).unwrap_err();
        assert!(e.contains("has 2 values, 3 slots"), "{e}");
        let bad = map(r#"topic = "/p"
               fields = ["pose.orientation.x", "pose.orientation.y"]
               slots = ["right_ee_quat.0-1"]
               interp = "quat""#);
        let e = bad
            .validate("sources[0].bag.action[0]")
            .unwrap_err()
            .to_string();
        assert!(e.contains("whole x, y, z, w quaternions"), "{e}");
    }

    #[test]
    fn latest_text_per_step() {
        let texts = vec![(1.0, "pick".to_string()), (2.0, "place".to_string())];
        let (d, ids) = per_frame_text(&texts, &[0.5, 1.0, 1.5, 2.0, 3.0]);
        assert_eq!(d, ["pick", "place"]);
        assert_eq!(ids, [0, 0, 0, 1, 1]);
    }
}
