//! Open X-Embodiment RLDS datasets as TFDS writes them to disk, read without
//! TensorFlow.
//!
//! # Layout
//!
//! `sources.path` is a TFDS version folder (`<data_dir>/<name>/<version>/`):
//!
//! ```text
//! dataset_info.json                       name, version, splits[].shardLengths
//! features.json                           FeaturesDict: per-step shapes and dtypes
//! <name>-<split>.tfrecord-NNNNN-of-MMMMM  TFRecord files, one episode per record
//! ```
//!
//! Each record is a serialized `tf.train.Example` of one whole episode with
//! the features flattened by `/`: `steps/action` holds T x 7 floats,
//! `steps/is_first` T int64, `steps/language_instruction` T byte strings,
//! `steps/observation/image_0` T encoded images, `episode_metadata/*` one
//! value each. `features.json` gives every step feature's per-step shape; a
//! record whose value count is not `T * prod(shape)` is rejected naming the
//! feature and the record. T is the number of values of the action feature
//! divided by its per-step size.
//!
//! # Mapping to episodes
//!
//! * Files are the version folder's `*.tfrecord-*` files of the configured
//!   `split` (all splits when none is set), in sorted name order. The
//!   **episode index is the global record index** across those files: record
//!   `r` of the `f`-th file is episode `sum(records of files before f) + r`.
//! * Timestamps are `step / fps`, with `fps` from the config (RLDS does not
//!   record the control rate; BridgeData V2 is 5 Hz).
//! * `columns.action`, `columns.state` and `columns.instruction` name the
//!   features. A name is used as written if `features.json` has it, otherwise
//!   as a step feature with `.` read as `/`: the LeRobot-style defaults
//!   `action`, `observation.state` and `language_instruction` therefore find
//!   `steps/action`, `steps/observation/state` and
//!   `steps/language_instruction`, and the full names work too. A missing
//!   state feature means no state. An instruction feature outside `steps/`
//!   (for example `episode_metadata/instruction`) applies to every frame.
//!   Per-frame instructions are de-duplicated into the episode's table.
//!
//! # Image references (the chunk `video` column)
//!
//! Images are stored inside the records, so they are referenced, not copied:
//! every step feature that `features.json` declares as an `Image` becomes one
//! `VideoStream` with
//!
//! * `camera` = the full feature name, e.g. `steps/observation/image_0`;
//! * `path` = `<tfrecord file name>#<record index within that file>#<camera>`,
//!   relative to the source root (the version folder), e.g.
//!   `bridge_dataset-train.tfrecord-00000-of-00001#3#steps/observation/image_0`
//!   (one string per stream, as HDF5 sources name file and image dataset,
//!   so each camera's frames have their own references);
//! * `time_offset` = 0 and `fps` = the dataset fps, so a chunk's
//!   `frame_index` (`round(timestamp * fps)`) is the step index.
//!
//! To fetch the image of a chunk: read record `#N` of the file, decode its
//! `tf.train.Example`, take the bytes feature `camera` and its entry
//! `frame_index` (an encoded JPEG or PNG); `pipeline frames` does.
//!
//! # Planning and damage
//!
//! Opening the source walks every file's framing once and, per record, only
//! the bytes of the action feature (everything else is skipped with seeks),
//! to learn T without reading images. Record counts come from that walk and
//! are checked against `dataset_info.json`'s `shardLengths`. Reading verifies
//! both CRCs of every record it decodes and hashes each file it touches
//! (streamed, one record in memory at a time) for provenance.
//!
//! A record whose data CRC fails, or whose Example is malformed, fails the
//! unit holding that episode; the file's other records are unaffected. A
//! broken framing (length CRC mismatch, a length past the end of the file, a
//! truncated file) makes the damaged record and every later record of that
//! file impossible to locate: they are still listed, with 0 planned frames,
//! so that the units holding them fail with an error naming the file, the
//! record and where the framing broke, while episodes in other units (and
//! other files) still land. How many records a damaged file should have
//! comes from `shardLengths`; when `dataset_info.json` does not describe the
//! file, only the damaged record itself is listed (and the indices of later
//! files depend on that, so a warning is logged).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use serde_json::Value;
use shards::InputFile;

use crate::config::config_err;
use crate::formats::example_proto::{parse_example, parse_feature, MessageReader, Values};
use crate::formats::tfrecord::{RecordError, RecordReader};
use crate::sources::read_json;
use crate::sources::SourceInfo;
use crate::sources::{Episode, EpisodeRef, Source, VideoStream};
use crate::{IngestError, SourceConfig};

/// Default instruction feature (the LeRobot-style defaults of `action` and
/// `state` resolve the same way).
const DEFAULT_INSTRUCTION: &str = "language_instruction";

/// What `features.json` says a leaf feature holds.
#[derive(Debug, Clone, PartialEq)]
enum Leaf {
    /// A tensor stored as plain values (`encoding: none`).
    Tensor {
        dtype: String,
        dims: Vec<i64>,
    },
    /// A tensor serialized to one byte string per item (`bytes`, `zlib`).
    EncodedTensor,
    Image,
    Text,
    /// Anything else (nested sequences, videos, ...): not validated.
    Other(String),
}

#[derive(Debug, Clone)]
struct FeatureSpec {
    key: String,
    /// Under `steps/`: one item per step.
    per_step: bool,
    leaf: Leaf,
    description: Option<String>,
}

impl FeatureSpec {
    /// Values per item, when fixed.
    fn count(&self) -> Option<u64> {
        match &self.leaf {
            Leaf::Tensor { dims, .. } => dims
                .iter()
                .try_fold(1u64, |acc, &d| u64::try_from(d).ok().map(|d| acc * d)),
            Leaf::EncodedTensor | Leaf::Image | Leaf::Text => Some(1),
            Leaf::Other(_) => None,
        }
    }

