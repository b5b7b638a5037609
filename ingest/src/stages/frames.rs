//! Frames a VLM can read: the video frames a `vqa` or `action_chunks`
//! dataset references (`<video>#frame=<N>`), decoded by ffmpeg and stored as
//! JPEG in an `images` dataset keyed by the reference.
//!
//! A trainer should not carry a video decoder, and decoding a frame means
//! decoding from the previous keyframe, so frames are decoded once, here,
//! per video file: one ffmpeg process selects every needed frame by its
//! index (`select=eq(n,N)+...`), scales it and writes MJPEG to a pipe. Each
//! frame's presentation time is checked against `index / frame rate`, so a
//! variable-frame-rate file whose indices do not mean what the reference
//! assumes is reported instead of silently giving the wrong moment. A frame
//! that cannot be produced (a missing file, an index past the end) is a
//! per-record error naming the file and frame; the other frames land.
//! Images stored rather than filmed (HDF5 image rows, a recording's image
//! messages, RLDS images inside TFRecord records) go through the same
//! scaler and encoder.
//! ffmpeg is a subprocess, not a linked library: the build stays free of
//! codec libraries, and any ffmpeg with the codecs (AV1 for LeRobot, H.264
//! for AgiBot) works: `--ffmpeg`, `$PIPELINE_FFMPEG`, or `ffmpeg` on PATH.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use jobs::{
    ErrorRecord, Job, JobError, UnitContext, UnitFailure, UnitOutput, UnitRecord, UnitSpec,
};
use records::{images_batch, images_schema, ChunkAttrs, ChunkColumns, ImageRecord, KindAttrs};
use records::{DatasetRef, ImagesAttrs, VqaAttrs, VqaColumns};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use shards::{InputFile, RecordKind, ShardLimits};

use crate::formats::example_proto::{parse_example, Values};
use crate::formats::tfrecord::RecordReader;
use crate::IngestError;
use recordings::{self as ros, Decoder};

/// Bad references listed in the manifest (all are counted).
const MAX_LISTED: usize = 100;

/// Options of [`FramesJob`].
#[derive(Debug, Clone, PartialEq)]
pub struct FramesOptions {
    /// Where the referenced files are (the source root of the chunks).
    pub video_root: PathBuf,
    /// Longest side of the written images (aspect kept); 0 keeps the size.
    pub max_side: u32,
    /// ffmpeg's MJPEG quality scale, 2 (best) to 31.
    pub quality: u32,
    pub ffmpeg: PathBuf,
    /// Video files per work unit.
    pub files_per_unit: usize,
    /// Of a chunk dataset from several sources, the one whose frames are
    /// decoded (their files live under different roots).
    pub dataset: Option<String>,
    pub shards: ShardLimits,
}

/// The frames wanted from one video file, or from one image dataset of an
/// HDF5 file (ALOHA layout: one row per frame, raw or an encoded image).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct VideoFrames {
    file: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    dataset: Option<String>,
    frames: Vec<i64>,
}

