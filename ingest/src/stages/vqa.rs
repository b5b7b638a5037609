//! VQA ingest: conversation files (LLaVA / Qwen-VL, ShareGPT, ERIQ) into
//! `vqa` shard datasets.
//!
//! One work unit per input file. Every record is checked before it is
//! written: `<image>` tags in the user turns match the images, every image
//! exists under `data_root` without leaving it, answers carry no `<image>`,
//! and the turns alternate user/assistant. A bad record either fails its
//! unit (`on_bad_record = "fail"`) or is skipped and reported with file,
//! record index and reason (`"skip"`, the default); skipped records are
//! counted in the manifest, never dropped silently.

use std::collections::{BTreeMap, HashMap};
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use jobs::{
    ErrorRecord, Executor, Job, JobError, JobReport, RunOptions, UnitContext, UnitFailure,
    UnitOutput, UnitRecord, UnitSpec,
};
use records::vqa::{vqa_schema, ImageRow, VqaBatchBuilder, VqaRow};
use records::JOBS_DIR;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use shards::{InputFile, Manifest, RecordKind, ShardLimits, WrittenShard};

use crate::IngestError;

/// At most this many bad-record reasons are listed (per unit and in the
/// manifest); the count is always complete.
pub const MAX_BAD_RECORDS: usize = 100;
const IMAGE_TAG: &str = "<image>";