    /// The `Feature` list this feature must be stored in.
    fn list_kind(&self) -> Option<&'static str> {
        match &self.leaf {
            Leaf::Tensor { dtype, .. } => Some(match dtype.as_str() {
                "float16" | "bfloat16" | "float32" | "float64" => "float_list",
                "string" => "bytes_list",
                _ => "int64_list",
            }),
            Leaf::EncodedTensor | Leaf::Image | Leaf::Text => Some("bytes_list"),
            Leaf::Other(_) => None,
        }
    }

    fn shape_text(&self) -> String {
        match &self.leaf {
            Leaf::Tensor { dims, .. } => format!("{dims:?}"),
            _ => "[]".into(),
        }
    }

    fn is_numeric(&self) -> bool {
        self.list_kind().is_some_and(|k| k != "bytes_list")
    }
}

fn dims_of(shape: Option<&Value>) -> Result<Vec<i64>, String> {
    let Some(d) = shape.and_then(|s| s.get("dimensions")) else {
        return Ok(Vec::new());
    };
    d.as_array()
        .ok_or("shape.dimensions is not a list")?
        .iter()
        .map(|x| match x {
            Value::String(s) => s.parse::<i64>().map_err(|_| format!("bad dimension {s:?}")),
            Value::Number(n) => n.as_i64().ok_or_else(|| format!("bad dimension {n}")),
            other => Err(format!("bad dimension {other}")),
        })
        .collect()
}

/// Flatten a TFDS FeaturesDict (proto-json) into leaf features.
fn walk_features(
    node: &Value,
    prefix: &str,
    per_step: bool,
    out: &mut Vec<FeatureSpec>,
) -> Result<(), String> {
    let join = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}/{k}")
        }
    };
    let description = node
        .get("description")
        .and_then(|d| d.as_str())
        .map(String::from);
    if let Some(fd) = node.get("featuresDict") {
        let fs = fd
            .get("features")
            .and_then(|f| f.as_object())
            .ok_or_else(|| format!("{prefix:?}: featuresDict.features is not an object"))?;
        for (k, v) in fs {
            walk_features(v, &join(k), per_step, out)?;
        }
        return Ok(());
    }
    let leaf = if let Some(seq) = node.get("sequence") {
        if prefix == "steps" && !per_step {
            let inner = seq
                .get("feature")
                .ok_or_else(|| "steps: sequence.feature is missing".to_string())?;
            return walk_features(inner, prefix, true, out);
        }
        Leaf::Other("nested sequence".into())
    } else if let Some(t) = node.get("tensor") {
        let dtype = t
            .get("dtype")
            .and_then(|d| d.as_str())
            .unwrap_or("float32")
            .to_string();
        let encoding = t.get("encoding").and_then(|e| e.as_str()).unwrap_or("none");
        if encoding == "none" {
            let dims = dims_of(t.get("shape")).map_err(|r| format!("{prefix:?}: {r}"))?;
            Leaf::Tensor { dtype, dims }
        } else {
            Leaf::EncodedTensor
        }
    } else if node.get("image").is_some() {
        Leaf::Image
    } else if node.get("text").is_some() {
        Leaf::Text
    } else if node.get("classLabel").is_some() {
        Leaf::Tensor {
            dtype: "int64".into(),
            dims: Vec::new(),
        }
    } else {
        Leaf::Other(
            node.get("pythonClassName")
                .and_then(|c| c.as_str())
                .unwrap_or("unknown feature")
                .to_string(),
        )
    };
    out.push(FeatureSpec {
        key: prefix.to_string(),
        per_step,
        leaf,
        description,
    });
    Ok(())
}

/// `<prefix>.tfrecord-XXXXX-of-YYYYY` -> (prefix, X, Y).
fn shard_name(name: &str) -> Option<(&str, usize, usize)> {
    let (prefix, rest) = name.split_once(".tfrecord-")?;
    let (x, y) = rest.split_once("-of-")?;
    Some((prefix, x.parse().ok()?, y.parse().ok()?))
}

/// A reader that hashes everything read through it.
struct Hashing<R> {
    inner: R,
    hasher: xxhash_rust::xxh3::Xxh3,
    bytes: u64,
}

impl<R: Read> Read for Hashing<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }
}

#[derive(Debug, Clone)]
struct RecordInfo {
    file: usize,
    local: u64,
}

#[derive(Debug, Clone)]
enum Instruction {
    Fixed(String),
    Feature { key: String, per_step: bool },
}

struct TfFile {
    rel: String,
    /// Records expected from dataset_info.json, when it describes the file.
    expected: Option<u64>,
}

/// Result of walking one file at open.
struct Scan {
    /// Per located record: its step count, or why it could not be counted
    /// (the read will report the precise reason).
    frames: Vec<Result<u64, String>>,
    /// Where the framing broke: (record index, reason).
    broken: Option<(u64, String)>,
}

/// What `dataset_info.json` says: the dataset's name and version and the
/// number of records of each split's shards.
struct DatasetInfo {
    path: PathBuf,
    dataset: String,
    version: String,
    shard_lengths: BTreeMap<String, Vec<u64>>,
}

impl DatasetInfo {
    fn read(root: &Path) -> Result<DatasetInfo, IngestError> {
        let path = root.join("dataset_info.json");
        if !path.is_file() {
            return Err(not_a_version_folder(root, &path));
        }
        let info = read_json(&path)?;
        if let Some(fmt) = info.get("fileFormat").and_then(|f| f.as_str()) {
            if fmt != "tfrecord" {
                return Err(IngestError::meta(
                    &path,
                    format!("fileFormat {fmt:?} is not supported (only tfrecord is)"),
                ));
            }
        }
        let text = |k: &str| {
            info.get(k)
                .and_then(|v| v.as_str())
                .unwrap_or("")
                .to_string()
        };
        Ok(DatasetInfo {
            dataset: text("name"),
            version: text("version"),
            shard_lengths: shard_lengths(&info, &path)?,
            path,
        })
    }
}

