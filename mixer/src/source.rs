//! Sources: the shard datasets a stage draws from, opened, verified and held
//! as an index, not as samples.
//!
//! Every shard is checksummed against its manifest before anything is
//! written, so a damaged input fails the mix up front instead of after
//! hours. What the plan needs of every row, its token count, is kept in a
//! compact column (4 bytes a row); the rows themselves (text, token ids,
//! observation references) are read when a step that uses them is
//! written, by shard and row group, through a cache of decoded row groups
//! bounded in bytes. Memory is then the token column and the cache,
//! whatever the size of the source's text.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{Array, RecordBatch};
use records::{CodeAttrs, CodeColumns, KindAttrs, VqaAttrs, VqaColumns};
pub use records::{Observation, SampleBody};
use serde::Serialize;
use serde_json::{json, Value};
use shards::lru::Lru;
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

/// Decoded row groups a source keeps, at most (bytes of Arrow memory).
pub const ROW_CACHE_BYTES: usize = 64 << 20;

/// An opened, verified source: its index and its rows on demand.
pub struct LoadedSource {
    pub id: String,
    pub path: PathBuf,
    pub kind: RecordKind,
    pub manifest_xxh3: String,
    pub action: Option<ActionInfo>,
    /// The stored frame sizes of `sources[].images`, read for exact counts.
    pub frames: Option<Arc<FrameSizes>>,
    /// Per row, its tokens: exact with `[tokens.vlm]`, else estimated.
    tokens: Vec<u32>,
    /// Whether the column was counted here (else read from the dataset's
    /// stored counts).
    pub counted: bool,
    /// What the counts depend on (sources opened for a mix).
    pub rule: Option<Value>,
    rows: Rows,
}

impl std::fmt::Debug for LoadedSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoadedSource")
            .field("id", &self.id)
            .field("path", &self.path)
            .field("kind", &self.kind)
            .field("rows", &self.tokens.len())
            .finish()
    }
}

/// Where a source's rows come from.
enum Rows {
    /// Held in memory (sources built in code).
    Memory(Vec<SampleBody>),
    /// Read from the shards when asked for.
    Shards(Box<ShardRows>),
}

impl LoadedSource {
    /// A source of `samples` held in memory, under `id` (its `tokens` as
    /// given).
    pub fn in_memory(id: &str, kind: RecordKind, samples: Vec<SampleBody>) -> Self {
        LoadedSource {
            id: id.to_string(),
            path: PathBuf::from(id),
            kind,
            manifest_xxh3: "0000000000000000".into(),
            action: None,
            frames: None,
            tokens: samples.iter().map(|s| s.tokens as u32).collect(),
            counted: true,
            rule: None,
            rows: Rows::Memory(samples),
        }
    }
    pub fn len(&self) -> u64 {
        self.tokens.len() as u64
    }
    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
    }
    /// Row `row`'s tokens, from the index (no row is read).
    pub fn tokens_of(&self, row: u64) -> u64 {
        self.tokens[row as usize] as u64
    }
    pub fn token_sum(&self) -> u64 {
        self.tokens.iter().map(|&t| t as u64).sum()
    }
    pub fn mean_tokens(&self) -> f64 {
        self.token_sum() as f64 / self.tokens.len().max(1) as f64
    }
    /// Row `row` as a sample (`tokens` from the index).
    pub fn body(&self, row: u64) -> Result<SampleBody, MixError> {
        let mut b = match &self.rows {
            Rows::Memory(v) => v[row as usize].clone(),
            Rows::Shards(r) => r.body(&self.id, &self.path, row)?,
        };
        b.tokens = self.tokens_of(row);
        Ok(b)
    }
}

/// A source's shards, read a row group at a time, the decoded groups kept
/// in a cache of [`ROW_CACHE_BYTES`] (least recently used out first).
struct ShardRows {
    ds: ShardDataset,
    tokens: TokenConfig,
    /// Decoded row groups by `(shard, row group)`, at most
    /// [`ROW_CACHE_BYTES`] of Arrow memory.
    cache: Lru<(usize, usize), Arc<RecordBatch>>,
}

