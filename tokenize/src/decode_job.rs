//! `pipeline decode`: an `action_codes` dataset decoded back to action
//! chunks, normalized and in robot units, as a resumable job
//! (`tokenize.decode`).
//!
//! This is what the robot side runs after the policy has emitted action
//! tokens, and what a user runs to see what the tokenizer keeps. Units are
//! row ranges of the codes dataset, as in `tokenize`; decode noise for code
//! row `r` comes from stream `r` of the seed, so the output does not depend
//! on units, batches or workers. The codes must come from the same model
//! (`attrs.tokenizer` equals its id): decoding another model's ids would
//! produce plausible-looking nonsense.
//!
//! The record kind `decoded_actions` (schema and attrs) is
//! `records::decoded`, documented in FORMAT.md.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, RecordBatch};
use arrow_schema::{DataType, Field, SchemaRef};
use jobs::{
    ErrorRecord, Executor, Job, JobError, JobReport, RunOptions, UnitContext, UnitFailure,
    UnitOutput, UnitRecord, UnitSpec,
};
use records::{decoded_schema, read_code_rows};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use shards::WrittenShard;
use shards::{InputFile, OpenOptions, RecordKind, ShardDataset, ShardLimits};

use crate::chunk_data::data_err;
use crate::code_model::CodeModel;
use crate::row_units;
use crate::{denormalize_chunks, DecodeNoise, DecodeOptions, Fact, TokenizeError};

/// Job folder of the decode job inside the output dataset.
pub const DECODE_JOB_DIR: &str = "decode";

/// Settings of the decode job that determine its output.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DecodeJobConfig {
    pub rows_per_unit: u64,
    /// Codes per decoder call.
    pub batch: usize,
    /// Solver steps (None = the model's `decode_steps`).
    pub steps: Option<usize>,
    /// Decode from z = 0 instead of seeded noise (None = the model's
    /// `decode_from_mean`).
    pub mean: Option<bool>,
    pub seed: u64,
    pub shards: ShardLimits,
}

impl Default for DecodeJobConfig {
    fn default() -> Self {
        DecodeJobConfig {
            rows_per_unit: 8192,
            batch: 256,
            steps: None,
            mean: None,
            seed: 0,
            shards: ShardLimits::default(),
        }
    }
}

impl DecodeJobConfig {
    fn options(&self, fact: &Fact) -> DecodeOptions {
        let cfg = fact.config();
        let noise = if self.mean.unwrap_or(cfg.decode_from_mean) {
            DecodeNoise::Mean
        } else {
            DecodeNoise::Seeded(self.seed)
        };
        let mut o = DecodeOptions::of_model(cfg, noise);
        if let Some(s) = self.steps {
            o.steps = s;
        }
        o
    }

    fn validate(&self) -> Result<(), TokenizeError> {
        let bad = |field: &str, reason: &str| TokenizeError::ConfigField {
            field: field.to_string(),
            reason: reason.to_string(),
        };
        if self.rows_per_unit == 0 {
            return Err(bad("rows_per_unit", "must be >= 1"));
        }
        if self.batch == 0 {
            return Err(bad("batch", "must be >= 1"));
        }
        if self.steps == Some(0) {
            return Err(bad("steps", "must be >= 1"));
        }
        self.shards
            .validate()
            .map_err(|r| bad("shards", r.as_str()))
    }
}

/// The `tokenize.decode` job.
pub struct DecodeJob<'a> {
    model: &'a CodeModel,
    codes: ShardDataset,
    out: PathBuf,
    cfg: DecodeJobConfig,
    /// FACT's decode settings (None: PCA+PQ, which decodes deterministically).
    opts: Option<DecodeOptions>,
    stats: records::StatsFile,
    stats_bytes: Vec<u8>,
    schema: SchemaRef,
    inputs: Vec<InputFile>,
}

fn file_input(path: &Path, name: &str) -> Result<InputFile, TokenizeError> {
    let (bytes, xxh3) = shards::fsio::file_xxh3(path)?;
    Ok(InputFile {
        path: name.to_string(),
        bytes,
        xxh3,
    })
}

