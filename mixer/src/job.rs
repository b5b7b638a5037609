//! Writing a stage's stream as a `mixed_samples` shard dataset, as a
//! resumable job (`mix.stream`) whose units are ranges of steps.
//!
//! A unit's rows are a pure function of its step range (the stream is a
//! function of position), units publish their own shards, and the commit
//! lists them in unit order: the dataset bytes do not depend on `--workers`
//! or on interruptions.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    ArrayRef, Float64Array, Int64Array, ListArray, RecordBatch, StringArray, StructArray,
    UInt32Array, UInt64Array,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use jobs::{
    ErrorRecord, Executor, Job, JobError, JobReport, OutputFile, RunOptions, UnitContext,
    UnitFailure, UnitOutput, UnitRecord, UnitSpec,
};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use shards::{InputFile, Manifest, RecordKind, ShardLimits, ShardWriter, WrittenShard};

use crate::stream::{Mixer, Sample, CURSOR_FORMAT, CURSOR_VERSION};
use crate::MixError;

/// Job folder of the mix job inside the output dataset.
pub const MIX_JOB_DIR: &str = "mix";
/// Version of the `mixed_samples` record layout (manifest `attrs.mix_format`).
pub const MIX_FORMAT_VERSION: u32 = 1;

fn turn_fields() -> Fields {
    Fields::from(vec![
        Field::new("role", DataType::Utf8, false),
        Field::new("text", DataType::Utf8, false),
    ])
}

fn obs_fields() -> Fields {
    Fields::from(vec![
        Field::new("kind", DataType::Utf8, false),
        Field::new("camera", DataType::Utf8, true),
        Field::new("path", DataType::Utf8, false),
        Field::new("frame_index", DataType::Int64, true),
        Field::new("timestamp", DataType::Float64, true),
    ])
}

fn list_of(dt: DataType, nullable: bool) -> DataType {
    DataType::List(Arc::new(Field::new("item", dt, nullable)))
}

fn position_fields() -> Vec<Field> {
    vec![
        Field::new("index", DataType::UInt64, false),
        Field::new("step", DataType::UInt64, false),
        Field::new("slot", DataType::UInt32, false),
        Field::new("source", DataType::Utf8, false),
        Field::new("source_row", DataType::UInt64, false),
        Field::new("epoch", DataType::UInt64, false),
    ]
}

/// The `mixed_samples` schema; `plan_only` keeps just the ordering columns.
pub fn mixed_schema(plan_only: bool) -> SchemaRef {
    let mut f = position_fields();
    if !plan_only {
        f.extend([
            Field::new("category", DataType::Utf8, false),
            Field::new("sample_id", DataType::Utf8, false),
            Field::new(
                "conversation",
                list_of(DataType::Struct(turn_fields()), true),
                false,
            ),
            Field::new(
                "observations",
                list_of(DataType::Struct(obs_fields()), true),
                false,
            ),
            Field::new("action_ids", list_of(DataType::UInt32, false), false),
            Field::new("tokens", DataType::UInt64, false),
        ]);
    }
    Arc::new(Schema::new(f))
}

fn strings<'a>(v: impl Iterator<Item = &'a str>) -> ArrayRef {
    Arc::new(StringArray::from_iter_values(v))
}

fn list(values: ArrayRef, lengths: impl Iterator<Item = usize>, item: Field) -> ArrayRef {
    Arc::new(ListArray::new(
        Arc::new(item),
        OffsetBuffer::from_lengths(lengths),
        values,
        None,
    ))
}