// ---------------------------------------------------------------- config

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VqaFormat {
    /// LLaVA / Qwen-VL: `{"image": path | [paths], "conversations":
    /// [{"from": "human" | "gpt", "value": ...}]}`.
    Llava,
    /// ShareGPT: `{"images": [paths], "messages": [{"role", "content"}]}`.
    Sharegpt,
    /// ERIQ multiple choice: LLaVA form plus `id` = `CATEGORY:INDEX` and
    /// `gt_answer`.
    Eriq,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VqaCategory {
    General,
    Embodied,
}

impl VqaCategory {
    pub fn as_str(&self) -> &'static str {
        match self {
            VqaCategory::General => "general",
            VqaCategory::Embodied => "embodied",
        }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OnBadRecord {
    /// The first bad record fails the file's unit.
    Fail,
    /// Bad records are skipped, counted and reported.
    #[default]
    Skip,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VqaFileConfig {
    /// JSON array or JSONL file.
    pub path: PathBuf,
    pub format: VqaFormat,
    /// Source tag written into every record (letters, digits, `_.-`).
    pub source: String,
    pub category: VqaCategory,
    #[serde(default)]
    pub on_bad_record: OnBadRecord,
    /// Store the image bytes in the shards (default: reference only).
    #[serde(default)]
    pub embed_images: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VqaConfig {
    /// Output dataset directory (the CLI's `--out` overrides it).
    #[serde(default)]
    pub out: Option<PathBuf>,
    /// Image paths in the records are relative to this directory and must
    /// stay inside it.
    pub data_root: PathBuf,
    pub files: Vec<VqaFileConfig>,
    #[serde(default)]
    pub shards: ShardLimits,
}

impl VqaConfig {
    /// Parse TOML and validate. Relative paths are resolved against `base`
    /// (the config file's folder).
    pub fn from_toml(text: &str, origin: &Path, base: &Path) -> Result<Self, IngestError> {
        let mut cfg: VqaConfig = toml::from_str(text).map_err(|e| IngestError::Config {
            field: origin.display().to_string(),
            reason: e.to_string(),
        })?;
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        if let Some(o) = cfg.out.as_mut() {
            fix(o);
        }
        fix(&mut cfg.data_root);
        for f in &mut cfg.files {
            fix(&mut f.path);
        }
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Self, IngestError> {
        let text = std::fs::read_to_string(path).map_err(|e| IngestError::io(path, e))?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml(&text, path, base)
    }

    pub fn validate(&self) -> Result<(), IngestError> {
        fn err(field: impl Into<String>, reason: impl Into<String>) -> IngestError {
            IngestError::config(field, reason)
        }
        if !self.data_root.is_dir() {
            return Err(err(
                "data_root",
                format!("{} is not a directory", self.data_root.display()),
            ));
        }
        if self.files.is_empty() {
            return Err(err("files", "at least one [[files]] entry is required"));
        }
        let mut seen = std::collections::BTreeSet::new();
        for (i, f) in self.files.iter().enumerate() {
            let field = |n: &str| format!("files[{i}].{n}");
            if !crate::config::valid_id(&f.source) {
                return Err(err(
                    field("source"),
                    format!(
                        "{:?} must be 1-128 letters, digits, '_', '-' or '.'",
                        f.source
                    ),
                ));
            }
            if !f.path.is_file() {
                return Err(err(
                    field("path"),
                    format!("{} is not a file", f.path.display()),
                ));
            }
            if !seen.insert(f.path.clone()) {
                return Err(err(
                    field("path"),
                    format!("{} is listed twice", f.path.display()),
                ));
            }
        }
        self.shards
            .validate()
            .map_err(|r| err("shards", r.to_string()))?;
        Ok(())
    }
}

// ---------------------------------------------------------------- records

struct Turn {
    role: &'static str,
    text: String,
}

#[derive(Clone)]
struct ImageRef {
    path: String,
    bytes: u64,
    xxh3: String,
    data: Option<Arc<Vec<u8>>>,
}

struct VqaRecord {
    index: usize,
    id: String,
    conversation: Vec<Turn>,
    images: Vec<ImageRef>,
    answer: Option<String>,
}

/// The records of a JSON array or JSONL file: a record that does not parse
/// (JSONL) is a bad record; a JSON array that does not parse fails the file.
fn split_records(bytes: &[u8]) -> Result<Vec<Result<Value, String>>, String> {
    let text = std::str::from_utf8(bytes).map_err(|e| format!("not UTF-8: {e}"))?;
    let trimmed = text.trim_start_matches('\u{feff}').trim_start();
    if trimmed.starts_with('[') {
        let v: Vec<Value> =
            serde_json::from_str(trimmed).map_err(|e| format!("not a JSON array: {e}"))?;
        return Ok(v.into_iter().map(Ok).collect());
    }
    Ok(trimmed
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).map_err(|e| format!("not JSON: {e}")))
        .collect())
}

fn string_list(v: Option<&Value>, key: &str) -> Result<Vec<String>, String> {
    match v {
        None | Some(Value::Null) => Ok(Vec::new()),
        Some(Value::String(s)) => Ok(vec![s.clone()]),
        Some(Value::Array(a)) => a
            .iter()
            .enumerate()
            .map(|(i, x)| {
                x.as_str()
                    .map(str::to_string)
                    .ok_or_else(|| format!("{key}[{i}] is not a string"))
            })
            .collect(),
        Some(_) => Err(format!("{key} must be a string or a list of strings")),
    }
}

fn normalize_role(r: &str) -> Option<&'static str> {
    match r {
        "human" | "user" => Some("user"),
        "gpt" | "assistant" => Some("assistant"),
        _ => None,
    }
}

struct Parsed {
    id: Option<String>,
    turns: Vec<Turn>,
    images: Vec<String>,
    answer: Option<String>,
}

fn parse_record(v: &Value, format: VqaFormat) -> Result<Parsed, String> {
    let obj = v.as_object().ok_or("record is not a JSON object")?;
    if obj.get("video").is_some_and(|x| !x.is_null()) || obj.get("videos").is_some() {
        return Err("video inputs are not supported (the vqa schema has no video column)".into());
    }
    let (turns_key, role_key, text_key) = match format {
        VqaFormat::Llava | VqaFormat::Eriq => ("conversations", "from", "value"),
        VqaFormat::Sharegpt => ("messages", "role", "content"),
    };
    let images = match format {
        VqaFormat::Sharegpt if obj.contains_key("images") => {
            string_list(obj.get("images"), "images")?
        }
        _ => string_list(obj.get("image"), "image")?,
    };
    let raw = obj
        .get(turns_key)
        .ok_or_else(|| format!("no {turns_key:?} list"))?
        .as_array()
        .ok_or_else(|| format!("{turns_key} is not a list"))?;
    let mut turns = Vec::with_capacity(raw.len());
    for (i, t) in raw.iter().enumerate() {
        let role = t
            .get(role_key)
            .and_then(Value::as_str)
            .ok_or_else(|| format!("turn {i}: no string {role_key:?}"))?;
        let role = normalize_role(role).ok_or_else(|| {
            format!("turn {i}: unknown role {role:?} (want human/user or gpt/assistant)")
        })?;
        let text = t
            .get(text_key)
            .and_then(Value::as_str)
            .ok_or_else(|| format!("turn {i}: no string {text_key:?}"))?;
        turns.push(Turn {
            role,
            text: text.to_string(),
        });
    }
    let id = match obj.get("id") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) => Some(s.clone()),
        Some(Value::Number(n)) => Some(n.to_string()),
        Some(_) => return Err("id must be a string or a number".into()),
    };
    let mut answer = None;
    if format == VqaFormat::Eriq {
        let id = id.as_deref().ok_or("ERIQ record has no id")?;
        let ok = id.split_once(':').is_some_and(|(c, n)| {
            !c.is_empty() && !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit())
        });
        if !ok {
            return Err(format!("ERIQ id {id:?} is not CATEGORY:INDEX"));
        }
        answer = Some(
            obj.get("gt_answer")
                .and_then(Value::as_str)
                .ok_or("ERIQ record has no string gt_answer")?
                .to_string(),
        );
    }
    Ok(Parsed {
        id,
        turns,
        images,
        answer,
    })
}