impl ShardRows {
    fn body(&self, id: &str, path: &Path, row: u64) -> Result<SampleBody, MixError> {
        let err = |reason: String| MixError::Source {
            source_id: id.to_string(),
            path: path.to_path_buf(),
            reason,
        };
        let (key, first) = self.ds.group_of(row).map_err(|e| err(e.to_string()))?;
        let rb = self.group(key).map_err(|e| err(e.to_string()))?;
        let c = Batch { rb: &rb, id, path };
        let cols = Columns::of(&c, self.ds.manifest().kind)?;
        cols.row(&c, &self.tokens, row, (row - first) as usize)
    }

    fn group(&self, key: (usize, usize)) -> Result<Arc<RecordBatch>, shards::ShardError> {
        self.cache.get_or_load(
            key,
            |rb| rb.get_array_memory_size(),
            || self.ds.group(key).map(Arc::new),
        )
    }
}

/// How `tokens` is counted under `t` (with its counter, when exact):
/// FORMAT.md, `mixed_samples` `token_rule`.
pub fn token_rule(t: &TokenConfig, counter: Option<&VlmCounter>) -> Value {
    match (&t.vlm, counter) {
        (Some(v), Some(c)) => {
            let mut rule = json!({
                "rule": "exact",
                "tokenizer_xxh3": c.tokenizer_xxh3,
                "template": v.template,
                "system": v.system,
                "vision": v.vision.rule(),
                "action": if t.render_text { "<act_N> tokens in the assistant turn" } else { "code_len ids after the rendered text" },
                "vocab_size": c.vocab_size,
            });
            if let Some(p) = v.vision.preset() {
                rule["vision_preset"] = json!(p.name());
            }
            rule
        }
        _ => json!({
            "text": format!("ceil(chars / {})", t.chars_per_token),
            "image_tokens": t.image_tokens,
            "action": "code_len per action sample",
        }),
    }
}

/// Where a source keeps its stored token counts (a derived cache beside
/// its shards, like `_jobs`; not part of the dataset's manifest).
pub const COUNTS_DIR: &str = "_tokens";
pub const COUNTS_FORMAT: &str = "vla-token-counts";

/// `_tokens/<rule_xxh3>.json`: what the `.u32` file beside it holds.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct StoredCounts {
    pub format: String,
    pub version: u32,
    /// What the counts depend on: the token rule and the source's own
    /// inputs to it.
    pub rule: Value,
    pub rule_xxh3: String,
    /// The dataset's manifest they were counted from.
    pub manifest_xxh3: String,
    pub rows: u64,
    /// xxh3 of the `.u32` file (one little-endian u32 per row).
    pub data_xxh3: String,
}

/// The rule a source's counts depend on: the stream's token rule and what
/// sizes its images (`frame_size`, the `images` dataset's manifest, the
/// image root).
pub fn source_rule(
    t: &TokenConfig,
    counter: Option<&VlmCounter>,
    def: &SourceDef,
    frames: Option<&FrameSizes>,
) -> Result<Value, MixError> {
    let mut rule = json!({ "token_rule": token_rule(t, counter), "action_offset": t.action_offset,
        "action_count": t.action_count, "render_text": t.render_text });
    if counter.is_some() {
        rule["frame_size"] = json!(def.frame_size);
        rule["image_root"] = json!(def.image_root);
        if let Some(f) = frames {
            let m = f.path().join(shards::MANIFEST_FILE);
            rule["images_manifest_xxh3"] = json!(shards::fsio::file_xxh3(&m)?.1);
        }
    }
    Ok(rule)
}

fn counts_files(dir: &Path, rule_xxh3: &str) -> (PathBuf, PathBuf) {
    let d = dir.join(COUNTS_DIR);
    (
        d.join(format!("{rule_xxh3}.json")),
        d.join(format!("{rule_xxh3}.u32")),
    )
}