/// One record batch of samples in stream order.
pub fn samples_batch(samples: &[Sample], plan_only: bool) -> Result<RecordBatch, MixError> {
    let schema = mixed_schema(plan_only);
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(
            samples.iter().map(|s| s.at.index),
        )),
        Arc::new(UInt64Array::from_iter_values(
            samples.iter().map(|s| s.at.step),
        )),
        Arc::new(UInt32Array::from_iter_values(
            samples.iter().map(|s| s.at.slot as u32),
        )),
        strings(samples.iter().map(|s| s.source_id)),
        Arc::new(UInt64Array::from_iter_values(
            samples.iter().map(|s| s.at.row),
        )),
        Arc::new(UInt64Array::from_iter_values(
            samples.iter().map(|s| s.at.epoch),
        )),
    ];
    if !plan_only {
        cols.push(strings(samples.iter().map(|s| s.body.category.as_str())));
        cols.push(strings(samples.iter().map(|s| s.body.id.as_str())));
        let turns = samples.iter().flat_map(|s| s.body.conversation.iter());
        let roles = strings(turns.clone().map(|t| t.0.as_str()));
        let texts = strings(turns.map(|t| t.1.as_str()));
        let st = StructArray::new(turn_fields(), vec![roles, texts], None);
        cols.push(list(
            Arc::new(st),
            samples.iter().map(|s| s.body.conversation.len()),
            Field::new("item", DataType::Struct(turn_fields()), true),
        ));
        let obs: Vec<_> = samples
            .iter()
            .flat_map(|s| s.body.observations.iter())
            .collect();
        let st = StructArray::new(
            obs_fields(),
            vec![
                strings(obs.iter().map(|o| o.kind)),
                Arc::new(StringArray::from(
                    obs.iter().map(|o| o.camera.as_deref()).collect::<Vec<_>>(),
                )),
                strings(obs.iter().map(|o| o.path.as_str())),
                Arc::new(Int64Array::from(
                    obs.iter().map(|o| o.frame_index).collect::<Vec<_>>(),
                )),
                Arc::new(Float64Array::from(
                    obs.iter().map(|o| o.timestamp).collect::<Vec<_>>(),
                )),
            ],
            None,
        );
        cols.push(list(
            Arc::new(st),
            samples.iter().map(|s| s.body.observations.len()),
            Field::new("item", DataType::Struct(obs_fields()), true),
        ));
        let ids = UInt32Array::from_iter_values(
            samples
                .iter()
                .flat_map(|s| s.body.action_ids.iter().copied()),
        );
        cols.push(list(
            Arc::new(ids),
            samples.iter().map(|s| s.body.action_ids.len()),
            Field::new("item", DataType::UInt32, false),
        ));
        cols.push(Arc::new(UInt64Array::from_iter_values(
            samples.iter().map(|s| s.body.tokens),
        )));
    }
    RecordBatch::try_new(schema, cols)
        .map_err(|e| MixError::Invalid(format!("building a mixed_samples batch: {e}")))
}

/// Settings of a stream write that do not change the stream itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WriteOptions {
    /// Write only the ordering columns (lazily materialized streams).
    pub plan_only: bool,
    /// First step written (a resumed tail); 0 for the whole stage.
    pub start_step: u64,
    pub steps_per_unit: u64,
    pub shards: ShardLimits,
}

#[derive(Debug, Serialize, Deserialize)]
struct UnitPayload {
    start: u64,
    end: u64,
}

#[derive(Debug, Serialize, Deserialize)]
struct UnitData {
    shards: Vec<WrittenShard>,
}

/// The `mix.stream` job.
pub struct MixJob<'a> {
    mixer: &'a Mixer,
    out: PathBuf,
    opts: WriteOptions,
    schema: SchemaRef,
    inputs: Vec<InputFile>,
}

impl<'a> MixJob<'a> {
    pub fn new(mixer: &'a Mixer, out: &Path, opts: WriteOptions) -> Result<Self, MixError> {
        if opts.steps_per_unit == 0 {
            return Err(MixError::config("steps_per_unit", "must be >= 1"));
        }
        opts.shards
            .validate()
            .map_err(|r| MixError::config("shards", r))?;
        if opts.start_step > mixer.steps() {
            return Err(MixError::Invalid(format!(
                "start step {} is past the stage's {} steps",
                opts.start_step,
                mixer.steps()
            )));
        }
        let mut inputs = Vec::new();
        for s in mixer.sources() {
            let (bytes, xxh3) = shards::fsio::file_xxh3(&s.path.join(shards::MANIFEST_FILE))?;
            inputs.push(InputFile {
                path: format!("{}/{}", s.id, shards::MANIFEST_FILE),
                bytes,
                xxh3,
            });
        }
        inputs.sort_by(|a, b| a.path.cmp(&b.path));
        Ok(MixJob {
            mixer,
            out: out.to_path_buf(),
            schema: mixed_schema(opts.plan_only),
            opts,
            inputs,
        })
    }

