//! `pipeline tokenize`: an `action_chunks` dataset encoded by a fixed-length
//! tokenizer (a FACT/VQ checkpoint or a PCA+PQ model, [`CodeModel`]) into an
//! `action_codes` dataset, as a resumable job (`tokenize.codes`).
//!
//! Units are consecutive row ranges of the chunk dataset (`rows_per_unit`
//! rows each). A unit reads its rows in order, encodes them in batches of
//! `batch` chunks aligned to the unit's first row, and writes its shards
//! `u{unit:06}-{part:04}.parquet`; the commit lists every unit's shards in
//! unit order, so code row `i` is chunk row `i` (unless a unit failed: then
//! its rows are missing and `attrs.failed_units` names it; `chunk_row` always
//! says which chunk a code row came from).
//!
//! The record kind `action_codes` (schema, attrs, readers) is
//! `records::codes`, documented in FORMAT.md. `provenance.inputs`:
//! `chunks/manifest.json`, `chunks/stats.json`, the model's files
//! (`model/config.json` and `model/model.safetensors`, or `model/pq.json` and
//! `model/pq.safetensors`) and, when present, `model/stats.json`, each with
//! size and xxh3.
//!
//! # Determinism
//!
//! Code bytes do not depend on `--workers` or on interruptions: unit and
//! batch boundaries are fixed by the config, and a chunk's codes are the signs
//! of its latents, computed by kernels whose results do not depend on the
//! thread count (the fused kernels sum in fixed chunk order; candle's gemm
//! splits work across threads by output tiles, never along the reduction).
//! `tokenize/tests/threads.rs` checks bit-identical latents for 1, 2 and 3
//! matmul threads. The CLI additionally runs candle single-threaded inside
//! each unit (`RAYON_NUM_THREADS=1`; units already run in parallel), so not
//! even the tiling depends on the core count. The `batch` size is part of the
//! job config: it changes the matmul shapes, which may change the last bit of
//! a latent and so, rarely, a code. The guarantee is per CPU type: gemm picks
//! its SIMD kernel and blocking from the CPU, so another CPU model may round
//! differently.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{ArrayRef, FixedSizeListArray, RecordBatch, UInt16Array, UInt64Array};
use arrow_schema::{DataType, Field, SchemaRef};
use jobs::{
    ErrorRecord, Executor, Job, JobError, JobReport, RunOptions, UnitContext, UnitFailure,
    UnitOutput, UnitRecord, UnitSpec,
};
use records::{code_schema, ChunkColumns, CodeAttrs, DatasetRef, FileRef, KindAttrs, SlotTable};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use shards::{InputFile, RecordKind, ShardLimits, ShardWriter, WrittenShard};

use crate::chunk_data::{data_err, ChunkDataset};
use crate::code_model::CodeModel;
use crate::row_units;
use crate::{ChunkBatch, TokenizeError};

/// Job folder of the tokenize job inside the codes dataset.
pub const CODES_JOB_DIR: &str = "tokenize";

/// Settings of the tokenize job that determine its output.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CodesConfig {
    /// Chunk rows per work unit.
    pub rows_per_unit: u64,
    /// Chunks per encoder call.
    pub batch: usize,
    pub shards: ShardLimits,
}

impl Default for CodesConfig {
    fn default() -> Self {
        CodesConfig {
            rows_per_unit: 8192,
            batch: 256,
            shards: ShardLimits::default(),
        }
    }
}

impl CodesConfig {
    pub fn validate(&self) -> Result<(), TokenizeError> {
        let bad = |field: &str, reason: String| TokenizeError::ConfigField {
            field: field.to_string(),
            reason,
        };
        if self.rows_per_unit == 0 {
            return Err(bad("rows_per_unit", "must be >= 1".into()));
        }
        if self.batch == 0 {
            return Err(bad("batch", "must be >= 1".into()));
        }
        self.shards.validate().map_err(|r| bad("shards", r))
    }
}