/// The stored counts of the dataset at `dir` under `rule`, if they are
/// there and still match its manifest (anything else: `None`, counted
/// again).
fn stored_counts(dir: &Path, rule: &Value, manifest_xxh3: &str, rows: u64) -> Option<Vec<u32>> {
    let rule_xxh3 = shards::xxh3_hex(rule.to_string().as_bytes());
    let (meta, data) = counts_files(dir, &rule_xxh3);
    let m: StoredCounts = serde_json::from_slice(&std::fs::read(meta).ok()?).ok()?;
    let described = m.format == COUNTS_FORMAT
        && m.version == 1
        && m.rule == *rule
        && m.manifest_xxh3 == manifest_xxh3
        && m.rows == rows;
    // Checked by a streaming hash first, then read into the column, so
    // the file is never held twice.
    let (len, xxh3) = shards::fsio::file_xxh3(&data).ok()?;
    if !described || len != rows * 4 || xxh3 != m.data_xxh3 {
        return None;
    }
    use std::io::Read;
    let mut r = std::io::BufReader::new(std::fs::File::open(&data).ok()?);
    let mut column = Vec::with_capacity(rows as usize);
    let mut b = [0u8; 4];
    for _ in 0..rows {
        r.read_exact(&mut b).ok()?;
        column.push(u32::from_le_bytes(b));
    }
    Some(column)
}

/// Writes `src`'s token column under `rule` into its dataset's
/// `_tokens/` (atomically: the data, then the description); the path.
pub fn store_counts(src: &LoadedSource, rule: &Value) -> Result<PathBuf, MixError> {
    let rule_xxh3 = shards::xxh3_hex(rule.to_string().as_bytes());
    let (meta, data) = counts_files(&src.path, &rule_xxh3);
    let dir = meta.parent().expect("under the dataset");
    std::fs::create_dir_all(dir).map_err(|e| MixError::Source {
        source_id: src.id.clone(),
        path: dir.to_path_buf(),
        reason: e.to_string(),
    })?;
    let data_xxh3 = write_column(&data, &src.tokens).map_err(|e| MixError::Source {
        source_id: src.id.clone(),
        path: data.clone(),
        reason: e.to_string(),
    })?;
    let m = StoredCounts {
        format: COUNTS_FORMAT.into(),
        version: 1,
        rule: rule.clone(),
        rule_xxh3,
        manifest_xxh3: src.manifest_xxh3.clone(),
        rows: src.len(),
        data_xxh3,
    };
    let mut j = serde_json::to_vec_pretty(&m).expect("serializes");
    j.push(b'\n');
    shards::fsio::write_atomic(&meta, &j)?;
    Ok(meta)
}