/// The error for a `sources.path` without `dataset_info.json`, naming the
/// version folders below it when there are any.
fn not_a_version_folder(root: &Path, info_path: &Path) -> IngestError {
    let mut versions: Vec<String> = std::fs::read_dir(root)
        .map(|d| {
            d.filter_map(|e| e.ok())
                .filter(|e| e.path().join("dataset_info.json").is_file())
                .map(|e| e.file_name().to_string_lossy().to_string())
                .collect()
        })
        .unwrap_or_default();
    versions.sort();
    let hint = if versions.is_empty() {
        String::new()
    } else {
        format!(
            "; point sources.path at a version folder: {}",
            versions.join(", ")
        )
    };
    IngestError::meta(
        info_path,
        format!("not found (sources.path must be a TFDS version folder){hint}"),
    )
}

/// `splits[].shardLengths` by split name (TFDS writes them as strings).
fn shard_lengths(info: &Value, path: &Path) -> Result<BTreeMap<String, Vec<u64>>, IngestError> {
    let mut out = BTreeMap::new();
    for s in info
        .get("splits")
        .and_then(|s| s.as_array())
        .into_iter()
        .flatten()
    {
        let (Some(name), Some(lens)) = (
            s.get("name").and_then(|n| n.as_str()),
            s.get("shardLengths").and_then(|l| l.as_array()),
        ) else {
            continue;
        };
        let lens: Option<Vec<u64>> = lens
            .iter()
            .map(|l| match l {
                Value::String(s) => s.parse().ok(),
                v => v.as_u64(),
            })
            .collect();
        let lens = lens.ok_or_else(|| {
            IngestError::meta(
                path,
                format!("splits[{name:?}].shardLengths is not a list of integers"),
            )
        })?;
        out.insert(name.to_string(), lens);
    }
    Ok(out)
}

/// The configured columns resolved against `features.json`, with their
/// per-step widths checked against the slot maps.
struct Features {
    action: FeatureSpec,
    action_dim: usize,
    state: Option<FeatureSpec>,
    state_dim: usize,
    instruction: Instruction,
    cameras: Vec<String>,
    /// Features whose counts are validated on read.
    checked: Vec<FeatureSpec>,
}

impl Features {
    fn resolve(cfg: &SourceConfig, feat_path: &Path) -> Result<Features, IngestError> {
        let f = Features::read(cfg, feat_path)?;
        f.check_widths(cfg, feat_path)?;
        Ok(f)
    }

    /// The configured columns found in `features.json`, widths not yet
    /// checked against the slot maps.
    fn read(cfg: &SourceConfig, feat_path: &Path) -> Result<Features, IngestError> {
        let features = read_json(feat_path)?;
        let mut specs = Vec::new();
        walk_features(&features, "", false, &mut specs)
            .map_err(|r| IngestError::meta(feat_path, r))?;
        let find = |name: &str| find_feature(&specs, name);
        let field = |f: &str| format!("sources.{}.columns.{f}", cfg.name);
        let action = find(&cfg.columns.action).ok_or_else(|| {
            IngestError::meta(
                feat_path,
                format!(
                    "no feature {:?} or \"steps/{}\" ({})",
                    cfg.columns.action,
                    cfg.columns.action.replace('.', "/"),
                    field("action")
                ),
            )
        })?;
        let action_dim = numeric_step(&action, &field("action"), feat_path)?;
        let state = if cfg.columns.state.is_empty() {
            None
        } else {
            let s = find(&cfg.columns.state);
            if s.is_none() {
                tracing::warn!(
                    "{}: no feature {:?}: the source has no state",
                    feat_path.display(),
                    cfg.columns.state
                );
            }
            s
        };
        let state_dim = match &state {
            Some(s) => numeric_step(s, &field("state"), feat_path)?,
            None => 0,
        };
        let instruction = instruction(cfg, &specs, feat_path)?;
        Ok(Features {
            action,
            action_dim,
            state,
            state_dim,
            instruction,
            cameras: specs
                .iter()
                .filter(|s| s.per_step && s.leaf == Leaf::Image)
                .map(|s| s.key.clone())
                .collect(),
            checked: specs
                .iter()
                .filter(|s| s.count().is_some())
                .cloned()
                .collect(),
        })
    }

    fn check_widths(&self, cfg: &SourceConfig, feat_path: &Path) -> Result<(), IngestError> {
        super::check_slot_width(
            cfg,
            "action",
            &cfg.slots.action,
            &super::DataWidth {
                dim: self.action_dim,
                what: self.action.key.clone(),
                place: format!(" ({})", feat_path.display()),
                names: &[],
            },
        )?;
        if let Some(s) = self.state.as_ref().filter(|_| self.state_dim > 0) {
            super::check_slot_width(
                cfg,
                "state",
                cfg.slots.state.as_ref().unwrap_or(&cfg.slots.action),
                &super::DataWidth {
                    dim: self.state_dim,
                    what: s.key.clone(),
                    place: String::new(),
                    names: &[],
                },
            )?;
        }
        Ok(())
    }
}

/// The per-step widths of the action and state features `cfg` names
/// (0 without a state), from `features.json` alone.
pub(crate) fn step_widths(cfg: &SourceConfig) -> Result<(usize, usize), IngestError> {
    let f = Features::read(cfg, &cfg.path.join("features.json"))?;
    Ok((f.action_dim, f.state_dim))
}

/// A column name as written, else as a step feature with `.` read as `/`.
fn find_feature(specs: &[FeatureSpec], name: &str) -> Option<FeatureSpec> {
    let alt = format!("steps/{}", name.replace('.', "/"));
    specs
        .iter()
        .find(|s| s.key == name)
        .or_else(|| specs.iter().find(|s| s.key == alt))
        .cloned()
}

/// The per-step width of a numeric step feature (an error otherwise).
fn numeric_step(spec: &FeatureSpec, what: &str, feat_path: &Path) -> Result<usize, IngestError> {
    if !spec.per_step || !spec.is_numeric() {
        return Err(IngestError::meta(
            feat_path,
            format!(
                "{} ({what}) is not a numeric per-step tensor (found {:?})",
                spec.key, spec.leaf
            ),
        ));
    }
    spec.count()
        .filter(|&c| c > 0)
        .map(|c| c as usize)
        .ok_or_else(|| {
            IngestError::meta(
                feat_path,
                format!(
                    "{} ({what}) has shape {}: a fixed, non-empty per-step shape is needed",
                    spec.key,
                    spec.shape_text()
                ),
            )
        })
}