fn file_input(path: &Path, name: &str) -> Result<InputFile, TokenizeError> {
    let (bytes, xxh3) = shards::fsio::file_xxh3(path)?;
    Ok(InputFile {
        path: name.to_string(),
        bytes,
        xxh3,
    })
}

/// The `tokenize.codes` job.
pub struct CodesJob<'a> {
    model: &'a CodeModel,
    chunks: &'a ChunkDataset,
    out: PathBuf,
    cfg: CodesConfig,
    schema: SchemaRef,
    inputs: Vec<InputFile>,
    stats_bytes: Vec<u8>,
    tokenizer_stats: Value,
}

impl<'a> CodesJob<'a> {
    /// `model_dir` is the folder `model` was loaded from (hashed for provenance).
    pub fn new(
        model: &'a CodeModel,
        model_dir: &Path,
        chunks: &'a ChunkDataset,
        out: &Path,
        cfg: CodesConfig,
    ) -> Result<Self, TokenizeError> {
        cfg.validate()?;
        let (horizon, slots) = model.shape();
        if horizon != chunks.horizon() || slots != chunks.slots() {
            return Err(data_err(
                chunks.dir(),
                format!(
                    "chunks are H={} S={} but the tokenizer was trained for H={} S={}",
                    chunks.horizon(),
                    chunks.slots(),
                    horizon,
                    slots
                ),
            ));
        }
        if model.code_bits() > 16 {
            return Err(TokenizeError::ConfigField {
                field: "model.code_bits".into(),
                reason: format!(
                    "{} bits do not fit the u16 codes column of action_codes",
                    model.code_bits()
                ),
            });
        }
        let stats_path = chunks.dir().join(records::STATS_FILE);
        let stats_bytes = std::fs::read(&stats_path).map_err(|e| TokenizeError::Io {
            path: stats_path.clone(),
            source: e,
        })?;
        let mut inputs = vec![
            file_input(
                &chunks.dir().join(shards::MANIFEST_FILE),
                "chunks/manifest.json",
            )?,
            file_input(&stats_path, "chunks/stats.json")?,
        ];
        for (path, name) in model.files(model_dir) {
            inputs.push(file_input(&path, &name)?);
        }
        // The statistics the tokenizer was trained with (train-tokenizer
        // copies them beside the model). Codes of chunks normalized with other
        // statistics are still written, but they encode shifted inputs.
        let model_stats = model_dir.join(records::STATS_FILE);
        let tokenizer_stats = if model_stats.exists() {
            let f = file_input(&model_stats, "model/stats.json")?;
            let same = f.xxh3 == shards::xxh3_hex(&stats_bytes);
            if !same {
                tracing::warn!(
                    "{} was normalized with other statistics than the tokenizer was trained with ({}); \
                     codes are only comparable across datasets ingested with `stats_from = {}`",
                    chunks.dir().display(),
                    model_stats.display(),
                    model_stats.display()
                );
            }
            let v = json!({"xxh3": f.xxh3.clone(), "same_as_chunks": same});
            inputs.push(f);
            v
        } else {
            Value::Null
        };
        inputs.sort_by(|a, b| a.path.cmp(&b.path));
        Ok(CodesJob {
            model,
            chunks,
            out: out.to_path_buf(),
            schema: code_schema(model.code_len()),
            cfg,
            inputs,
            stats_bytes,
            tokenizer_stats,
        })
    }