impl<'a> DecodeJob<'a> {
    pub fn new(
        model: &'a CodeModel,
        model_dir: &Path,
        codes_dir: &Path,
        out: &Path,
        cfg: DecodeJobConfig,
    ) -> Result<Self, TokenizeError> {
        cfg.validate()?;
        let codes = ShardDataset::open_with(
            codes_dir,
            OpenOptions {
                verify: true,
                expect_kind: Some(RecordKind::ActionCodes),
            },
        )?;
        let made_by = codes
            .manifest()
            .attrs
            .get("tokenizer")
            .and_then(Value::as_str);
        if made_by != Some(model.id().as_str()) {
            return Err(data_err(
                codes_dir,
                format!(
                    "the codes were made by tokenizer {}, not by this model ({}); decode them with the model that made them",
                    made_by.unwrap_or("(unknown)"),
                    model.id()
                ),
            ));
        }
        let stats_path = codes_dir.join(records::STATS_FILE);
        let stats = records::StatsFile::load(&stats_path)?;
        let stats_bytes = std::fs::read(&stats_path).map_err(|source| TokenizeError::Io {
            path: stats_path.clone(),
            source,
        })?;
        let mut inputs = vec![
            file_input(
                &codes_dir.join(shards::MANIFEST_FILE),
                "codes/manifest.json",
            )?,
            file_input(&stats_path, "codes/stats.json")?,
        ];
        for (path, name) in model.files(model_dir) {
            inputs.push(file_input(&path, &name)?);
        }
        inputs.sort_by(|a, b| a.path.cmp(&b.path));
        let (horizon, slots) = model.shape();
        Ok(DecodeJob {
            opts: match model {
                CodeModel::Fact(f) => Some(cfg.options(f)),
                CodeModel::Pq(_) => None,
            },
            model,
            codes,
            out: out.to_path_buf(),
            cfg,
            stats,
            stats_bytes,
            schema: decoded_schema(horizon, slots),
            inputs,
        })
    }

    fn decode_block(&self, start: u64, end: u64) -> Result<RecordBatch, TokenizeError> {
        let rows = read_code_rows(&self.codes, start, end)?;
        let (h, s) = self.model.shape();
        let norm = self
            .model
            .decode_at(&rows.codes, self.opts.as_ref(), start)?;
        let raw = denormalize_chunks(&norm, h, s, &rows.embodiment, &self.stats)?;
        let mut mask = Vec::with_capacity(rows.codes.len() * s);
        for e in &rows.embodiment {
            let n = self
                .stats
                .normalizer(e, records::Field::Action)
                .map_err(TokenizeError::InvalidInput)?;
            mask.extend((0..s).map(|j| n.has(j)));
        }
        let f32_list = |v: Vec<f32>, n: usize| -> Result<ArrayRef, TokenizeError> {
            Ok(Arc::new(
                FixedSizeListArray::try_new(
                    Arc::new(Field::new("item", DataType::Float32, false)),
                    n as i32,
                    Arc::new(Float32Array::from(v)),
                    None,
                )
                .map_err(TokenizeError::arrow("a decoded column"))?,
            ))
        };
        let mask_arr: ArrayRef = Arc::new(
            FixedSizeListArray::try_new(
                Arc::new(Field::new("item", DataType::Boolean, false)),
                s as i32,
                Arc::new(BooleanArray::from(mask)),
                None,
            )
            .map_err(TokenizeError::arrow("the mask column"))?,
        );
        let copied = self.copied_columns(start, end)?;
        let mut columns: Vec<ArrayRef> = copied;
        columns.push(f32_list(norm, h * s)?);
        columns.push(f32_list(raw, h * s)?);
        columns.push(mask_arr);
        RecordBatch::try_new(self.schema.clone(), columns)
            .map_err(TokenizeError::arrow("a decoded record batch"))
    }

    /// `chunk_row` .. `embodiment` of code rows `start..end`, as stored.
    fn copied_columns(&self, start: u64, end: u64) -> Result<Vec<ArrayRef>, TokenizeError> {
        let names = [
            "chunk_row",
            "dataset",
            "episode_index",
            "start_frame",
            "embodiment",
        ];
        let batches: Vec<RecordBatch> = self.codes.range(start, end).collect::<Result<_, _>>()?;
        names
            .iter()
            .map(|name| {
                let parts: Vec<&dyn Array> = batches
                    .iter()
                    .map(|b| {
                        b.column_by_name(name).map(|c| c.as_ref()).ok_or_else(|| {
                            data_err(self.codes.dir(), format!("column `{name}` is missing"))
                        })
                    })
                    .collect::<Result<_, _>>()?;
                arrow_select::concat::concat(&parts)
                    .map_err(TokenizeError::arrow(format!("column `{name}`")))
            })
            .collect()
    }