/// Where the instruction comes from: the config's fixed text, or a text
/// feature per step or per episode.
fn instruction(
    cfg: &SourceConfig,
    specs: &[FeatureSpec],
    feat_path: &Path,
) -> Result<Instruction, IngestError> {
    if let Some(text) = &cfg.instruction {
        return Ok(Instruction::Fixed(text.clone()));
    }
    let name = cfg
        .columns
        .instruction
        .as_deref()
        .unwrap_or(DEFAULT_INSTRUCTION);
    let spec = find_feature(specs, name).ok_or_else(|| {
        IngestError::meta(
            feat_path,
            format!(
                "no instruction feature {name:?} (sources.{}.columns.instruction); set it, or set \
                 sources.{}.instruction to a fixed text",
                cfg.name, cfg.name
            ),
        )
    })?;
    if spec.list_kind() != Some("bytes_list") || spec.count() != Some(1) {
        return Err(IngestError::meta(
            feat_path,
            format!(
                "instruction feature {} is not one text per step or per episode",
                spec.key
            ),
        ));
    }
    Ok(Instruction::Feature {
        key: spec.key.clone(),
        per_step: spec.per_step,
    })
}

/// The split's data files in name order, each with the record count
/// `dataset_info.json` gives it (a missing shard is a warning).
fn split_files(cfg: &SourceConfig, info: &DatasetInfo) -> Result<Vec<TfFile>, IngestError> {
    let root = &cfg.path;
    let names = tfrecord_names(cfg, &info.dataset)?;
    let mut files = Vec::new();
    let mut per_split: BTreeMap<String, usize> = BTreeMap::new();
    for name in names {
        let expected = shard_name(&name).and_then(|(prefix, x, y)| {
            let split = prefix
                .strip_prefix(&format!("{}-", info.dataset))
                .unwrap_or(prefix)
                .to_string();
            let lens = info.shard_lengths.get(&split)?;
            *per_split.entry(split).or_default() += 1;
            (lens.len() == y && x < y).then(|| lens[x])
        });
        files.push(TfFile {
            rel: name,
            expected,
        });
    }
    for (split, n) in &per_split {
        let want = info.shard_lengths.get(split).map_or(0, |l| l.len());
        if *n < want {
            tracing::warn!(
                "{}: split {split:?} has {want} shards in dataset_info.json but {n} files are present",
                root.display()
            );
        }
    }
    Ok(files)
}

/// The `*.tfrecord-*` file names of the configured split (all splits when
/// none is set), sorted.
fn tfrecord_names(cfg: &SourceConfig, dataset: &str) -> Result<Vec<String>, IngestError> {
    let root = &cfg.path;
    let split_prefix = cfg.split.as_ref().map(|s| {
        if dataset.is_empty() {
            format!("-{s}")
        } else {
            format!("{dataset}-{s}")
        }
    });
    let mut names: Vec<String> = Vec::new();
    for e in std::fs::read_dir(root).map_err(|e| IngestError::io(root, e))? {
        let e = e.map_err(|e| IngestError::io(root, e))?;
        let name = e.file_name().to_string_lossy().to_string();
        if !name.contains(".tfrecord") || !e.path().is_file() {
            continue;
        }
        if let Some(p) = &split_prefix {
            let prefix = name.split(".tfrecord").next().unwrap_or("");
            let ok = if dataset.is_empty() {
                prefix.ends_with(p.as_str())
            } else {
                prefix == p
            };
            if !ok {
                continue;
            }
        }
        names.push(name);
    }
    names.sort();
    if names.is_empty() {
        return Err(IngestError::meta(
            root,
            match &cfg.split {
                Some(s) => format!("no *.tfrecord-* files of split {s:?}"),
                None => "no *.tfrecord-* files".to_string(),
            },
        ));
    }
    Ok(names)
}

/// Walks every file once for its record count and steps per record; the
/// episode index is the global record index across the files.
fn index_records(
    root: &Path,
    files: &[TfFile],
    features: &Features,
) -> Result<(BTreeMap<i64, RecordInfo>, Vec<EpisodeRef>), IngestError> {
    let mut records = BTreeMap::new();
    let mut all: Vec<EpisodeRef> = Vec::new();
    let mut next_index = 0i64;
    for (fi, f) in files.iter().enumerate() {
        let path = root.join(&f.rel);
        let scan = scan_file(&path, &features.action.key, features.action_dim)?;
        let total = record_total(&path, &scan, f.expected)?;
        for local in 0..total {
            let frames = match scan.frames.get(local as usize) {
                Some(Ok(t)) => *t,
                _ => 0,
            };
            records.insert(next_index, RecordInfo { file: fi, local });
            all.push(EpisodeRef {
                index: next_index,
                frames,
                file: f.rel.clone(),
            });
            next_index += 1;
        }
    }
    Ok((records, all))
}

/// How many records a file holds, from its walk and `dataset_info.json`
/// (see "Planning and damage" above): more than listed is an error, a
/// broken framing keeps the listed count so later records still fail by name.
fn record_total(path: &Path, scan: &Scan, expected: Option<u64>) -> Result<u64, IngestError> {
    let located = scan.frames.len() as u64;
    Ok(match (&scan.broken, expected) {
        (_, Some(e)) if located > e => {
            return Err(IngestError::meta(
                path,
                format!(
                    "the file has at least {located} records but dataset_info.json lists \
                     {e} for it"
                ),
            ))
        }
        (None, Some(e)) => {
            if located < e {
                tracing::warn!(
                    "{}: the file ends after {located} of {e} records",
                    path.display()
                );
            }
            e
        }
        (None, None) => located,
        (Some((_, why)), Some(e)) if located == e => {
            tracing::warn!(
                "{}: bytes after the {e} records dataset_info.json lists are ignored: {why}",
                path.display()
            );
            e
        }
        (Some((at, why)), Some(e)) => {
            tracing::warn!(
                "{}: record {at}: {why}; records {at}-{} cannot be located",
                path.display(),
                e - 1
            );
            e
        }
        (Some((at, why)), None) => {
            tracing::warn!(
                "{}: record {at}: {why}; dataset_info.json does not say how many records \
                 follow, so the episode indices of later files may shift once it is repaired",
                path.display()
            );
            located + 1
        }
    })
}