fn check_conversation(turns: &[Turn], n_images: usize) -> Result<(), String> {
    if turns.is_empty() {
        return Err("empty conversation".into());
    }
    let mut tags = 0usize;
    for (i, t) in turns.iter().enumerate() {
        let want = if i % 2 == 0 { "user" } else { "assistant" };
        if t.role != want {
            return Err(format!(
                "turn {i}: expected a {want} turn, found {} (turns must alternate, starting with the user)",
                t.role
            ));
        }
        let n = t.text.matches(IMAGE_TAG).count();
        if t.role == "assistant" && n > 0 {
            return Err(format!("turn {i}: the answer contains {IMAGE_TAG}"));
        }
        tags += n;
    }
    if !turns.len().is_multiple_of(2) {
        return Err("the conversation ends with a user turn (no answer)".into());
    }
    if tags != n_images {
        return Err(format!(
            "{tags} {IMAGE_TAG} tags in the user turns but {n_images} images"
        ));
    }
    Ok(())
}

/// `rel` under `root` (canonical), refusing absolute paths and paths that
/// leave the root, lexically or through links.
fn resolve_image(root: &Path, rel: &str) -> Result<PathBuf, String> {
    if rel.is_empty() {
        return Err("empty image path".into());
    }
    let p = Path::new(rel);
    if p.is_absolute() || rel.starts_with('/') || rel.starts_with('\\') {
        return Err(format!("image path {rel:?} is absolute"));
    }
    let mut depth = 0i64;
    for c in p.components() {
        match c {
            Component::Normal(_) => depth += 1,
            Component::CurDir => {}
            Component::ParentDir => {
                depth -= 1;
                if depth < 0 {
                    return Err(format!("image path {rel:?} escapes data_root"));
                }
            }
            Component::RootDir | Component::Prefix(_) => {
                return Err(format!("image path {rel:?} is absolute"))
            }
        }
    }
    let full = root.join(p);
    let canon = match full.canonicalize() {
        Ok(c) => c,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(format!("image {rel:?} not found under data_root"))
        }
        Err(e) => return Err(format!("image {rel:?}: {e}")),
    };
    if !canon.starts_with(root) {
        return Err(format!(
            "image path {rel:?} escapes data_root (through a link)"
        ));
    }
    if !canon.is_file() {
        return Err(format!("image {rel:?} is not a file"));
    }
    Ok(canon)
}

/// Image facts per resolved path, so an image shared by many records of a
/// file is read once.
struct ImageCache {
    root: PathBuf,
    embed: bool,
    seen: HashMap<PathBuf, ImageRef>,
}