impl VideoFrames {
    /// What the references name before `#frame=`.
    fn reference(&self) -> String {
        match &self.dataset {
            Some(d) => format!("{}#{d}", self.file),
            None => self.file.clone(),
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct UnitData {
    shards: Vec<shards::WrittenShard>,
    inputs: Vec<InputFile>,
    images: u64,
    bad: Vec<String>,
}

/// `pipeline frames` as a job: one unit per `files_per_unit` video files.
pub struct FramesJob {
    input: PathBuf,
    /// The input's record kind, or `eriq` (benchmark JSON files).
    input_kind: String,
    /// The ERIQ files read, when the input is a benchmark.
    eriq: Vec<PathBuf>,
    input_ref: DatasetRef,
    out: PathBuf,
    opts: FramesOptions,
    videos: Vec<VideoFrames>,
    not_video: u64,
    decoder: String,
}

impl FramesJob {
    pub fn open(input: &Path, out: &Path, opts: FramesOptions) -> Result<Self, IngestError> {
        if !(2..=31).contains(&opts.quality) {
            return Err(IngestError::config(
                "quality",
                "must be in 2..=31 (ffmpeg -q:v)",
            ));
        }
        let decoder = ffmpeg_version(&opts.ffmpeg)?;
        let eriq = eriq_files(input)?;
        if !eriq.is_empty() {
            if opts.dataset.is_some() {
                return Err(IngestError::config(
                    "dataset",
                    "--dataset picks a source of a chunk dataset; ERIQ files' images all \
                     resolve under the one --video-root",
                ));
            }
            let (refs, rows, xxh3) = eriq_refs(&eriq)?;
            let mut job = Self::new(input, "eriq", refs, rows, xxh3, out, opts, decoder);
            job.eriq = eriq;
            return Ok(job);
        }
        let m = shards::Manifest::load(input)?;
        let (refs, rows, manifest_xxh3) = match m.kind {
            RecordKind::Vqa if opts.dataset.is_some() => {
                return Err(IngestError::config(
                    "dataset",
                    "--dataset picks a source of a chunk dataset; a vqa dataset's references \
                     all resolve under the one --video-root",
                ))
            }
            RecordKind::Vqa => vqa_refs(input)?,
            RecordKind::ActionChunks => chunk_refs(input, opts.dataset.as_deref())?,
            other => {
                return Err(IngestError::meta(
                    input,
                    format!(
                        "{other} datasets reference no frames: give a vqa or action_chunks \
                         dataset, or ERIQ benchmark files"
                    ),
                ))
            }
        };
        let kind = m.kind.to_string();
        Ok(Self::new(
            input,
            &kind,
            refs,
            rows,
            manifest_xxh3,
            out,
            opts,
            decoder,
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn new(
        input: &Path,
        kind: &str,
        refs: Vec<String>,
        rows: u64,
        manifest_xxh3: String,
        out: &Path,
        opts: FramesOptions,
        decoder: String,
    ) -> Self {
        let (videos, not_video) = group(refs);
        FramesJob {
            input: input.to_path_buf(),
            input_kind: kind.to_string(),
            eriq: Vec::new(),
            input_ref: DatasetRef {
                path: input.display().to_string(),
                manifest_xxh3,
                rows,
            },
            out: out.to_path_buf(),
            opts,
            videos,
            not_video,
            decoder,
        }
    }

    fn decode_file(
        &self,
        v: &VideoFrames,
        records: &mut RecordIndex,
        rows: &mut Vec<ImageRecord>,
        bad: &mut Vec<String>,
    ) {
        let path = self.opts.video_root.join(&v.file);
        let name = v.reference();
        let bad_all = |bad: &mut Vec<String>, reason: &str| {
            bad.extend(
                v.frames
                    .iter()
                    .map(|f| format!("{name}: frame {f}: {reason}")),
            );
        };
        if !path.exists() {
            let root = self.opts.video_root.display();
            return bad_all(bad, &format!("no such file under {root}"));
        }
        let decoded = match &v.dataset {
            Some(d) if is_hdf5(&v.file) => decode_rows(&self.opts, &path, d, &v.frames),
            Some(inner) if record_feature(inner).is_some() => {
                let (record, feature) = record_feature(inner).expect("checked");
                decode_record(&self.opts, records, &path, record, feature, &v.frames)
            }
            Some(topic) => decode_messages(&self.opts, &path, topic, &v.frames),
            None => decode(&self.opts, &path, &v.frames),
        };
        match decoded {
            Err(reason) => bad_all(bad, &reason),
            Ok(decoded) => {
                for (frame, got) in v.frames.iter().zip(decoded) {
                    match got {
                        Ok(d) => rows.push(ImageRecord {
                            key: records::frame_key(&name, *frame),
                            file: v.file.clone(),
                            frame_index: *frame,
                            timestamp: d.time,
                            width: d.width,
                            height: d.height,
                            jpeg: d.jpeg,
                        }),
                        Err(reason) => bad.push(format!("{name}: frame {frame}: {reason}")),
                    }
                }
            }
        }
    }
}

/// ERIQ benchmark files to read: `input` itself when it is a `.json` file,
/// every `*.json` of a folder without a shard manifest (what
/// `pipeline make-eriq` writes to `OUT/eriq`), else none.
fn eriq_files(input: &Path) -> Result<Vec<PathBuf>, IngestError> {
    if input.is_file() {
        let json = input.extension().is_some_and(|e| e == "json");
        return Ok(if json {
            vec![input.to_path_buf()]
        } else {
            Vec::new()
        });
    }
    if !input.is_dir() || input.join(shards::MANIFEST_FILE).exists() {
        return Ok(Vec::new());
    }
    let mut files = Vec::new();
    for e in std::fs::read_dir(input).map_err(|e| IngestError::io(input, e))? {
        let p = e.map_err(|e| IngestError::io(input, e))?.path();
        if p.extension().is_some_and(|e| e == "json") && p.is_file() {
            files.push(p);
        }
    }
    files.sort();
    Ok(files)
}

/// The `image` entries of every record of ERIQ benchmark files, the record
/// count, and an xxh3 over the files' bytes in order (what the images were
/// made from).
fn eriq_refs(files: &[PathBuf]) -> Result<(Vec<String>, u64, String), IngestError> {
    let (mut refs, mut rows) = (Vec::new(), 0u64);
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    for f in files {
        let bytes = std::fs::read(f).map_err(|e| IngestError::io(f, e))?;
        h.update(&bytes);
        let v: Value = serde_json::from_slice(&bytes)
            .map_err(|e| IngestError::meta(f, format!("not JSON: {e}")))?;
        let records = v
            .as_array()
            .ok_or_else(|| IngestError::meta(f, "an ERIQ file is a JSON array of records"))?;
        for (i, r) in records.iter().enumerate() {
            let bad = |why: &str| IngestError::Record {
                path: f.clone(),
                record: i as u64,
                episode: None,
                reason: why.to_string(),
            };
            let images = match r.get("image") {
                None => continue,
                Some(Value::String(one)) => vec![one.as_str()],
                Some(Value::Array(list)) => list
                    .iter()
                    .map(|x| x.as_str().ok_or_else(|| bad("`image` holds a non-string")))
                    .collect::<Result<_, _>>()?,
                Some(_) => return Err(bad("`image` is neither a string nor a list")),
            };
            refs.extend(images.into_iter().map(str::to_string));
            rows += 1;
        }
    }
    Ok((refs, rows, format!("{:016x}", h.digest())))
}

fn vqa_refs(dir: &Path) -> Result<(Vec<String>, u64, String), IngestError> {
    let ds = VqaAttrs::open(dir)?;
    let mut refs = Vec::new();
    for rb in ds.shards.iter() {
        let rb = rb?;
        let c = VqaColumns::new(&rb).map_err(|e| records::RecordError::column(dir, e))?;
        for i in 0..rb.num_rows() {
            refs.extend(c.image_paths(i).map(str::to_string));
        }
    }
    Ok((refs, ds.shards.len(), ds.manifest_xxh3))
}

/// The frame references of a chunk dataset's rows from one source: each
/// source has its own root, so a dataset of several needs `only`.
fn chunk_refs(dir: &Path, only: Option<&str>) -> Result<(Vec<String>, u64, String), IngestError> {
    let ds = ChunkAttrs::open(dir)?;
    let (h, s) = (ds.attrs.horizon, ds.attrs.slots);
    let mut refs = Vec::new();
    let mut names = std::collections::BTreeSet::new();
    for rb in ds.shards.iter() {
        let rb = rb?;
        let c = ChunkColumns::new(&rb, h, s).map_err(|e| records::RecordError::column(dir, e))?;
        for i in 0..rb.num_rows() {
            let name = c.dataset.value(i);
            names.insert(name.to_string());
            if only.is_some_and(|o| o != name) {
                continue;
            }
            refs.extend(
                c.video
                    .row(i)
                    .map(|v| records::frame_key(v.path, v.frame_index)),
            );
        }
    }
    let list = || names.iter().cloned().collect::<Vec<_>>().join(", ");
    match only {
        None if names.len() > 1 => Err(IngestError::config(
            "dataset",
            format!(
                "the chunks come from {} sources ({}), each under its own root: pass --dataset \
                 NAME with that source's --video-root",
                names.len(),
                list()
            ),
        )),
        Some(o) if !names.contains(o) => Err(IngestError::config(
            "dataset",
            format!("no chunks of dataset {o:?} (datasets: {})", list()),
        )),
        _ => Ok((refs, ds.shards.len(), ds.manifest_xxh3)),
    }
}

/// Where a reference's frame lives: a video file, an image dataset of an
/// HDF5 file (`<file>.hdf5#/observations/images/<cam>`), an image topic
/// of a recording (`<recording>#/<topic>`) or an image feature of a
/// TFRecord record (`<file>#<record>#<feature>`, RLDS); `None` for what
/// this stage does not decode.
fn locate(r: &str) -> Option<(String, Option<String>, i64)> {
    let (loc, n) = records::split_frame_key(r).filter(|&(_, n)| n >= 0)?;
    match loc.split_once('#') {
        None => Some((loc.to_string(), None, n)),
        Some((file, inner)) if inner.starts_with('/') || record_feature(inner).is_some() => {
            Some((file.to_string(), Some(inner.to_string()), n))
        }
        Some(_) => None,
    }
}

/// `<record>#<feature>` of an RLDS reference.
fn record_feature(inner: &str) -> Option<(u64, &str)> {
    let (rec, feature) = inner.split_once('#')?;
    let rec = rec
        .parse()
        .ok()
        .filter(|_| rec.bytes().all(|b| b.is_ascii_digit()))?;
    (!feature.is_empty()).then_some((rec, feature))
}

fn is_hdf5(file: &str) -> bool {
    file.ends_with(".hdf5") || file.ends_with(".h5")
}

/// Units of `per_unit` distinct files: the streams of one file (an HDF5
/// file's cameras, a recording's topics, a TFRecord file's records) stay
/// in one unit, so the file is opened and hashed once.
fn by_files(videos: &[VideoFrames], per_unit: usize) -> Vec<&[VideoFrames]> {
    let mut units = Vec::new();
    let (mut start, mut files) = (0, 0);
    for (i, v) in videos.iter().enumerate() {
        if i > 0 && videos[i - 1].file != v.file {
            files += 1;
            if files == per_unit {
                units.push(&videos[start..i]);
                (start, files) = (i, 0);
            }
        }
    }
    if start < videos.len() {
        units.push(&videos[start..]);
    }
    units
}

/// Distinct frames per video file (or HDF5 image dataset), in file and
/// frame order, and the count of distinct references not decoded here.
fn group(refs: Vec<String>) -> (Vec<VideoFrames>, u64) {
    type Key = (String, Option<String>);
    let mut by_file: BTreeMap<Key, std::collections::BTreeSet<i64>> = BTreeMap::new();
    let mut not_video = std::collections::BTreeSet::new();
    for r in refs {
        match locate(&r) {
            Some((file, ds, n)) => {
                by_file.entry((file, ds)).or_default().insert(n);
            }
            None => {
                not_video.insert(r);
            }
        }
    }
    let videos = by_file
        .into_iter()
        .map(|((file, dataset), f)| VideoFrames {
            file,
            dataset,
            frames: f.into_iter().collect(),
        })
        .collect();
    (videos, not_video.len() as u64)
}

/// The first line of `ffmpeg -version`, or an error saying what to install.
fn ffmpeg_version(ffmpeg: &Path) -> Result<String, IngestError> {
    let out = Command::new(ffmpeg).arg("-version").output().map_err(|e| {
        IngestError::config(
            "ffmpeg",
            format!(
                "cannot run {} ({e}): install ffmpeg (Debian: apt install ffmpeg), or pass \
                 --ffmpeg PATH / set PIPELINE_FFMPEG",
                ffmpeg.display()
            ),
        )
    })?;
    let text = String::from_utf8_lossy(&out.stdout);
    Ok(text.lines().next().unwrap_or_default().to_string())
}

struct Decoded {
    time: f64,
    width: i32,
    height: i32,
    jpeg: Vec<u8>,
}

/// Runs of consecutive frame indices `[first, last]` of sorted `frames`.
fn runs(frames: &[i64]) -> Vec<(i64, i64)> {
    let mut out: Vec<(i64, i64)> = Vec::new();
    for &f in frames {
        match out.last_mut() {
            Some((_, last)) if *last + 1 == f => *last = f,
            _ => out.push((f, f)),
        }
    }
    out
}

/// Runs selected by one ffmpeg process (its select expression stays short).
const RUNS_PER_CALL: usize = 64;

/// Every frame of `frames` (sorted, distinct) of the video at `path`, in
/// order; `Err` for the whole file when ffmpeg cannot read it.
fn decode(
    opts: &FramesOptions,
    path: &Path,
    frames: &[i64],
) -> Result<Vec<Result<Decoded, String>>, String> {
    let mut out = Vec::with_capacity(frames.len());
    let all = runs(frames);
    for batch in all.chunks(RUNS_PER_CALL) {
        let (a, b) = (batch[0].0, batch[batch.len() - 1].1);
        let wanted: Vec<i64> = frames
            .iter()
            .copied()
            .filter(|f| (a..=b).contains(f))
            .collect();
        out.extend(decode_runs(opts, path, batch, &wanted)?);
    }
    Ok(out)
}

/// The frames of `runs` (which are `wanted`) from one ffmpeg process.
fn decode_runs(
    opts: &FramesOptions,
    path: &Path,
    runs: &[(i64, i64)],
    wanted: &[i64],
) -> Result<Vec<Result<Decoded, String>>, String> {
    let select: Vec<String> = runs
        .iter()
        .map(|(a, b)| format!("between(n\\,{a}\\,{b})"))
        .collect();
    let mut vf = format!("select='{}',showinfo", select.join("+"));
    if opts.max_side > 0 {
        vf = format!("{vf},{}", scale_filter(opts.max_side));
    }
    let mut cmd = Command::new(&opts.ffmpeg);
    cmd.args(["-hide_banner", "-nostdin", "-nostats", "-v", "info", "-i"])
        .arg(path)
        .args(["-vf", &vf]);
    let out = mjpeg_to_stdout(&mut cmd, opts)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("running {}: {e}", opts.ffmpeg.display()))?;
    if !out.status.success() {
        return Err(ffmpeg_failure(&out));
    }
    let log = String::from_utf8_lossy(&out.stderr);
    let rate = frame_rate(&log).ok_or("ffmpeg reported no frame rate")?;
    let times = pts_times(&log);
    let images = split_jpegs(&out.stdout);
    if images.len() != times.len() {
        return Err(format!(
            "ffmpeg wrote {} images for {} selected frames",
            images.len(),
            times.len()
        ));
    }
    let mut got: BTreeMap<i64, (f64, &[u8])> = BTreeMap::new();
    for (t, jpeg) in times.into_iter().zip(images) {
        got.insert((t * rate).round() as i64, (t, jpeg));
    }
    Ok(wanted
        .iter()
        .map(|f| {
            let (t, jpeg) = got.get(f).ok_or_else(|| {
                "not in the video (past its last frame, or frame times are not index / rate)"
                    .to_string()
            })?;
            let expected = *f as f64 / rate;
            if (t - expected).abs() > 0.5 / rate {
                return Err(format!(
                    "decoded at {t} s, expected {expected} s (variable frame rate?)"
                ));
            }
            decoded(jpeg.to_vec(), *t)
        })
        .collect())
}

/// A still read for one frame (its time, NaN where it has none), or why
/// it could not be.
type TimedStill = Result<(f64, Still), String>;

/// A still image to re-encode: its bytes and how ffmpeg is to read them.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Still {
    Jpeg(Vec<u8>),
    Png(Vec<u8>),
    /// Raw pixels of one frame, in an ffmpeg pixel format.
    Raw {
        pix_fmt: &'static str,
        width: usize,
        height: usize,
        bytes: Vec<u8>,
    },
}

impl Still {
    /// An encoded image, told by its magic bytes (padding after it is
    /// ignored: decoders stop at its end).
    fn encoded(bytes: &[u8]) -> Result<Still, String> {
        if bytes.starts_with(&[0xFF, 0xD8]) {
            let jpeg = split_jpegs(bytes).first().map(|j| j.to_vec());
            return jpeg
                .map(Still::Jpeg)
                .ok_or_else(|| "a JPEG without its end".into());
        }
        if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            return Ok(Still::Png(bytes.to_vec()));
        }
        Err("not a JPEG or PNG image".into())
    }

    /// ffmpeg's input options for a run of stills of this kind.
    fn input_args(&self) -> Vec<String> {
        let v = |a: &[&str]| a.iter().map(|s| s.to_string()).collect();
        match self {
            Still::Jpeg(_) => v(&["-f", "image2pipe", "-c:v", "mjpeg"]),
            Still::Png(_) => v(&["-f", "image2pipe", "-c:v", "png"]),
            Still::Raw {
                pix_fmt,
                width,
                height,
                ..
            } => v(&[
                "-f",
                "rawvideo",
                "-pix_fmt",
                pix_fmt,
                "-s",
                &format!("{width}x{height}"),
            ]),
        }
    }

    fn bytes(&self) -> &[u8] {
        match self {
            Still::Jpeg(b) | Still::Png(b) | Still::Raw { bytes: b, .. } => b,
        }
    }

    /// Width and height, from the image's own header.
    pub(crate) fn size(&self) -> Option<(u32, u32)> {
        match self {
            Still::Jpeg(b) => jpeg_size(b).map(|(w, h)| (w as u32, h as u32)),
            // IHDR: width and height, big-endian, at bytes 16..24.
            Still::Png(b) if b.len() >= 24 => Some((
                u32::from_be_bytes([b[16], b[17], b[18], b[19]]),
                u32::from_be_bytes([b[20], b[21], b[22], b[23]]),
            )),
            Still::Png(_) => None,
            Still::Raw { width, height, .. } => Some((*width as u32, *height as u32)),
        }
    }
}

/// Re-encodes every still, each run of one kind and size through one
/// ffmpeg process; `time` is kept per still.
fn encode_stills(opts: &FramesOptions, stills: Vec<TimedStill>) -> Vec<Result<Decoded, String>> {
    let mut out: Vec<Result<Decoded, String>> = stills
        .iter()
        .map(|s| match s {
            Ok(_) => Err("not encoded".into()),
            Err(e) => Err(e.clone()),
        })
        .collect();
    // Stills read the same way (kind and size) share one ffmpeg run.
    let mut runs: BTreeMap<Vec<String>, Vec<usize>> = BTreeMap::new();
    for (k, s) in stills.iter().enumerate() {
        if let Ok((_, still)) = s {
            runs.entry(still.input_args()).or_default().push(k);
        }
    }
    for (input, run) in &runs {
        let bytes: Vec<&[u8]> = run
            .iter()
            .filter_map(|&k| stills[k].as_ref().ok().map(|(_, s)| s.bytes()))
            .collect();
        let encoded = reencode(opts, input, &bytes);
        for (i, &k) in run.iter().enumerate() {
            let time = stills[k].as_ref().map_or(f64::NAN, |(t, _)| *t);
            out[k] = match &encoded {
                Err(e) => Err(e.clone()),
                Ok(jpegs) => decoded(jpegs[i].clone(), time),
            };
        }
    }
    out
}

/// Rows `frames` of the image dataset `key` of an HDF5 file. A 4-D
/// (frames, H, W, 3) dataset holds raw RGB rows; a 2-D (frames, bytes) one
/// an encoded image per row, zero-padded (the image ends at its end
/// marker, so the recorder's `compress_len` is not needed). Rows have no
/// presentation time: `timestamp` is NaN.
fn decode_rows(
    opts: &FramesOptions,
    path: &Path,
    key: &str,
    frames: &[i64],
) -> Result<Vec<Result<Decoded, String>>, String> {
    Ok(encode_stills(opts, read_rows(path, key, frames)?))
}

/// Rows `frames` of the image dataset `key` of an HDF5 file, as stills.
fn read_rows(path: &Path, key: &str, frames: &[i64]) -> Result<Vec<TimedStill>, String> {
    let h5 = crate::formats::hdf5::H5::open(path)?;
    let (shape, _) = h5
        .shape(key)?
        .ok_or_else(|| format!("{key} is missing or empty"))?;
    let raw = match shape.as_slice() {
        [_, h, w, 3] => Some((*w, *h)),
        [_, _] => None,
        other => {
            return Err(format!(
                "{key} has shape {other:?}: expected (frames, H, W, 3) or (frames, bytes)"
            ))
        }
    };
    let read = |f: i64| -> Result<(f64, Still), String> {
        let row = h5.read_u8_row(key, usize::try_from(f).map_err(|e| e.to_string())?)?;
        let still = match raw {
            Some((width, height)) => Still::Raw {
                pix_fmt: "rgb24",
                width,
                height,
                bytes: row,
            },
            None => Still::encoded(&row)?,
        };
        Ok((f64::NAN, still))
    };
    Ok(frames.iter().map(|&f| read(f)).collect())
}

/// Entries `frames` (step indices) of the bytes feature `feature` of record
/// `record` of a TFRecord file: RLDS stores each step's image, encoded
/// (JPEG or PNG), in the episode's record. No presentation time:
/// `timestamp` is NaN.
fn decode_record(
    opts: &FramesOptions,
    records: &mut RecordIndex,
    path: &Path,
    record: u64,
    feature: &str,
    frames: &[i64],
) -> Result<Vec<Result<Decoded, String>>, String> {
    let data = records.read(path, record)?;
    let ex = parse_example(&data)
        .map_err(|e| format!("record {record}: malformed tf.train.Example: {e}"))?;
    let images = match ex.features.get(feature) {
        Some(Values::Bytes(b)) => b,
        Some(v) => {
            let kind = v.kind();
            return Err(format!(
                "record {record}: feature {feature} is a {kind}, not images"
            ));
        }
        None => return Err(format!("record {record} has no feature {feature}")),
    };
    let still = |f: i64| -> Result<(f64, Still), String> {
        let bytes = usize::try_from(f)
            .ok()
            .and_then(|f| images.get(f))
            .ok_or_else(|| format!("past the record's {} images", images.len()))?;
        Ok((f64::NAN, Still::encoded(bytes)?))
    };
    Ok(encode_stills(
        opts,
        frames.iter().map(|&f| still(f)).collect(),
    ))
}

/// Where each record of a TFRecord file starts, found once per file and
/// unit by walking the framing (headers only), so every camera of every
/// record is one seek on the open file, not a walk from the start.
#[derive(Default)]
struct RecordIndex {
    file: PathBuf,
    reader: Option<FileRecords>,
    /// Header offsets of the records before the first broken one.
    starts: Vec<u64>,
    /// Why the walk stopped early, if it did.
    broken: Option<String>,
}

type FileRecords = RecordReader<std::io::BufReader<std::fs::File>>;

impl RecordIndex {
    /// The data of record `record` (from 0), its CRCs checked.
    fn read(&mut self, path: &Path, record: u64) -> Result<Vec<u8>, String> {
        if self.file != path {
            self.index(path)?;
        }
        let Some(&at) = self.starts.get(record as usize) else {
            let n = self.starts.len();
            return Err(match &self.broken {
                Some(why) => {
                    format!("record {record}: the file is unreadable after record {n}: {why}")
                }
                None => format!("the file has {n} records, not {}", record + 1),
            });
        };
        let r = self.reader.as_mut().expect("indexed above");
        r.seek_to(at).map_err(|e| e.to_string())?;
        let n = r.next_header().map_err(|e| e.to_string())?;
        let n = n.ok_or_else(|| format!("record {record}: the file shrank"))?;
        r.read_data(n).map_err(|e| format!("record {record}: {e}"))
    }

    fn index(&mut self, path: &Path) -> Result<(), String> {
        // Opened first: a file that does not open leaves no half-made index.
        let reader = open_records(path)?;
        *self = RecordIndex {
            file: path.to_path_buf(),
            ..Default::default()
        };
        let r = self.reader.insert(reader);
        loop {
            let at = r.offset();
            match r.next_header() {
                Ok(Some(n)) => {
                    self.starts.push(at);
                    r.skip_data_by_seeking(n, Some(0))
                        .map_err(|e| e.to_string())?;
                }
                Ok(None) => return Ok(()),
                Err(e) => {
                    self.broken = Some(e.to_string());
                    return Ok(());
                }
            }
        }
    }
}

fn open_records(path: &Path) -> Result<FileRecords, String> {
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let len = file.metadata().map_err(|e| e.to_string())?.len();
    Ok(RecordReader::new(std::io::BufReader::new(file), len))
}

/// Messages `frames` (indices on the topic) of an image topic of a
/// recording: `sensor_msgs/CompressedImage` (JPEG or PNG) or raw
/// `sensor_msgs/Image` (`rgb8`, `bgr8`, `mono8`). `timestamp` is the
/// message's log time.
fn decode_messages(
    opts: &FramesOptions,
    path: &Path,
    topic: &str,
    frames: &[i64],
) -> Result<Vec<Result<Decoded, String>>, String> {
    Ok(encode_stills(opts, read_messages(path, topic, frames)?))
}

/// Messages `frames` (sorted, distinct indices on the topic) of an image
/// topic, as stills at their log times.
fn read_messages(path: &Path, topic: &str, frames: &[i64]) -> Result<Vec<TimedStill>, String> {
    let bag = ros::open_bag(path).map_err(|e| e.to_string())?;
    let conn = bag
        .connections()
        .iter()
        .find(|c| c.topic == topic)
        .ok_or_else(|| format!("topic {topic} is not in the recording"))?;
    let decoder = Decoder::new(conn, path, None).map_err(|e| e.to_string())?;
    let last = frames.last().copied().unwrap_or(-1);
    let mut found: BTreeMap<i64, TimedStill> = BTreeMap::new();
    for msg in bag.messages(&[conn.id]).map_err(|e| e.to_string())? {
        let msg = msg.map_err(|e| e.to_string())?;
        let i = msg.index as i64;
        if i > last {
            break;
        }
        if frames.binary_search(&i).is_ok() {
            let still = decoder
                .decode(&msg)
                .map_err(|e| e.to_string())
                .and_then(|v| image_message(&v));
            found.insert(i, still.map(|s| (msg.log_time as f64 * 1e-9, s)));
        }
    }
    Ok(frames
        .iter()
        .map(|f| {
            found
                .remove(f)
                .unwrap_or_else(|| Err("past the topic's last message".into()))
        })
        .collect())
}

/// The stills of frames `frames` (any order, repeats allowed) of a stored
/// image stream `<file>#<dataset or topic>` under `root`: HDF5 image rows
/// or a recording's image messages (RLDS record images are not read here).
pub(crate) fn read_stills(
    root: &Path,
    reference: &str,
    frames: &[i64],
) -> Result<Vec<Still>, String> {
    let (file, inner) = reference
        .split_once('#')
        .ok_or_else(|| format!("{reference}: not a stored image stream"))?;
    let path = root.join(file);
    let mut wanted: Vec<i64> = frames.to_vec();
    wanted.sort_unstable();
    wanted.dedup();
    let got = if is_hdf5(file) {
        read_rows(&path, inner, &wanted)?
    } else if inner.starts_with('/') && record_feature(inner).is_none() {
        read_messages(&path, inner, &wanted)?
    } else {
        return Err(format!(
            "{reference}: images inside TFRecord records are not encoded to video"
        ));
    };
    let by_frame: BTreeMap<i64, TimedStill> = wanted.into_iter().zip(got).collect();
    frames
        .iter()
        .map(|f| match &by_frame[f] {
            Ok((_, still)) => Ok(still.clone()),
            Err(e) => Err(format!("{reference}: frame {f}: {e}")),
        })
        .collect()
}

/// Encodes `stills` (one kind; raw frames of one size) as an H.264 mp4 at
/// `fps` into `out`, every frame scaled to `size` (even width and height,
/// as yuv420p needs; one size for every episode of a camera): LeRobot's
/// video settings (yuv420p, a keyframe every 2 frames, so any frame
/// decodes fast), one encoder thread and bit-exact flags, so the bytes
/// depend on the ffmpeg build only.
pub(crate) fn encode_video(
    ffmpeg: &Path,
    stills: &[Still],
    fps: f64,
    size: (u32, u32),
    out: &Path,
) -> Result<(), String> {
    use std::io::Write;
    let first = stills.first().ok_or("no frames to encode")?;
    if let Some(k) = stills
        .iter()
        .position(|s| s.input_args() != first.input_args())
    {
        return Err(format!(
            "frame {k} is stored differently from frame 0 (kind or size): cannot be one video"
        ));
    }
    let scale = format!("scale={}:{}:flags=bicubic", size.0, size.1);
    let mut cmd = Command::new(ffmpeg);
    cmd.args(["-hide_banner", "-nostdin", "-nostats", "-v", "error", "-y"])
        .args(["-framerate", &format!("{fps}")])
        .args(first.input_args())
        .args(["-i", "-", "-vf", &scale])
        .args([
            "-c:v", "libx264", "-pix_fmt", "yuv420p", "-g", "2", "-crf", "23",
        ])
        .args([
            "-threads",
            "1",
            "-flags",
            "+bitexact",
            "-fflags",
            "+bitexact",
        ])
        .args(["-map_metadata", "-1", "-movflags", "+faststart"])
        .arg(out)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let mut child = cmd
        .spawn()
        .map_err(|e| format!("running {}: {e}", ffmpeg.display()))?;
    let mut stdin = child.stdin.take().expect("stdin is piped");
    let data: Vec<u8> = stills.iter().flat_map(|s| s.bytes().to_vec()).collect();
    let writer = std::thread::spawn(move || stdin.write_all(&data));
    let result = child
        .wait_with_output()
        .map_err(|e| format!("ffmpeg: {e}"))?;
    let _ = writer.join();
    if result.status.success() {
        Ok(())
    } else {
        Err(ffmpeg_failure(&result))
    }
}

/// The picture of a decoded image message.
fn image_message(v: &ros::Value) -> Result<Still, String> {
    let data = match v.field("data") {
        Some(ros::Value::U8s(d)) => d,
        _ => return Err("the message has no uint8[] `data`".into()),
    };
    if v.field("format").is_some() {
        return Still::encoded(data);
    }
    let num = |f: &str| v.field(f).and_then(|x| x.as_f64()).map(|x| x as usize);
    let (width, height) = match (num("width"), num("height")) {
        (Some(w), Some(h)) => (w, h),
        _ => return Err("neither a CompressedImage nor an Image message".into()),
    };
    let encoding = v
        .field("encoding")
        .and_then(|e| e.as_str())
        .unwrap_or_default();
    let (pix_fmt, channels) = match encoding {
        "rgb8" => ("rgb24", 3),
        "bgr8" => ("bgr24", 3),
        "mono8" => ("gray", 1),
        other => {
            return Err(format!(
                "image encoding {other:?} is not supported (rgb8, bgr8, mono8)"
            ))
        }
    };
    let row = width * channels;
    let step = num("step").unwrap_or(row);
    if step < row || data.len() < step * height {
        return Err(format!(
            "{} bytes of data for {height} rows of step {step}",
            data.len()
        ));
    }
    let bytes = (0..height)
        .flat_map(|y| &data[y * step..y * step + row])
        .copied()
        .collect();
    Ok(Still::Raw {
        pix_fmt,
        width,
        height,
        bytes,
    })
}

/// `images` (read as `input` says: ffmpeg's options before `-i`) through
/// ffmpeg's scaler and MJPEG encoder, one output per input.
fn reencode(
    opts: &FramesOptions,
    input: &[String],
    images: &[&[u8]],
) -> Result<Vec<Vec<u8>>, String> {
    use std::io::Write;
    if images.is_empty() {
        return Ok(Vec::new());
    }
    let mut cmd = Command::new(&opts.ffmpeg);
    cmd.args(["-hide_banner", "-nostdin", "-nostats", "-v", "error"]);
    cmd.args(input);
    cmd.args(["-i", "-"]);
    if opts.max_side > 0 {
        cmd.args(["-vf", &scale_filter(opts.max_side)]);
    }
    mjpeg_to_stdout(&mut cmd, opts)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = cmd
        .spawn()
        .map_err(|e| format!("running {}: {e}", opts.ffmpeg.display()))?;
    let mut stdin = child.stdin.take().expect("stdin is piped");
    let data: Vec<u8> = images.concat();
    // Written from another thread: ffmpeg's output must be drained while
    // its input is still being written.
    let writer = std::thread::spawn(move || stdin.write_all(&data));
    let out = child
        .wait_with_output()
        .map_err(|e| format!("ffmpeg: {e}"))?;
    let _ = writer.join();
    if !out.status.success() {
        return Err(ffmpeg_failure(&out));
    }
    let jpegs: Vec<Vec<u8>> = split_jpegs(&out.stdout)
        .into_iter()
        .map(<[u8]>::to_vec)
        .collect();
    if jpegs.len() != images.len() {
        return Err(format!(
            "ffmpeg wrote {} images for {}",
            jpegs.len(),
            images.len()
        ));
    }
    Ok(jpegs)
}

/// The output side every ffmpeg run shares: each frame as it comes, MJPEG
/// at the configured quality, to stdout.
/// MJPEG to stdout, bit-exact: the C integer DCT, no version comment and
/// bit-exact pixel-format conversion, so the bytes depend on the ffmpeg
/// build, not on the CPU's SIMD paths.
fn mjpeg_to_stdout<'a>(cmd: &'a mut Command, opts: &FramesOptions) -> &'a mut Command {
    cmd.args([
        "-fps_mode",
        "passthrough",
        "-f",
        "image2pipe",
        "-c:v",
        "mjpeg",
        "-flags",
        "+bitexact",
        "-dct",
        "int",
        "-sws_flags",
        "bicubic+accurate_rnd+bitexact",
    ])
    .args(["-q:v", &opts.quality.to_string(), "-"])
}

/// A re-encoded image with its size read from its frame header.
fn decoded(jpeg: Vec<u8>, time: f64) -> Result<Decoded, String> {
    let (width, height) = jpeg_size(&jpeg).ok_or("ffmpeg wrote an image without a frame header")?;
    Ok(Decoded {
        time,
        width,
        height,
        jpeg,
    })
}

/// The scale filter that fits images into `s` x `s`, aspect kept, never up.
/// Fit within `s` x `s`, aspect kept; bicubic with the bit-exact,
/// accurately rounded paths (the same pixels on any CPU).
fn scale_filter(s: u32) -> String {
    format!(
        "scale='min({s},iw)':'min({s},ih)':force_original_aspect_ratio=decrease:\
         flags=bicubic+accurate_rnd+bitexact"
    )
}

/// ffmpeg's exit status and last error line.
fn ffmpeg_failure(out: &std::process::Output) -> String {
    let log = String::from_utf8_lossy(&out.stderr);
    let last = log
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or_default();
    format!("ffmpeg failed ({}): {last}", out.status)
}

/// The input frame rate showinfo reports (`frame_rate: 30/1`).
fn frame_rate(log: &str) -> Option<f64> {
    let line = log.lines().find(|l| l.contains("config in time_base"))?;
    let r = line.split("frame_rate:").nth(1)?.trim();
    let (n, d) = r.split_once('/')?;
    let (n, d): (f64, f64) = (n.trim().parse().ok()?, d.trim().parse().ok()?);
    (n > 0.0 && d > 0.0).then_some(n / d)
}

/// Presentation times (s) of the frames showinfo saw, in order.
fn pts_times(log: &str) -> Vec<f64> {
    log.lines()
        .filter(|l| l.contains("showinfo") && l.contains(" n:"))
        .filter_map(|l| {
            l.split("pts_time:")
                .nth(1)?
                .split_whitespace()
                .next()?
                .parse()
                .ok()
        })
        .collect()
}

/// The JPEG files of an MJPEG stream: each from its SOI (FF D8) to its EOI
/// (FF D9); inside entropy-coded data an FF byte is always followed by 00
/// or a restart marker, so FF D9 only ends an image.
fn split_jpegs(stream: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    let mut start = None;
    let mut i = 0;
    while i + 1 < stream.len() {
        match (stream[i], stream[i + 1], start) {
            (0xFF, 0xD8, None) => {
                start = Some(i);
                i += 2;
            }
            (0xFF, 0xD9, Some(s)) => {
                out.push(&stream[s..i + 2]);
                start = None;
                i += 2;
            }
            _ => i += 1,
        }
    }
    out
}

/// Width and height from a JPEG's start-of-frame segment.
fn jpeg_size(jpeg: &[u8]) -> Option<(i32, i32)> {
    let mut i = 2;
    while i + 9 < jpeg.len() {
        if jpeg[i] != 0xFF {
            return None;
        }
        let marker = jpeg[i + 1];
        let len = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
        if matches!(marker, 0xC0..=0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF) {
            let h = u16::from_be_bytes([jpeg[i + 5], jpeg[i + 6]]);
            let w = u16::from_be_bytes([jpeg[i + 7], jpeg[i + 8]]);
            return Some((w as i32, h as i32));
        }
        i += 2 + len;
    }
    None
}

impl Job for FramesJob {
    fn kind(&self) -> &str {
        "frames"
    }