pub struct Rlds {
    cfg: SourceConfig,
    version: String,
    dataset: String,
    fps: f64,
    action: FeatureSpec,
    action_dim: usize,
    state: Option<FeatureSpec>,
    state_dim: usize,
    instruction: Instruction,
    cameras: Vec<String>,
    /// Features whose counts are validated on read.
    checked: Vec<FeatureSpec>,
    files: Vec<TfFile>,
    records: BTreeMap<i64, RecordInfo>,
    refs: Vec<EpisodeRef>,
    meta_files: Vec<PathBuf>,
}

impl Rlds {
    pub fn open(cfg: &SourceConfig) -> Result<Self, IngestError> {
        let root = &cfg.path;
        let info = DatasetInfo::read(root)?;
        let feat_path = root.join("features.json");
        let features = Features::resolve(cfg, &feat_path)?;
        let fps = cfg.fps.ok_or_else(|| {
            IngestError::config(
                format!("sources.{}.fps", cfg.name),
                "RLDS datasets do not record their control rate: set fps (BridgeData V2: 5)",
            )
        })?;
        let files = split_files(cfg, &info)?;
        let (records, all) = index_records(root, &files, &features)?;
        let by_index: BTreeMap<i64, EpisodeRef> = all.into_iter().map(|r| (r.index, r)).collect();
        let refs: Vec<EpisodeRef> = super::select_episodes(cfg, &by_index, root)?
            .into_iter()
            .map(|(_, r)| r)
            .collect();
        let Features {
            action,
            action_dim,
            state,
            state_dim,
            instruction,
            cameras,
            checked,
        } = features;
        Ok(Rlds {
            cfg: cfg.clone(),
            version: info.version,
            dataset: info.dataset,
            fps,
            action,
            action_dim,
            state,
            state_dim,
            instruction,
            cameras,
            checked,
            files,
            records,
            refs,
            meta_files: vec![info.path, feat_path],
        })
    }

    /// Read the wanted records of one file (sorted by record index), hashing
    /// the whole file on the way.
    fn read_file(
        &self,
        fi: usize,
        wanted: &[(u64, &EpisodeRef)],
        inputs: &mut Vec<InputFile>,
        sink: &mut dyn FnMut(Episode) -> Result<(), IngestError>,
    ) -> Result<(), IngestError> {
        let rel = &self.files[fi].rel;
        let path = self.cfg.path.join(rel);
        let file = File::open(&path).map_err(|e| IngestError::io(&path, e))?;
        let file_len = file
            .metadata()
            .map_err(|e| IngestError::io(&path, e))?
            .len();
        let mut reader = RecordReader::new(
            Hashing {
                inner: BufReader::with_capacity(256 << 10, file),
                hasher: xxhash_rust::xxh3::Xxh3::new(),
                bytes: 0,
            },
            file_len,
        );
        let rec_err = |record: u64, episode: i64, reason: String| IngestError::Record {
            path: path.clone(),
            record,
            episode: Some(episode),
            reason,
        };
        // The framing broke at record `at`: the wanted record cannot be found.
        let lost = |want: u64, ep: i64, at: u64, e: RecordError| match e {
            RecordError::Io(e) => IngestError::io(&path, e),
            e if want == at => rec_err(want, ep, e.to_string()),
            e => rec_err(
                want,
                ep,
                format!("cannot be located: the framing of the file is broken at record {at}: {e}"),
            ),
        };
        let mut local = 0u64;
        for &(want, r) in wanted {
            // Pass over the records before the wanted one.
            loop {
                let len = match reader.next_header() {
                    Ok(Some(len)) => len,
                    Ok(None) => {
                        return Err(rec_err(
                            want,
                            r.index,
                            format!(
                                "cannot be located: the file ends after {local} records \
                                 (truncated file?)"
                            ),
                        ))
                    }
                    Err(e) => return Err(lost(want, r.index, local, e)),
                };
                if local < want {
                    reader
                        .skip_data_by_reading(len)
                        .map_err(|e| lost(want, r.index, local, e))?;
                    local += 1;
                    continue;
                }
                let data = reader.read_data(len).map_err(|e| match e {
                    RecordError::Io(e) => IngestError::io(&path, e),
                    e => rec_err(want, r.index, e.to_string()),
                })?;
                local += 1;
                let episode = self.decode(&path, rel, want, r, &data)?;
                drop(data);
                sink(episode)?;
                break;
            }
        }
        // Hash the rest of the file.
        std::io::copy(reader.inner_mut(), &mut std::io::sink())
            .map_err(|e| IngestError::io(&path, e))?;
        let h = reader.into_inner();
        inputs.push(InputFile {
            path: format!("{}/{rel}", self.cfg.name),
            bytes: h.bytes,
            xxh3: format!("{:016x}", h.hasher.digest()),
        });
        Ok(())
    }