    fn run_range(
        &self,
        unit: u32,
        start: u64,
        end: u64,
    ) -> Result<(Vec<WrittenShard>, u64), MixError> {
        let prefix = format!("u{unit:06}");
        shards::fsio::remove_shards_with_prefix(&self.out, &prefix)?;
        let mut w = ShardWriter::new(
            &self.out,
            &prefix,
            self.schema.clone(),
            self.opts.shards.clone(),
        )?;
        let mut rows = 0u64;
        let block = (self.opts.shards.row_group_rows as u64 / self.mixer.global_batch()).max(1);
        let mut s = start;
        while s < end {
            let e = (s + block).min(end);
            let samples: Vec<Sample> = (s..e)
                .flat_map(|st| {
                    self.mixer
                        .step_slots(st)
                        .into_iter()
                        .map(|at| self.mixer.sample(at))
                })
                .collect();
            rows += samples.len() as u64;
            w.write(&samples_batch(&samples, self.opts.plan_only)?)?;
            s = e;
        }
        Ok((w.finish()?, rows))
    }

    fn token_mapping(&self) -> Value {
        let t = self.mixer.tokens();
        let action: Vec<Value> = self
            .mixer
            .sources()
            .iter()
            .filter_map(|s| {
                s.action.as_ref().map(|a| {
                    json!({"source": s.id, "tokenizer": a.tokenizer, "code_len": a.code_len,
                           "code_vocab": a.code_vocab, "chunks": a.chunks_path})
                })
            })
            .collect();
        json!({
            "action_offset": t.action_offset,
            "action_count": t.action_count,
            "id_rule": "vlm_id = action_offset + code",
            "text_rule": if t.render_text { "<act_{code}> per token in the assistant turn" } else { "none (ids only)" },
            "action_sources": action,
        })
    }
}

impl Job for MixJob<'_> {
    fn kind(&self) -> &str {
        "mix.stream"
    }
    fn config(&self) -> Value {
        json!({
            "stream": self.mixer.description(),
            "stream_hash": self.mixer.config_hash(),
            "write": self.opts,
            "schema": shards::schema_fingerprint(&self.schema),
        })
    }
    fn output_root(&self) -> PathBuf {
        self.out.clone()
    }
    fn plan(&self) -> Result<Vec<UnitSpec>, JobError> {
        let per = self.opts.steps_per_unit;
        let mut units = Vec::new();
        let mut s = self.opts.start_step;
        while s < self.mixer.steps() {
            // Unit boundaries sit on multiples of steps_per_unit, so a tail
            // written from a cursor shares its later units with a full run.
            let e = ((s / per + 1) * per).min(self.mixer.steps());
            units.push(UnitSpec {
                id: units.len() as u32,
                label: format!("steps {s}-{}", e - 1),
                weight: (e - s) * self.mixer.global_batch(),
                payload: serde_json::to_value(UnitPayload { start: s, end: e })
                    .expect("payload serializes"),
            });
            s = e;
        }
        Ok(units)
    }
    fn run_unit(&self, unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutput, UnitFailure> {
        let p: UnitPayload = serde_json::from_value(unit.payload.clone())
            .map_err(|e| UnitFailure::new(format!("bad unit payload: {e}")))?;
        let (written, rows) = self
            .run_range(unit.id, p.start, p.end)
            .map_err(|e| UnitFailure {
                file: None,
                record: Some(unit.label.clone()),
                reason: e.to_string(),
            })?;
        ctx.add_items(rows);
        Ok(UnitOutput {
            files: written
                .iter()
                .map(|w| OutputFile {
                    path: w.file.clone(),
                    bytes: w.bytes,
                    xxh3: w.xxh3.clone(),
                })
                .collect(),
            rows,
            items: rows,
            data: serde_json::to_value(UnitData { shards: written }).expect("unit data serializes"),
        })
    }
    fn commit(&self, done: &[UnitRecord], failed: &[ErrorRecord]) -> Result<(), JobError> {
        let mut m = Manifest::new(
            RecordKind::MixedSamples,
            shards::schema_fingerprint(&self.schema),
        );
        for d in done {
            let data: UnitData = serde_json::from_value(d.output.data.clone())
                .map_err(|e| JobError::Commit(format!("unit {}: {e}", d.unit)))?;
            for s in data.shards {
                m.push_shard(s.file, s.rows, s.bytes, s.xxh3);
            }
        }
        let mx = self.mixer;
        let sources: Vec<Value> = mx
            .sources()
            .iter()
            .zip(mx.plans())
            .map(|(s, p)| {
                json!({
                    "id": s.id,
                    "kind": s.kind.to_string(),
                    "path": s.path.display().to_string(),
                    "manifest_xxh3": s.manifest_xxh3,
                    "rows": s.len(),
                    "rule": p.rule,
                    "fraction": p.fraction,
                    "mean_tokens": s.mean_tokens(),
                })
            })
            .collect();
        let t = mx.tokens();
        let mut attr = |k: &str, v: Value| {
            m.attrs.insert(k.to_string(), v);
        };
        attr("mix_format", json!(MIX_FORMAT_VERSION));
        attr("stage", json!(mx.stage()));
        attr("seed", json!(mx.seed()));
        attr("global_batch", json!(mx.global_batch()));
        attr("steps", json!(mx.steps()));
        attr("start_step", json!(self.opts.start_step));
        attr("plan_only", json!(self.opts.plan_only));
        attr("stream_hash", json!(mx.config_hash()));
        attr("weight_by", json!(mx.weight_by()));
        attr("sources", Value::Array(sources));
        attr("quotas", Value::Array(mx.quota_summary()));
        attr("token_mapping", self.token_mapping());
        attr(
            "token_rule",
            json!({
                "text": format!("ceil(chars / {})", t.chars_per_token),
                "image_tokens": t.image_tokens,
                "action": "code_len per action sample",
            }),
        );
        attr(
            "cursor",
            json!({
                "format": CURSOR_FORMAT,
                "version": CURSOR_VERSION,
                "fields": ["format", "version", "stage", "step", "epochs", "config_hash"],
                "config_hash": mx.config_hash(),
                "position": "index = step * global_batch + slot; rank r of W reads slots [r*B/W, (r+1)*B/W)",
            }),
        );
        attr("failed_units", jobs::failed_units_attr(failed));
        m.provenance = jobs::provenance(&self.config(), self.inputs.clone());
        m.store(&self.out)?;
        Ok(())
    }
    fn clear_outputs(&self) -> Result<(), JobError> {
        jobs::remove_if_exists(&self.out.join(shards::MANIFEST_FILE))?;
        Ok(shards::fsio::remove_shards_with_prefix(&self.out, "u")?)
    }
}