/// `column` as little-endian u32s into `path` (written to its `.tmp`,
/// synced, renamed), hashed as it is written; the xxh3.
fn write_column(path: &Path, column: &[u32]) -> std::io::Result<String> {
    use std::io::Write;
    let tmp = shards::fsio::tmp_path(path);
    let mut w =
        shards::fsio::HashingWriter::new(std::io::BufWriter::new(std::fs::File::create(&tmp)?));
    for t in column {
        w.write_all(&t.to_le_bytes())?;
    }
    let (buf, _, xxh3) = w.finish();
    buf.into_inner().map_err(|e| e.into_error())?.sync_all()?;
    shards::fsio::publish(&tmp, path).map_err(std::io::Error::other)?;
    Ok(xxh3)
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

    /// The exact token count of sample `s` (texts in `memo` not tokenized
    /// again).
    fn count(
        &self,
        s: &SampleBody,
        images: &mut ImageTokens,
        memo: &mut chat::TextMemo,
    ) -> Result<u64, String> {
        let r = self.render(s, images)?;
        Ok(self.encoder.count_memo(&r, memo)? + self.extra_ids(s).len() as u64)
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
    let frames = match def.images.as_ref().filter(|_| counter.is_some()) {
        Some(p) => {
            let f = FrameSizes::open(&def.id, p)?;
            if let Some(declared) = def.frame_size {
                f.check_declared(declared).map_err(|reason| {
                    MixError::config(format!("sources.{}.frame_size", def.id), reason)
                })?;
            }
            Some(Arc::new(f))
        }
        None => None,
    };
    let rule = source_rule(tokens, counter, def, frames.as_deref())?;
    let mut images = counter.map(|c| ImageTokens::new(def, c.vision, frames.as_deref()));
    let mut memo = chat::TextMemo::default();
    let mut src = open_indexed(
        &def.id,
        &def.path,
        tokens,
        Some(&rule),
        &mut |row, s| match (counter, images.as_mut()) {
            (Some(c), Some(img)) => c
                .count(s, img, &mut memo)
                .map_err(|reason| MixError::Record {
                    source_id: def.id.clone(),
                    path: def.path.clone(),
                    row,
                    reason,
                }),
            _ => Ok(s.tokens),
        },
    )?;
    drop(images);
    src.frames = frames;
    src.rule = Some(rule);
    Ok(src)
}

/// Opens `path` as source `id` with estimated token counts (FORMAT.md),
/// counting every row (no stored counts are read).
pub fn load_source(id: &str, path: &Path, tokens: &TokenConfig) -> Result<LoadedSource, MixError> {
    open_indexed(id, path, tokens, None, &mut |_, s| Ok(s.tokens))
}

/// The per-row token count of a sample while a source is indexed.
type CountFn<'a> = dyn FnMut(u64, &SampleBody) -> Result<u64, MixError> + 'a;

/// Opens `path` as source `id`: checksums every shard, refuses empty
/// datasets and kinds other than `vqa` / `action_codes`, and reads every
/// row once for the token column (`count` of each sample; nothing else is
/// kept).
fn open_indexed(
    id: &str,
    path: &Path,
    tokens: &TokenConfig,
    rule: Option<&Value>,
    count: &mut CountFn,
) -> Result<LoadedSource, MixError> {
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
        return index(
            id,
            path,
            d.shards,
            d.manifest_xxh3,
            None,
            tokens,
            (rule, count),
        );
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
    index(
        id,
        path,
        d.shards,
        d.manifest_xxh3,
        Some(info),
        tokens,
        (rule, count),
    )
}

/// The token column of an opened source: the stored counts under `rule`
/// when the dataset has them for its current manifest, else every row read
/// once, in order, as a sample whose count is taken and which is then
/// dropped.
fn index(
    id: &str,
    path: &Path,
    ds: ShardDataset,
    manifest_xxh3: String,
    action: Option<ActionInfo>,
    tokens: &TokenConfig,
    (rule, count): (Option<&Value>, &mut CountFn),
) -> Result<LoadedSource, MixError> {
    let kind = ds.manifest().kind;
    let stored = rule.and_then(|r| stored_counts(path, r, &manifest_xxh3, ds.len()));
    let counted = stored.is_none();
    let column = match stored {
        Some(c) => c,
        None => count_rows(id, path, &ds, tokens, count)?,
    };
    Ok(LoadedSource {
        id: id.to_string(),
        path: path.to_path_buf(),
        kind,
        manifest_xxh3,
        action,
        frames: None,
        tokens: column,
        counted,
        rule: None,
        rows: Rows::Shards(Box::new(ShardRows {
            ds,
            tokens: tokens.clone(),
            cache: Lru::new(ROW_CACHE_BYTES),
        })),
    })
}

/// Every row's `count`, reading the rows once in order.
fn count_rows(
    id: &str,
    path: &Path,
    ds: &ShardDataset,
    tokens: &TokenConfig,
    count: &mut CountFn,
) -> Result<Vec<u32>, MixError> {
    let kind = ds.manifest().kind;
    let mut column = Vec::with_capacity(ds.len().min(1 << 28) as usize);
    let mut row = 0u64;
    for rb in ds.iter() {
        let rb = rb?;
        let c = Batch { rb: &rb, id, path };
        let cols = Columns::of(&c, kind)?;
        for i in 0..rb.num_rows() {
            let s = cols.row(&c, tokens, row, i)?;
            let n = count(row, &s)?;
            column.push(u32::try_from(n).map_err(|_| MixError::Record {
                source_id: id.to_string(),
                path: path.to_path_buf(),
                row,
                reason: format!("{n} tokens in one sample"),
            })?);
            row += 1;
        }
    }
    Ok(column)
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

/// The typed columns of one batch of a source.
enum Columns<'a> {
    Vqa(VqaColumns<'a>),
    Codes(CodeColumns<'a>),
}

impl<'a> Columns<'a> {
    fn of(c: &Batch<'a>, kind: RecordKind) -> Result<Self, MixError> {
        Ok(match kind {
            RecordKind::Vqa => Columns::Vqa(VqaColumns::new(c.rb).map_err(|e| c.err(e))?),
            _ => Columns::Codes(CodeColumns::new(c.rb).map_err(|e| c.err(e))?),
        })
    }

    /// Row `i` of the batch (row `row` of the source) as a sample.
    fn row(
        &self,
        c: &Batch,
        tokens: &TokenConfig,
        row: u64,
        i: usize,
    ) -> Result<SampleBody, MixError> {
        match self {
            Columns::Vqa(v) => Ok(vqa_row(v, tokens, i)),
            Columns::Codes(k) => action_row(k, c, tokens, row, i),
        }
    }
}

/// A VQA row as a sample: the turns as ingested, one observation per image.
fn vqa_row(v: &VqaColumns, tokens: &TokenConfig, i: usize) -> SampleBody {
    let conversation: Vec<(String, String)> = v
        .turns(i)
        .map(|(r, t)| (r.to_string(), t.to_string()))
        .collect();
    let observations: Vec<Observation> = v.image_paths(i).map(image_observation).collect();
    let chars: usize = conversation.iter().map(|t| t.1.chars().count()).sum();
    let tokens = text_tokens(chars, tokens) + tokens.image_tokens * observations.len() as u64;
    SampleBody {
        category: v.category.value(i).to_string(),
        id: v.id.value(i).to_string(),
        conversation,
        observations,
        action_ids: Vec::new(),
        tokens,
    }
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

/// A code row as an action sample: a user turn of one `<image>` per camera
/// and the instruction (the active sub-task where annotated), the codes as
/// VLM token ids. `row` is its row in the source, for errors.
fn action_row(
    k: &CodeColumns,
    c: &Batch,
    tokens: &TokenConfig,
    row: u64,
    i: usize,
) -> Result<SampleBody, MixError> {
    let l = k.code_len;
    {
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
                row,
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
        Ok(SampleBody {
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
        })
    }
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

    /// Rows read through a cache that keeps at most one decoded group, in
    /// an order that evicts on every other read, are the rows the shard
    /// reader returns one by one (the golden code dataset: pyarrow wrote
    /// its expectation, tests/golden.rs).
    #[test]
    fn rows_come_back_right_through_evictions() {
        let dir =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/data/golden/action_codes_v1");
        let tokens = TokenConfig {
            action_count: 1 << 16,
            ..TokenConfig::default()
        };
        let mut src = load_source("codes", &dir, &tokens).unwrap();
        let Rows::Shards(rows) = &mut src.rows else {
            panic!("shard source")
        };
        rows.cache = Lru::new(1);
        let ds = ShardDataset::open(&dir).unwrap();
        let n = src.len();
        assert!(n > 20, "{n} rows");
        let order: Vec<u64> = (0..n).rev().chain((0..n).step_by(3)).collect();
        for row in order {
            let b = src.body(row).unwrap();
            let one = ds.row(row).unwrap();
            let k = CodeColumns::new(&one).unwrap();
            let want = format!(
                "{}:{}:{}",
                k.dataset.value(0),
                k.episode_index.value(0),
                k.start_frame.value(0)
            );
            assert_eq!(b.id, want, "row {row}");
            let codes: Vec<u32> = k
                .codes_of(0)
                .iter()
                .map(|&c| (tokens.action_offset + c as u64) as u32)
                .collect();
            assert_eq!(b.action_ids, codes, "row {row}");
            assert_eq!(b.tokens, src.tokens_of(row));
        }
        let Rows::Shards(rows) = &src.rows else {
            unreachable!()
        };
        assert!(
            rows.cache.len() <= 1 && rows.cache.lookups() > n,
            "{} groups kept",
            rows.cache.len()
        );
    }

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