    /// Decode and validate one record's Example into an episode.
    fn decode(
        &self,
        path: &Path,
        rel: &str,
        local: u64,
        r: &EpisodeRef,
        data: &[u8],
    ) -> Result<Episode, IngestError> {
        let err = |reason: String| IngestError::Record {
            path: path.to_path_buf(),
            record: local,
            episode: Some(r.index),
            reason,
        };
        let ex =
            parse_example(data).map_err(|e| err(format!("malformed tf.train.Example: {e}")))?;
        let get = |key: &str| {
            ex.features
                .get(key)
                .ok_or_else(|| err(format!("feature {key} is missing from the record")))
        };
        let action_values = get(&self.action.key)?;
        let n = action_values.len();
        let dim = self.action_dim;
        if n == 0 || n % dim != 0 {
            return Err(err(format!(
                "feature {} has {n} values: not a positive multiple of its per-step size {dim}",
                self.action.key
            )));
        }
        let t = n / dim;
        for spec in &self.checked {
            let Some(v) = ex.features.get(spec.key.as_str()) else {
                continue;
            };
            let per = spec.count().expect("checked features have a count");
            let want = if spec.per_step { t as u64 * per } else { per };
            if v.len() as u64 != want {
                return Err(err(format!(
                    "feature {} has {} values, expected {want} ({}{} per {})",
                    spec.key,
                    v.len(),
                    if spec.per_step {
                        format!("{t} steps x ")
                    } else {
                        String::new()
                    },
                    spec.shape_text(),
                    if spec.per_step { "step" } else { "episode" },
                )));
            }
            // Numbers may be stored as floats or int64s; texts and images as bytes.
            let stored_ok = v.is_empty()
                || if spec.is_numeric() {
                    matches!(v, Values::Float(_) | Values::Int64(_))
                } else {
                    matches!(v, Values::Bytes(_))
                };
            if !stored_ok {
                return Err(err(format!(
                    "feature {} is stored as {}, expected {}",
                    spec.key,
                    v.kind(),
                    spec.list_kind().expect("checked features have a kind")
                )));
            }
        }
        if t as u64 != r.frames {
            return Err(err(format!(
                "the record has {t} steps but had {} when the source was opened (file changed?)",
                r.frames
            )));
        }
        let numbers = |v: &Values, key: &str| -> Result<Vec<f32>, IngestError> {
            match v {
                Values::Float(x) => Ok(x.clone()),
                Values::Int64(x) => Ok(x.iter().map(|&i| i as f32).collect()),
                other => Err(err(format!(
                    "feature {key} is stored as {}, expected numbers",
                    other.kind()
                ))),
            }
        };
        let action = numbers(action_values, &self.action.key)?;
        let state = match &self.state {
            Some(s) => numbers(get(&s.key)?, &s.key)?,
            None => Vec::new(),
        };
        let (instructions, frame_instruction) = match &self.instruction {
            Instruction::Fixed(text) => (vec![text.clone()], vec![0u32; t]),
            Instruction::Feature { key, per_step } => {
                let Values::Bytes(texts) = get(key)? else {
                    return Err(err(format!("feature {key} is not a bytes_list")));
                };
                let mut table: Vec<String> = Vec::new();
                let mut ids = Vec::with_capacity(t);
                for step in 0..t {
                    let raw = texts
                        .get(if *per_step { step } else { 0 })
                        .ok_or_else(|| err(format!("{key} has no text for step {step}")))?;
                    let text = std::str::from_utf8(raw)
                        .map_err(|_| err(format!("{key} of step {step} is not valid UTF-8")))?;
                    let id = match table.iter().position(|x| x == text) {
                        Some(i) => i,
                        None => {
                            table.push(text.to_string());
                            table.len() - 1
                        }
                    };
                    ids.push(id as u32);
                }
                (table, ids)
            }
        };
        for cam in &self.cameras {
            get(cam)?;
        }
        let videos = self
            .cameras
            .iter()
            .map(|cam| VideoStream {
                camera: cam.clone(),
                path: format!("{rel}#{local}#{cam}"),
                time_offset: 0.0,
                fps: self.fps,
                recorded: Vec::new(),
            })
            .collect();
        let episode = Episode {
            index: r.index,
            file: path.to_path_buf(),
            timestamps: (0..t).map(|i| i as f64 / self.fps).collect(),
            action,
            action_dim: self.action_dim,
            state,
            state_dim: self.state_dim,
            instructions,
            frame_instruction,
            segments: Vec::new(),
            videos,
            counts: Default::default(),
            timing: Vec::new(),
        };
        episode.validate().map_err(|e| match e {
            IngestError::Episode { frame, reason, .. } => err(match frame {
                Some(f) => format!("step {f}: {reason}"),
                None => reason,
            }),
            other => other,
        })?;
        Ok(episode)
    }
}

/// Walk one file's framing, reading only the action feature of each record.
fn scan_file(path: &Path, action_key: &str, action_dim: usize) -> Result<Scan, IngestError> {
    let file = File::open(path).map_err(|e| IngestError::io(path, e))?;
    let len = file.metadata().map_err(|e| IngestError::io(path, e))?.len();
    let mut reader = RecordReader::new(BufReader::new(file), len);
    let mut frames = Vec::new();
    loop {
        let at = frames.len() as u64;
        let n = match reader.next_header() {
            Ok(Some(n)) => n,
            Ok(None) => {
                return Ok(Scan {
                    frames,
                    broken: None,
                })
            }
            Err(RecordError::Io(e)) => return Err(IngestError::io(path, e)),
            Err(e) => {
                return Ok(Scan {
                    frames,
                    broken: Some((at, e.to_string())),
                })
            }
        };
        let mut stream = MessageReader::new(reader.inner_mut(), n);
        let found = stream.find_feature(action_key);
        let consumed = found.is_ok().then(|| stream.pos());
        let count = match found {
            Ok(Some(bytes)) => parse_feature(&bytes).map(|v| v.len()),
            Ok(None) => Err(format!("feature {action_key} is missing from the record")),
            Err(e) => Err(format!("malformed tf.train.Example: {e}")),
        };
        frames.push(count.and_then(|c| {
            if c > 0 && c % action_dim == 0 {
                Ok((c / action_dim) as u64)
            } else {
                Err(format!(
                    "feature {action_key} has {c} values: not a positive multiple of {action_dim}"
                ))
            }
        }));
        if let Err(e) = reader.skip_data_by_seeking(n, consumed) {
            return match e {
                RecordError::Io(e) => Err(IngestError::io(path, e)),
                e => Ok(Scan {
                    frames,
                    broken: Some((at + 1, e.to_string())),
                }),
            };
        }
    }
}