    fn encode_block(
        &self,
        block: &RecordBatch,
        first_row: u64,
    ) -> Result<RecordBatch, TokenizeError> {
        let (h, s) = (self.chunks.horizon(), self.chunks.slots());
        let l = self.model.code_len();
        let n = block.num_rows();
        let cols = ChunkColumns::new(block, h, s)
            .map_err(|e| records::RecordError::column(self.chunks.dir(), e))?;
        let mask: Vec<bool> = (0..n * s).map(|i| cols.action_mask.value(i)).collect();
        let valid: Vec<bool> = (0..n * h).map(|i| cols.action_valid.value(i)).collect();
        let codes = self.model.encode(&ChunkBatch {
            actions: cols.actions,
            slot_mask: &mask,
            valid: &valid,
            n,
            horizon: h,
            slots: s,
        })?;
        let ids: Vec<u16> = codes.iter().flatten().map(|&c| c as u16).collect();
        let codes_arr = FixedSizeListArray::try_new(
            Arc::new(Field::new("item", DataType::UInt16, false)),
            l as i32,
            Arc::new(UInt16Array::from(ids)),
            None,
        )
        .map_err(TokenizeError::arrow("the codes column"))?;
        let copy = |name: &str| -> Result<ArrayRef, TokenizeError> {
            block
                .column_by_name(name)
                .cloned()
                .ok_or_else(|| data_err(self.chunks.dir(), format!("column `{name}` is missing")))
        };
        let columns: Vec<ArrayRef> = vec![
            Arc::new(UInt64Array::from_iter_values(
                first_row..first_row + n as u64,
            )),
            copy("dataset")?,
            copy("episode_index")?,
            copy("start_frame")?,
            copy("embodiment")?,
            Arc::new(codes_arr),
            copy("instruction")?,
            copy("subtask")?,
            copy("skill")?,
            copy("video")?,
        ];
        RecordBatch::try_new(self.schema.clone(), columns)
            .map_err(TokenizeError::arrow("a code record batch"))
    }

    fn run_range(
        &self,
        unit: u32,
        start: u64,
        end: u64,
        ctx: &UnitContext,
    ) -> Result<(Vec<WrittenShard>, u64), TokenizeError> {
        let mut writer = jobs::unit_shard_writer(
            &self.out,
            unit,
            self.schema.clone(),
            self.cfg.shards.clone(),
        )?;
        let chunk_schema = self.chunks.shards().schema().clone();
        let mut pending: Vec<RecordBatch> = Vec::new();
        let mut pending_rows = 0usize;
        let mut next_row = start;
        let mut flush = |pending: &mut Vec<RecordBatch>,
                         pending_rows: &mut usize,
                         writer: &mut ShardWriter|
         -> Result<(), TokenizeError> {
            if *pending_rows == 0 {
                return Ok(());
            }
            let block = if pending.len() == 1 {
                pending.pop().expect("one batch")
            } else {
                arrow_select::concat::concat_batches(&chunk_schema, pending.iter())
                    .map_err(TokenizeError::arrow("a block of chunks"))?
            };
            pending.clear();
            let out = self.encode_block(&block, next_row)?;
            next_row += block.num_rows() as u64;
            ctx.add_items(block.num_rows() as u64);
            *pending_rows = 0;
            writer.write(&out)?;
            Ok(())
        };
        for rb in self.chunks.shards().range(start, end) {
            let rb = rb?;
            let mut off = 0;
            while off < rb.num_rows() {
                let take = (self.cfg.batch - pending_rows).min(rb.num_rows() - off);
                pending.push(rb.slice(off, take));
                pending_rows += take;
                off += take;
                if pending_rows == self.cfg.batch {
                    flush(&mut pending, &mut pending_rows, &mut writer)?;
                }
            }
        }
        flush(&mut pending, &mut pending_rows, &mut writer)?;
        let rows = next_row - start;
        if rows != end - start {
            return Err(TokenizeError::InvalidInput(format!(
                "read {rows} rows of range {start}..{end}"
            )));
        }
        Ok((writer.finish()?, rows))
    }
}