    fn run_range(
        &self,
        unit: u32,
        start: u64,
        end: u64,
        ctx: &UnitContext,
    ) -> Result<Vec<WrittenShard>, TokenizeError> {
        let mut writer = jobs::unit_shard_writer(
            &self.out,
            unit,
            self.schema.clone(),
            self.cfg.shards.clone(),
        )?;
        let mut at = start;
        while at < end {
            let stop = (at + self.cfg.batch as u64).min(end);
            writer.write(&self.decode_block(at, stop)?)?;
            ctx.add_items(stop - at);
            at = stop;
        }
        Ok(writer.finish()?)
    }

    /// FACT's decode settings; null for PCA+PQ (no settings to record).
    fn decode_attr(&self) -> Value {
        let Some(o) = &self.opts else {
            return Value::Null;
        };
        json!({
            "steps": o.steps,
            "noise": match o.noise {
                DecodeNoise::Mean => json!("mean"),
                DecodeNoise::Seeded(s) => json!({"seed": s}),
            },
            "solver": o.solver,
            "grid_shift": o.grid_shift,
        })
    }
}

impl Job for DecodeJob<'_> {
    fn kind(&self) -> &str {
        "tokenize.decode"
    }
    fn config(&self) -> Value {
        json!({
            "tokenizer": self.model.id(),
            "codes_manifest_xxh3": shards::xxh3_hex(
                &serde_json::to_vec(self.codes.manifest()).unwrap_or_default()
            ),
            "decode": self.decode_attr(),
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
            self.codes.len(),
            self.cfg.rows_per_unit,
            "code",
        ))
    }
    fn run_unit(&self, unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutput, UnitFailure> {
        let p = row_units::range_of(unit)?;
        let written = self
            .run_range(unit.id, p.start, p.end, ctx)
            .map_err(|e| UnitFailure {
                file: Some(self.codes.dir().display().to_string()),
                record: Some(unit.label.clone()),
                reason: e.to_string(),
            })?;
        Ok(row_units::outputs(written, p.end - p.start))
    }
    fn commit(&self, done: &[UnitRecord], failed: &[ErrorRecord]) -> Result<(), JobError> {
        let mut m = jobs::manifest_of_units(
            RecordKind::DecodedActions,
            shards::schema_fingerprint(&self.schema),
            done,
        )?;
        let (horizon, slots) = self.model.shape();
        let codes_attrs = &self.codes.manifest().attrs;
        let mut attr = |k: &str, v: Value| {
            m.attrs.insert(k.to_string(), v);
        };
        attr("tokenizer", json!(self.model.id()));
        attr("horizon", json!(horizon));
        attr("slots", json!(slots));
        attr(
            "slot_table",
            codes_attrs
                .get("slot_table")
                .cloned()
                .unwrap_or(Value::Null),
        );
        attr(
            "codes",
            json!({
                "path": self.codes.dir().display().to_string(),
                "manifest_xxh3": shards::xxh3_hex(
                    &serde_json::to_vec(self.codes.manifest()).unwrap_or_default()
                ),
                "rows": self.codes.len(),
            }),
        );
        attr(
            "stats",
            json!({"file": records::STATS_FILE, "xxh3": shards::xxh3_hex(&self.stats_bytes)}),
        );
        attr("decode", self.decode_attr());
        attr("failed_units", jobs::failed_units_attr(failed));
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

/// Decodes the `action_codes` dataset `codes_dir` with the model in
/// `model_dir` into the `decoded_actions` dataset `out` (job state in
/// `out/_jobs/decode`).
pub fn decode_codes(
    model_dir: &Path,
    codes_dir: &Path,
    out: &Path,
    cfg: DecodeJobConfig,
    exec: &dyn Executor,
    opts: &RunOptions,
) -> Result<JobReport, TokenizeError> {
    let model = CodeModel::open(model_dir)?;
    if matches!(model, CodeModel::Pq(_)) && (cfg.steps.is_some() || cfg.mean.is_some()) {
        return Err(TokenizeError::ConfigField {
            field: "steps".into(),
            reason: "solver steps and decode noise apply to FACT models; a PCA+PQ code decodes to one chunk".into(),
        });
    }
    std::fs::create_dir_all(out).map_err(|source| TokenizeError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    let job = DecodeJob::new(&model, model_dir, codes_dir, out, cfg)?;
    let dir = out.join(records::JOBS_DIR).join(DECODE_JOB_DIR);
    Ok(jobs::run(&job, &dir, exec, opts)?)
}