impl Source for Rlds {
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
            "rlds",
            Some(&self.refs),
            serde_json::json!({
                "codebase_version": self.version,
                "layout": "tfds",
                "dataset": self.dataset,
                "split": self.cfg.split,
                "action_names": Vec::<String>::new(),
                "action_feature": self.action.key,
                "action_description": self.action.description,
                "state_feature": self.state.as_ref().map(|s| s.key.clone()),
                "cameras": self.cameras,
                "files": self.files.len(),
            }),
        )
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
        let mut located = Vec::with_capacity(episodes.len());
        for e in episodes {
            let info = self.records.get(&e.index).ok_or_else(|| {
                IngestError::meta(
                    &self.cfg.path,
                    format!("episode {} is not in this source", e.index),
                )
            })?;
            located.push((info.file, info.local, e));
        }
        // Consecutive episodes of one file form a group, in record order.
        let mut i = 0;
        while i < located.len() {
            let fi = located[i].0;
            let mut j = i;
            while j < located.len() && located[j].0 == fi {
                j += 1;
            }
            let mut group: Vec<(u64, &EpisodeRef)> =
                located[i..j].iter().map(|&(_, l, e)| (l, e)).collect();
            group.sort_by_key(|g| g.0);
            group.dedup_by_key(|g| g.0);
            self.read_file(fi, &group, inputs, sink)?;
            i = j;
        }
        Ok(())
    }
}