impl Job for CodesJob<'_> {
    fn kind(&self) -> &str {
        "tokenize.codes"
    }
    fn config(&self) -> Value {
        json!({
            "tokenizer": self.model.id(),
            "model": self.model.config_json(),
            "chunks_manifest_xxh3": self.chunks.manifest_xxh3(),
            "rows_per_unit": self.cfg.rows_per_unit,
            "batch": self.cfg.batch,
            "shards": self.cfg.shards,
            "schema": shards::schema_fingerprint(&self.schema),
        })
    }
    fn output_root(&self) -> PathBuf {
        self.out.clone()
    }
    fn plan(&self) -> Result<Vec<UnitSpec>, JobError> {
        Ok(row_units::plan(
            self.chunks.len(),
            self.cfg.rows_per_unit,
            "chunk",
        ))
    }
    fn run_unit(&self, unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutput, UnitFailure> {
        let p = row_units::range_of(unit)?;
        let (written, rows) =
            self.run_range(unit.id, p.start, p.end, ctx)
                .map_err(|e| UnitFailure {
                    file: None,
                    record: Some(unit.label.clone()),
                    reason: e.to_string(),
                })?;
        Ok(row_units::outputs(written, rows))
    }
    fn commit(&self, done: &[UnitRecord], failed: &[ErrorRecord]) -> Result<(), JobError> {
        let mut m = jobs::manifest_of_units(
            RecordKind::ActionCodes,
            shards::schema_fingerprint(&self.schema),
            done,
        )?;
        let (horizon, slots) = self.model.shape();
        CodeAttrs {
            tokenizer: self.model.id(),
            tokenizer_config: self.model.config_json(),
            code_len: self.model.code_len(),
            code_bits: self.model.code_bits(),
            vocab: self.model.vocab(),
            horizon,
            slots,
            slot_table: Some(
                SlotTable::from_len(slots)
                    .unwrap_or(SlotTable::V1)
                    .tag()
                    .to_string(),
            ),
            chunks: DatasetRef {
                path: self.chunks.dir().display().to_string(),
                manifest_xxh3: self.chunks.manifest_xxh3().to_string(),
                rows: self.chunks.len(),
            },
            stats: Some(FileRef {
                file: records::STATS_FILE.into(),
                xxh3: shards::xxh3_hex(&self.stats_bytes),
            }),
            tokenizer_stats: self.tokenizer_stats.clone(),
            failed_units: jobs::failed_units_attr(failed),
        }
        .write_into(&mut m);
        m.provenance = jobs::provenance(&self.config(), self.inputs.clone());
        shards::fsio::write_atomic(&self.out.join(records::STATS_FILE), &self.stats_bytes)?;
        m.store(&self.out)?;
        Ok(())
    }
    fn clear_outputs(&self) -> Result<(), JobError> {
        jobs::remove_if_exists(&self.out.join(records::STATS_FILE))?;
        jobs::clear_shard_dataset(&self.out)
    }
}

/// Encodes the chunk dataset `chunk_dir` with the model in `model_dir` (a
/// FACT/VQ checkpoint or a PCA+PQ folder)
/// into the `action_codes` dataset `out` (job state in `out/_jobs/tokenize`).
pub fn tokenize_codes(
    model_dir: &Path,
    chunk_dir: &Path,
    out: &Path,
    cfg: CodesConfig,
    exec: &dyn Executor,
    opts: &RunOptions,
) -> Result<JobReport, TokenizeError> {
    let model = CodeModel::open(model_dir)?;
    let chunks = ChunkDataset::open(chunk_dir)?;
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    };
    if same(out, chunk_dir) {
        return Err(data_err(
            out,
            "the codes dataset must not be written into the chunk dataset",
        ));
    }
    std::fs::create_dir_all(out).map_err(|e| TokenizeError::Io {
        path: out.to_path_buf(),
        source: e,
    })?;
    let job = CodesJob::new(&model, model_dir, &chunks, out, cfg)?;
    let dir = out.join(records::JOBS_DIR).join(CODES_JOB_DIR);
    Ok(jobs::run(&job, &dir, exec, opts)?)
}