impl ImageCache {
    fn get(&mut self, rel: &str) -> Result<ImageRef, String> {
        let path = resolve_image(&self.root, rel)?;
        if let Some(r) = self.seen.get(&path) {
            let mut r = r.clone();
            r.path = rel.to_string();
            return Ok(r);
        }
        let bytes = std::fs::read(&path).map_err(|e| format!("image {rel:?}: {e}"))?;
        let r = ImageRef {
            path: rel.to_string(),
            bytes: bytes.len() as u64,
            xxh3: shards::xxh3_hex(&bytes),
            data: self.embed.then(|| Arc::new(bytes)),
        };
        self.seen.insert(path, r.clone());
        Ok(r)
    }
}

/// Append a validated record to `builder` (the `vqa` record layout is
/// `records::vqa`).
fn push_record(
    builder: &mut VqaBatchBuilder,
    source: &str,
    category: &str,
    file: &str,
    r: &VqaRecord,
) {
    let turns: Vec<(&str, &str)> = r
        .conversation
        .iter()
        .map(|t| (t.role, t.text.as_str()))
        .collect();
    let images: Vec<ImageRow> = r
        .images
        .iter()
        .map(|im| ImageRow {
            path: &im.path,
            bytes: im.bytes,
            xxh3: &im.xxh3,
            data: im.data.as_deref().map(|d| d.as_slice()),
        })
        .collect();
    builder.push(&VqaRow {
        source,
        category,
        file,
        record_index: r.index as i64,
        id: &r.id,
        conversation: &turns,
        images: &images,
        answer: r.answer.as_deref(),
    });
}

// ---------------------------------------------------------------- job

#[derive(Debug, Clone, Serialize, Deserialize)]
struct UnitPayload {
    file: usize,
    bytes: u64,
    xxh3: String,
}

#[derive(Debug, Serialize, Deserialize)]
struct VqaUnitData {
    input: InputFile,
    source: String,
    records: u64,
    skipped: u64,
    bad_records: Vec<String>,
    shards: Vec<WrittenShard>,
}

/// The `ingest.vqa` job: one unit per input file, committed in file order.
pub struct VqaJob {
    pub cfg: VqaConfig,
    pub out: PathBuf,
    root: PathBuf,
    labels: Vec<String>,
    units: Vec<UnitSpec>,
}

impl VqaJob {
    /// Plan the units: every input file is hashed now, so a file that
    /// changes later is noticed as a changed plan.
    pub fn open(cfg: VqaConfig, out: &Path) -> Result<Self, IngestError> {
        cfg.validate()?;
        let root = cfg
            .data_root
            .canonicalize()
            .map_err(|e| IngestError::io(&cfg.data_root, e))?;
        let mut labels = Vec::new();
        let mut units = Vec::new();
        for (i, f) in cfg.files.iter().enumerate() {
            let (bytes, xxh3) = shards::fsio::file_xxh3(&f.path)?;
            let label = match f.path.canonicalize() {
                Ok(c) => match c.strip_prefix(&root) {
                    Ok(rel) => rel.to_string_lossy().replace('\\', "/"),
                    Err(_) => file_name(&f.path),
                },
                Err(e) => return Err(IngestError::io(&f.path, e)),
            };
            units.push(UnitSpec {
                id: i as u32,
                label: format!("{} {label}", f.source),
                weight: bytes,
                payload: serde_json::to_value(UnitPayload {
                    file: i,
                    bytes,
                    xxh3,
                })
                .expect("payload serializes"),
            });
            labels.push(label);
        }
        Ok(VqaJob {
            cfg,
            out: out.to_path_buf(),
            root,
            labels,
            units,
        })
    }

    pub fn units(&self) -> &[UnitSpec] {
        &self.units
    }

    pub fn job_dir(&self) -> PathBuf {
        self.out.join(JOBS_DIR).join("vqa")
    }
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| p.display().to_string())
}