/// The rules of `type = "rlds"`: the control rate is not in the files.
pub(crate) fn validate_config(
    s: &SourceConfig,
    f: &dyn Fn(&str) -> String,
) -> Result<(), IngestError> {
    match s.fps {
        None => {
            return Err(config_err(
                f("fps"),
                "RLDS datasets do not record their control rate: set fps \
                 (frames per second; BridgeData V2: 5)",
            ))
        }
        Some(v) if !crate::config::fps_ok(v) => {
            return Err(config_err(
                f("fps"),
                format!("must be a positive number of frames per second, got {v}"),
            ))
        }
        Some(_) => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::example_proto::encode::{self, F};
    use crate::formats::tfrecord::frame;

    const FEATURES: &str = r#"{
      "pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
      "featuresDict": {"features": {
        "steps": {"pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
          "sequence": {"feature": {"featuresDict": {"features": {
            "action": {"tensor": {"shape": {"dimensions": ["2"]}, "dtype": "float32", "encoding": "none"}},
            "is_first": {"tensor": {"shape": {}, "dtype": "bool", "encoding": "none"}},
            "language_instruction": {"text": {}},
            "observation": {"featuresDict": {"features": {
              "state": {"tensor": {"shape": {"dimensions": ["3"]}, "dtype": "float32", "encoding": "none"}},
              "wrist": {"image": {"shape": {"dimensions": ["8", "8", "3"]}, "dtype": "uint8", "encodingFormat": "png"}}
            }}}
          }}}, "length": "-1"}},
        "episode_metadata": {"featuresDict": {"features": {
          "episode_id": {"tensor": {"shape": {}, "dtype": "int32", "encoding": "none"}}
        }}}
      }}
    }"#;

    fn config(root: &Path) -> SourceConfig {
        let text = format!(
            r#"
[[sources]]
name = "toy"
type = "rlds"
path = "{}"
embodiment = "toy"
fps = 10
slots.action = ["right_arm.0-1"]
slots.state = ["right_arm.0-2"]
"#,
            root.display()
        );
        crate::IngestConfig::from_toml(&text, Path::new("t.toml"), Path::new("/"))
            .unwrap()
            .sources
            .remove(0)
    }

    /// An episode of `t` steps; unpacked encodings when `unpacked`.
    fn record(t: usize, unpacked: bool, text: &str) -> Vec<u8> {
        let action: Vec<f32> = (0..t * 2).map(|i| i as f32).collect();
        let state: Vec<f32> = (0..t * 3).map(|i| -(i as f32)).collect();
        let first: Vec<i64> = (0..t).map(|i| (i == 0) as i64).collect();
        let texts: Vec<&[u8]> = vec![text.as_bytes(); t];
        let imgs: Vec<&[u8]> = vec![b"\x89PNG"; t];
        encode::example(&[
            (
                "steps/action",
                if unpacked {
                    F::FloatUnpacked(&action)
                } else {
                    F::FloatPacked(&action)
                },
            ),
            ("steps/observation/wrist", F::Bytes(&imgs)),
            (
                "steps/is_first",
                if unpacked {
                    F::IntUnpacked(&first)
                } else {
                    F::IntPacked(&first)
                },
            ),
            ("steps/language_instruction", F::Bytes(&texts)),
            ("steps/observation/state", F::FloatPacked(&state)),
            ("episode_metadata/episode_id", F::IntPacked(&[7])),
        ])
    }

    fn write_dataset(dir: &Path, files: &[Vec<Vec<u8>>]) {
        let n = files.len();
        let lens: Vec<String> = files.iter().map(|f| format!("\"{}\"", f.len())).collect();
        std::fs::write(
            dir.join("dataset_info.json"),
            format!(
                r#"{{"name": "toy", "version": "1.0.0", "fileFormat": "tfrecord",
                   "splits": [{{"name": "train", "shardLengths": [{}]}}]}}"#,
                lens.join(",")
            ),
        )
        .unwrap();
        std::fs::write(dir.join("features.json"), FEATURES).unwrap();
        for (i, recs) in files.iter().enumerate() {
            let bytes: Vec<u8> = recs.iter().flat_map(|r| frame(r)).collect();
            std::fs::write(
                dir.join(format!("toy-train.tfrecord-{i:05}-of-{n:05}")),
                bytes,
            )
            .unwrap();
        }
    }

    fn read_all(src: &Rlds) -> Result<Vec<Episode>, IngestError> {
        let mut out = Vec::new();
        let mut inputs = Vec::new();
        src.read(src.episodes(), &mut inputs, &mut |e| {
            out.push(e);
            Ok(())
        })?;
        assert_eq!(inputs.len(), 2);
        Ok(out)
    }

    #[test]
    fn features_json_flattens_with_shapes() {
        let v: Value = serde_json::from_str(FEATURES).unwrap();
        let mut specs = Vec::new();
        walk_features(&v, "", false, &mut specs).unwrap();
        let keys: Vec<(&str, bool, Option<u64>)> = specs
            .iter()
            .map(|s| (s.key.as_str(), s.per_step, s.count()))
            .collect();
        assert_eq!(
            keys,
            vec![
                ("episode_metadata/episode_id", false, Some(1)),
                ("steps/action", true, Some(2)),
                ("steps/is_first", true, Some(1)),
                ("steps/language_instruction", true, Some(1)),
                ("steps/observation/state", true, Some(3)),
                ("steps/observation/wrist", true, Some(1)),
            ]
        );
        assert_eq!(
            shard_name("a-train.tfrecord-00003-of-00010"),
            Some(("a-train", 3, 10))
        );
    }

    #[test]
    fn reads_packed_and_unpacked_records_across_files() {
        let t = tempfile::tempdir().unwrap();
        write_dataset(
            t.path(),
            &[
                vec![record(3, false, "pick"), record(2, true, "place")],
                vec![record(4, true, "push")],
            ],
        );
        let src = Rlds::open(&config(t.path())).unwrap();
        let frames: Vec<(i64, u64, &str)> = src
            .episodes()
            .iter()
            .map(|e| (e.index, e.frames, e.file.as_str()))
            .collect();
        assert_eq!(
            frames,
            vec![
                (0, 3, "toy-train.tfrecord-00000-of-00002"),
                (1, 2, "toy-train.tfrecord-00000-of-00002"),
                (2, 4, "toy-train.tfrecord-00001-of-00002"),
            ]
        );
        let eps = read_all(&src).unwrap();
        assert_eq!(eps.len(), 3);
        assert_eq!(eps[1].action, vec![0.0, 1.0, 2.0, 3.0]);
        assert_eq!(eps[1].state_dim, 3);
        assert_eq!(eps[1].timestamps, vec![0.0, 0.1]);
        assert_eq!(eps[2].instructions, vec!["push".to_string()]);
        assert_eq!(eps[2].videos[0].camera, "steps/observation/wrist");
        assert_eq!(
            eps[2].videos[0].path,
            "toy-train.tfrecord-00001-of-00002#0#steps/observation/wrist"
        );
        assert_eq!(
            eps[1].videos[0].path,
            "toy-train.tfrecord-00000-of-00002#1#steps/observation/wrist"
        );
    }

    #[test]
    fn wrong_counts_name_the_feature_and_record() {
        let t = tempfile::tempdir().unwrap();
        let mut bad = record(3, false, "x");
        // Append a fourth is_first value: 4 values for 3 steps.
        bad.extend(encode::example(&[(
            "steps/is_first",
            F::IntPacked(&[1, 0, 0, 0]),
        )]));
        write_dataset(
            t.path(),
            &[
                vec![record(2, false, "a"), bad],
                vec![record(1, false, "b")],
            ],
        );
        let src = Rlds::open(&config(t.path())).unwrap();
        let e = read_all(&src).unwrap_err().to_string();
        assert!(
            e.contains("toy-train.tfrecord-00000-of-00002")
                && e.contains("record 1 (episode 1)")
                && e.contains("steps/is_first has 4 values, expected 3"),
            "{e}"
        );
    }

    fn read_one(src: &Rlds, index: i64) -> Result<Episode, IngestError> {
        let r = src.episodes().iter().find(|e| e.index == index).unwrap();
        let mut got = None;
        src.read(std::slice::from_ref(r), &mut Vec::new(), &mut |e| {
            got = Some(e);
            Ok(())
        })?;
        Ok(got.expect("read yields the episode"))
    }

    #[test]
    fn lost_records_keep_later_indices_when_shard_lengths_are_known() {
        let t = tempfile::tempdir().unwrap();
        write_dataset(
            t.path(),
            &[
                vec![record(2, false, "a"), record(3, false, "b")],
                vec![record(4, false, "c")],
            ],
        );
        // File 0 loses its last record at a record boundary.
        let f0 = t.path().join("toy-train.tfrecord-00000-of-00002");
        std::fs::write(&f0, frame(&record(2, false, "a"))).unwrap();
        let src = Rlds::open(&config(t.path())).unwrap();
        let listed: Vec<(i64, u64)> = src.episodes().iter().map(|e| (e.index, e.frames)).collect();
        assert_eq!(listed, vec![(0, 2), (1, 0), (2, 4)]);
        assert_eq!(
            read_one(&src, 2).unwrap().instructions,
            vec!["c".to_string()]
        );
        let e = read_one(&src, 1).unwrap_err().to_string();
        assert!(
            e.contains("record 1 (episode 1)") && e.contains("the file ends after 1 records"),
            "{e}"
        );
    }

    #[test]
    fn without_shard_lengths_only_the_damaged_record_is_listed() {
        let t = tempfile::tempdir().unwrap();
        write_dataset(
            t.path(),
            &[
                vec![
                    record(2, false, "a"),
                    record(3, false, "b"),
                    record(1, false, "x"),
                ],
                vec![record(4, false, "c")],
            ],
        );
        std::fs::write(
            t.path().join("dataset_info.json"),
            r#"{"name": "toy", "version": "1.0.0"}"#,
        )
        .unwrap();
        // Damage the length field of record 1 of file 0.
        let f0 = t.path().join("toy-train.tfrecord-00000-of-00002");
        let mut b = std::fs::read(&f0).unwrap();
        let at = frame(&record(2, false, "a")).len();
        b[at] ^= 0x01;
        std::fs::write(&f0, b).unwrap();
        let src = Rlds::open(&config(t.path())).unwrap();
        let listed: Vec<(i64, u64)> = src.episodes().iter().map(|e| (e.index, e.frames)).collect();
        assert_eq!(listed, vec![(0, 2), (1, 0), (2, 4)]);
        assert_eq!(read_one(&src, 0).unwrap().frames(), 2);
        let e = read_one(&src, 1).unwrap_err().to_string();
        assert!(
            e.contains("record 1 (episode 1)") && e.contains("length CRC mismatch"),
            "{e}"
        );
        assert_eq!(read_one(&src, 2).unwrap().frames(), 4);
    }
}
