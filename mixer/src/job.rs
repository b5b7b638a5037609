//! Writing a stage's stream as a `mixed_samples` shard dataset, as a
//! resumable job (`mix.stream`) whose units are ranges of steps.
//!
//! A unit's rows are a pure function of its step range (the stream is a
//! function of position), units publish their own shards, and the commit
//! lists them in unit order: the dataset bytes do not depend on `--workers`
//! or on interruptions.

use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use arrow_schema::SchemaRef;
use jobs::{
    ErrorRecord, Executor, Job, JobError, JobReport, RunOptions, UnitContext, UnitFailure,
    UnitOutput, UnitRecord, UnitSpec,
};
use records::mixed::{mixed_batch, mixed_schema, MixAttrs, MixedRow, MIX_FORMAT_VERSION};
use records::KindAttrs;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use shards::{InputFile, RecordKind, ShardLimits, WrittenShard};

use crate::config::TokenConfig;
use crate::stream::{Mixer, Sample, CURSOR_FORMAT, CURSOR_VERSION};
use crate::MixError;

/// Job folder of the mix job inside the output dataset.
pub const MIX_JOB_DIR: &str = "mix";
/// One record batch of samples in stream order (the layout is
/// `records::mixed`).
pub fn samples_batch(samples: &[Sample], plan_only: bool) -> RecordBatch {
    let rows: Vec<MixedRow> = samples
        .iter()
        .map(|s| MixedRow {
            index: s.at.index,
            step: s.at.step,
            slot: s.at.slot as u32,
            source: s.source_id,
            source_row: s.at.row,
            epoch: s.at.epoch,
            body: &s.body,
        })
        .collect();
    mixed_batch(&rows, plan_only)
}

/// The sources' manifests, for provenance (sorted by path).
pub(crate) fn source_inputs(mixer: &Mixer) -> Result<Vec<InputFile>, MixError> {
    let mut inputs = Vec::new();
    for s in mixer.sources() {
        let (bytes, xxh3) = shards::fsio::file_xxh3(&s.path.join(shards::MANIFEST_FILE))?;
        inputs.push(InputFile {
            path: format!("{}/{}", s.id, shards::MANIFEST_FILE),
            bytes,
            xxh3,
        });
        if let Some(f) = &s.frames {
            let (bytes, xxh3) = shards::fsio::file_xxh3(&f.path().join(shards::MANIFEST_FILE))?;
            inputs.push(InputFile {
                path: format!("{}/images/{}", s.id, shards::MANIFEST_FILE),
                bytes,
                xxh3,
            });
        }
    }
    inputs.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(inputs)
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
        let inputs = source_inputs(mixer)?;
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
        let mut w = jobs::unit_shard_writer(
            &self.out,
            unit,
            self.schema.clone(),
            self.opts.shards.clone(),
        )?;
        let mut rows = 0u64;
        let block = (self.opts.shards.row_group_rows as u64 / self.mixer.global_batch()).max(1);
        let mut s = start;
        while s < end {
            let e = (s + block).min(end);
            let slots: Vec<crate::Slot> = (s..e).flat_map(|st| self.mixer.step_slots(st)).collect();
            let samples: Vec<Sample> = match self.opts.plan_only {
                true => slots.iter().map(|&at| self.mixer.position(at)).collect(),
                false => self.mixer.samples(&slots)?,
            };
            rows += samples.len() as u64;
            w.write(&samples_batch(&samples, self.opts.plan_only))?;
            s = e;
        }
        Ok((w.finish()?, rows))
    }

    /// How `tokens` was counted (FORMAT.md, `mixed_samples`).
    fn token_rule(&self, t: &TokenConfig) -> Value {
        crate::source::token_rule(t, self.mixer.vlm())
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
        let p: UnitPayload = unit.payload_as()?;
        let (written, rows) = self
            .run_range(unit.id, p.start, p.end)
            .map_err(|e| UnitFailure {
                file: None,
                record: Some(unit.label.clone()),
                reason: e.to_string(),
            })?;
        ctx.add_items(rows);
        let data = serde_json::to_value(UnitData {
            shards: written.clone(),
        })
        .expect("unit data serializes");
        Ok(jobs::shard_unit_output(&written, rows, rows, data))
    }
    fn commit(&self, done: &[UnitRecord], failed: &[ErrorRecord]) -> Result<(), JobError> {
        let mut m = jobs::manifest_of_units(
            RecordKind::MixedSamples,
            shards::schema_fingerprint(&self.schema),
            done,
        )?;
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
        MixAttrs {
            mix_format: MIX_FORMAT_VERSION,
            stage: mx.stage(),
            seed: mx.seed(),
            global_batch: mx.global_batch(),
            steps: mx.steps(),
            start_step: self.opts.start_step,
            plan_only: self.opts.plan_only,
            stream_hash: mx.config_hash().to_string(),
            weight_by: json!(mx.weight_by()),
            sources,
            quotas: mx.quota_summary(),
            token_mapping: self.token_mapping(),
            token_rule: self.token_rule(t),
            cursor: json!({
                "format": CURSOR_FORMAT,
                "version": CURSOR_VERSION,
                "fields": ["format", "version", "stage", "step", "epochs", "config_hash"],
                "config_hash": mx.config_hash(),
                "position": "index = step * global_batch + slot; rank r of W reads slots [r*B/W, (r+1)*B/W)",
            }),
            failed_units: jobs::failed_units_attr(failed),
        }
        .write_into(&mut m);
        m.provenance = jobs::provenance(&self.config(), self.inputs.clone());
        m.store(&self.out)?;
        Ok(())
    }
    fn clear_outputs(&self) -> Result<(), JobError> {
        jobs::clear_shard_dataset(&self.out)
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
    prepare_output(mixer, out, "stream")?;
    let job = MixJob::new(mixer, out, opts)?;
    let dir = out.join(records::JOBS_DIR).join(MIX_JOB_DIR);
    Ok(jobs::run(&job, &dir, exec, run)?)
}

/// Creates `out`, refusing a source folder of `mixer` (a job clears its
/// output's shards before writing; `what` names the output in the error).
pub(crate) fn prepare_output(mixer: &Mixer, out: &Path, what: &str) -> Result<(), MixError> {
    for s in mixer.sources() {
        if let (Ok(a), Ok(b)) = (s.path.canonicalize(), out.canonicalize()) {
            if a == b {
                return Err(MixError::Invalid(format!(
                    "{}: the {what} must not be written into source `{}`",
                    out.display(),
                    s.id
                )));
            }
        }
    }
    std::fs::create_dir_all(out).map_err(|e| MixError::Io {
        path: out.to_path_buf(),
        source: e,
    })
}