/// Writes `mixer`'s stream (from `opts.start_step`) into `out` (job state in
/// `out/_jobs/mix`).
pub fn write_stream(
    mixer: &Mixer,
    out: &Path,
    opts: WriteOptions,
    exec: &dyn Executor,
    run: &RunOptions,
) -> Result<JobReport, MixError> {
    for s in mixer.sources() {
        if let (Ok(a), Ok(b)) = (s.path.canonicalize(), out.canonicalize()) {
            if a == b {
                return Err(MixError::Invalid(format!(
                    "{}: the stream must not be written into source `{}`",
                    out.display(),
                    s.id
                )));
            }
        }
    }
    std::fs::create_dir_all(out).map_err(|e| MixError::Io {
        path: out.to_path_buf(),
        source: e,
    })?;
    let job = MixJob::new(mixer, out, opts)?;
    let dir = out.join(ingest::JOBS_DIR).join(MIX_JOB_DIR);
    Ok(jobs::run(&job, &dir, exec, run)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_text_is_the_documented_one() {
        let doc = "index:u64;step:u64;slot:u32;source:utf8;source_row:u64;epoch:u64;category:utf8;sample_id:utf8;conversation:list<item:struct<role:utf8,text:utf8>?>;observations:list<item:struct<kind:utf8,camera:utf8?,path:utf8,frame_index:i64?,timestamp:f64?>?>;action_ids:list<item:u32>;tokens:u64";
        assert_eq!(
            shards::schema_fingerprint(&mixed_schema(false)),
            format!("xxh3:{}", shards::xxh3_hex(doc.as_bytes()))
        );
        let plan = "index:u64;step:u64;slot:u32;source:utf8;source_row:u64;epoch:u64";
        assert_eq!(
            shards::schema_fingerprint(&mixed_schema(true)),
            format!("xxh3:{}", shards::xxh3_hex(plan.as_bytes()))
        );
    }
}