    fn config(&self) -> Value {
        json!({
            "input": {"path": self.input.display().to_string(), "kind": self.input_kind,
                      "manifest_xxh3": self.input_ref.manifest_xxh3},
            "video_root": self.opts.video_root.display().to_string(),
            "max_side": self.opts.max_side,
            "quality": self.opts.quality,
            "decoder": self.decoder,
            "files_per_unit": self.opts.files_per_unit,
            "dataset": self.opts.dataset,
            "shards": self.opts.shards,
        })
    }

    fn output_root(&self) -> PathBuf {
        self.out.clone()
    }

    fn plan(&self) -> Result<Vec<UnitSpec>, JobError> {
        Ok(by_files(&self.videos, self.opts.files_per_unit.max(1))
            .into_iter()
            .enumerate()
            .map(|(i, group)| UnitSpec {
                id: i as u32,
                label: match group {
                    [one] => one.file.clone(),
                    [first, .., last] if first.file == last.file => first.file.clone(),
                    [first, .., last] => format!("{} .. {}", first.file, last.file),
                    [] => String::new(),
                },
                weight: group.iter().map(|v| v.frames.len() as u64).sum(),
                payload: serde_json::to_value(group).expect("payload serializes"),
            })
            .collect())
    }

    fn run_unit(&self, unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutput, UnitFailure> {
        let group: Vec<VideoFrames> = unit.payload_as()?;
        let (mut rows, mut bad, mut inputs) = (Vec::new(), Vec::new(), Vec::new());
        let mut records = RecordIndex::default();
        for (k, v) in group.iter().enumerate() {
            self.decode_file(v, &mut records, &mut rows, &mut bad);
            ctx.add_items(v.frames.len() as u64);
            // Each file once (a file's streams are consecutive in a unit).
            if group.get(k + 1).is_some_and(|n| n.file == v.file) {
                continue;
            }
            let path = self.opts.video_root.join(&v.file);
            if let Ok((bytes, xxh3)) = shards::fsio::file_xxh3(&path) {
                inputs.push(InputFile {
                    path: v.file.clone(),
                    bytes,
                    xxh3,
                });
            }
        }
        let mut w = jobs::unit_shard_writer(
            &self.out,
            unit.id,
            images_schema(),
            self.opts.shards.clone(),
        )?;
        for block in rows.chunks(256) {
            w.write(&images_batch(block))?;
        }
        let written = w.finish()?;
        let images = rows.len() as u64;
        let data = serde_json::to_value(UnitData {
            shards: written.clone(),
            inputs,
            images,
            bad,
        })
        .expect("unit data serializes");
        Ok(jobs::shard_unit_output(&written, images, images, data))
    }

    fn commit(&self, done: &[UnitRecord], failed: &[ErrorRecord]) -> Result<(), JobError> {
        let mut m = jobs::manifest_of_units(
            RecordKind::Images,
            shards::schema_fingerprint(&images_schema()),
            done,
        )?;
        let (mut images, mut bad, mut inputs) = (0u64, Vec::new(), Vec::new());
        for d in done {
            let data: UnitData = serde_json::from_value(d.output.data.clone())
                .map_err(|e| JobError::Commit(format!("unit {}: {e}", d.unit)))?;
            images += data.images;
            bad.extend(data.bad);
            inputs.extend(data.inputs);
        }
        let skipped = bad.len() as u64;
        bad.truncate(MAX_LISTED);
        ImagesAttrs {
            images_format: 1,
            source: self.input_ref.clone(),
            source_kind: self.input_kind.clone(),
            video_root: self.opts.video_root.display().to_string(),
            decode: json!({"max_side": self.opts.max_side, "jpeg_quality": self.opts.quality,
                           "decoder": self.decoder}),
            images,
            bad_records: bad,
            skipped,
            not_video: self.not_video,
            failed_units: jobs::failed_units_attr(failed),
        }
        .write_into(&mut m);
        // What the references were read from: the input's manifest, or
        // each ERIQ file.
        let read: Vec<PathBuf> = match self.eriq.is_empty() {
            true => vec![self.input.join(shards::MANIFEST_FILE)],
            false => self.eriq.clone(),
        };
        for (k, f) in read.iter().enumerate() {
            let (bytes, xxh3) = shards::fsio::file_xxh3(f)?;
            let name = f
                .file_name()
                .map(|n| n.to_string_lossy())
                .unwrap_or_default();
            let path = format!("source/{name}");
            inputs.insert(k, InputFile { path, bytes, xxh3 });
        }
        m.provenance = jobs::provenance(&self.config(), inputs);
        m.store(&self.out)?;
        Ok(())
    }

    fn clear_outputs(&self) -> Result<(), JobError> {
        jobs::clear_shard_dataset(&self.out)
    }
}

/// Runs the job (resumable like every job: a finished unit is not redone).
pub fn extract_frames(
    job: &FramesJob,
    exec: &dyn jobs::Executor,
    opts: &jobs::RunOptions,
) -> Result<jobs::JobReport, IngestError> {
    std::fs::create_dir_all(&job.out).map_err(|e| IngestError::io(&job.out, e))?;
    let dir = job.out.join(records::JOBS_DIR).join("frames");
    jobs::run(job, &dir, exec, opts).map_err(IngestError::Job)
}