impl Job for VqaJob {
    fn kind(&self) -> &str {
        "ingest.vqa"
    }
    fn config(&self) -> Value {
        json!({
            "data_root": self.cfg.data_root,
            "files": self.cfg.files,
            "shards": self.cfg.shards,
            "schema": shards::schema_fingerprint(&vqa_schema()),
        })
    }
    fn output_root(&self) -> PathBuf {
        self.out.clone()
    }
    fn plan(&self) -> Result<Vec<UnitSpec>, JobError> {
        Ok(self.units.clone())
    }
    fn run_unit(&self, unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutput, UnitFailure> {
        let p: UnitPayload = unit.payload_as()?;
        let f = self
            .cfg
            .files
            .get(p.file)
            .ok_or_else(|| UnitFailure::new("unit names a file that does not exist"))?;
        let label = &self.labels[p.file];
        let file_fail = |reason: String| UnitFailure {
            file: Some(f.path.display().to_string()),
            record: None,
            reason,
        };
        let bytes = std::fs::read(&f.path).map_err(|e| file_fail(e.to_string()))?;
        let xxh3 = shards::xxh3_hex(&bytes);
        if xxh3 != p.xxh3 {
            return Err(file_fail(
                "the file changed since the job was planned; rerun".into(),
            ));
        }
        let raw = split_records(&bytes).map_err(file_fail)?;
        let mut cache = ImageCache {
            root: self.root.clone(),
            embed: f.embed_images,
            seen: HashMap::new(),
        };
        let mut good = Vec::new();
        let (mut skipped, mut bad) = (0u64, Vec::new());
        for (index, v) in raw.into_iter().enumerate() {
            let rec = v.and_then(|v| {
                let parsed = parse_record(&v, f.format)?;
                check_conversation(&parsed.turns, parsed.images.len())?;
                let images = parsed
                    .images
                    .iter()
                    .map(|rel| cache.get(rel))
                    .collect::<Result<Vec<_>, _>>()?;
                Ok(VqaRecord {
                    index,
                    id: parsed.id.unwrap_or_else(|| format!("{label}:{index}")),
                    conversation: parsed.turns,
                    images,
                    answer: parsed.answer,
                })
            });
            ctx.add_items(1);
            match rec {
                Ok(r) => good.push(r),
                Err(reason) => match f.on_bad_record {
                    OnBadRecord::Fail => {
                        return Err(UnitFailure {
                            file: Some(label.clone()),
                            record: Some(format!("record {index}")),
                            reason,
                        })
                    }
                    OnBadRecord::Skip => {
                        skipped += 1;
                        if bad.len() < MAX_BAD_RECORDS {
                            bad.push(format!("{label}: record {index}: {reason}"));
                        }
                    }
                },
            }
        }
        for b in &bad {
            tracing::warn!("skipped {b}");
        }
        let shard_err = UnitFailure::from;
        let mut writer =
            jobs::unit_shard_writer(&self.out, unit.id, vqa_schema(), self.cfg.shards.clone())
                .map_err(shard_err)?;
        let block = self.cfg.shards.row_group_rows.max(1);
        let mut builder = VqaBatchBuilder::new();
        for r in &good {
            push_record(&mut builder, &f.source, f.category.as_str(), label, r);
            if builder.len() == block {
                writer.write(&builder.finish()).map_err(shard_err)?;
            }
        }
        if !builder.is_empty() {
            writer.write(&builder.finish()).map_err(shard_err)?;
        }
        let written = writer.finish().map_err(shard_err)?;
        let n_raw = good.len() as u64 + skipped;
        let data = serde_json::to_value(VqaUnitData {
            input: InputFile {
                path: format!("{}/{label}", f.source),
                bytes: bytes.len() as u64,
                xxh3,
            },
            source: f.source.clone(),
            records: good.len() as u64,
            skipped,
            bad_records: bad,
            shards: written.clone(),
        })
        .expect("unit data serializes");
        Ok(jobs::shard_unit_output(
            &written,
            good.len() as u64,
            n_raw,
            data,
        ))
    }
    fn commit(&self, done: &[UnitRecord], failed: &[ErrorRecord]) -> Result<(), JobError> {
        let mut m = jobs::manifest_of_units(
            RecordKind::Vqa,
            shards::schema_fingerprint(&vqa_schema()),
            done,
        )?;
        let mut inputs: BTreeMap<String, InputFile> = BTreeMap::new();
        let (mut records, mut skipped) = (0u64, 0u64);
        let mut bad = Vec::new();
        let mut sources: BTreeMap<String, (u64, u64, u64)> = BTreeMap::new();
        for d in done {
            let data: VqaUnitData = serde_json::from_value(d.output.data.clone())
                .map_err(|e| JobError::Commit(format!("unit {}: {e}", d.unit)))?;
            inputs.insert(data.input.path.clone(), data.input);
            records += data.records;
            skipped += data.skipped;
            for b in data.bad_records {
                if bad.len() < MAX_BAD_RECORDS {
                    bad.push(b);
                }
            }
            let e = sources.entry(data.source).or_default();
            e.0 += 1;
            e.1 += data.records;
            e.2 += data.skipped;
        }
        let attr = |m: &mut Manifest, k: &str, v: Value| {
            m.attrs.insert(k.to_string(), v);
        };
        attr(&mut m, "records", json!(records));
        attr(&mut m, "skipped", json!(skipped));
        attr(&mut m, "bad_records", json!(bad));
        attr(
            &mut m,
            "sources",
            Value::Object(
                sources
                    .into_iter()
                    .map(|(k, (files, r, s))| {
                        (k, json!({"files": files, "records": r, "skipped": s}))
                    })
                    .collect(),
            ),
        );
        attr(&mut m, "failed_units", jobs::failed_units_attr(failed));
        m.provenance = jobs::provenance(&self.config(), inputs.into_values().collect());
        m.store(&self.out)?;
        Ok(())
    }
    fn clear_outputs(&self) -> Result<(), JobError> {
        jobs::clear_shard_dataset(&self.out)
    }
}

/// Run the `ingest.vqa` job (`pipeline ingest-vqa`).
pub fn ingest_vqa(
    job: &VqaJob,
    exec: &dyn Executor,
    opts: &RunOptions,
) -> Result<JobReport, IngestError> {
    std::fs::create_dir_all(&job.out).map_err(|e| IngestError::io(&job.out, e))?;
    jobs::run(job, &job.job_dir(), exec, opts).map_err(IngestError::Job)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn turns(spec: &[(&'static str, &str)]) -> Vec<Turn> {
        spec.iter()
            .map(|(r, t)| Turn {
                role: r,
                text: t.to_string(),
            })
            .collect()
    }

    #[test]
    fn conversation_checks() {
        let ok = turns(&[("user", "<image>\nq"), ("assistant", "a")]);
        assert!(check_conversation(&ok, 1).is_ok());
        assert!(check_conversation(&ok, 2)
            .unwrap_err()
            .contains("1 <image>"));
        let ans = turns(&[("user", "q"), ("assistant", "<image>")]);
        assert!(check_conversation(&ans, 0).unwrap_err().contains("answer"));
        let alt = turns(&[("user", "q"), ("user", "q")]);
        assert!(check_conversation(&alt, 0)
            .unwrap_err()
            .contains("alternate"));
        assert!(check_conversation(&[], 0).unwrap_err().contains("empty"));
    }

    #[test]
    fn image_paths_stay_inside_the_root() {
        let t = tempfile::tempdir().unwrap();
        let root = t.path().canonicalize().unwrap();
        std::fs::create_dir_all(root.join("a")).unwrap();
        std::fs::write(root.join("a/x.png"), b"x").unwrap();
        assert!(resolve_image(&root, "a/x.png").is_ok());
        assert!(resolve_image(&root, "a/../a/x.png").is_ok());
        assert!(resolve_image(&root, "../x.png")
            .unwrap_err()
            .contains("escapes"));
        assert!(resolve_image(&root, "/etc/passwd")
            .unwrap_err()
            .contains("absolute"));
        assert!(resolve_image(&root, "a/y.png")
            .unwrap_err()
            .contains("not found"));
    }
}
