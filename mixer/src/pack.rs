//! A stage's samples as token ids, packed into sequences of at most
//! `max_len` tokens (`packed_sequences`, job `mix.pack`).
//!
//! The trainer should spend its tokens on data, not on padding, and should
//! not tokenize on the GPU hosts. Packing is a pure function of the stream
//! position like the stream itself: each rank's slots of one step are
//! packed on their own, in slot order, next-fit (a sample opens a new
//! sequence when it does not fit the open one). So a rank reads only its
//! rows, resuming at step k is reading from step k, and units are step
//! ranges whose bytes do not depend on workers or interruptions. A sample
//! is never split: its image pads must stay with their image.
//!
//! Token-budget steps (`tokens_per_step`) regroup the same stream order
//! into steps of at most N tokens, so a step's compute is bounded by
//! tokens instead of samples while the stage keeps the stream's
//! proportions; within such a step each sample goes to the least-loaded
//! rank, which balances tokens across ranks.
//!
//! Best-fit steps (`fit = "best"`) waste least: packing within a step of
//! the stream cannot fill a sequence whose rank's samples do not add up to
//! it (8 samples of ~350 tokens on a rank of a 4096-token step pad 30%).
//! A step is instead one `max_len` sequence per rank, filled from a window
//! of the next `lookahead` stream samples: each window sample in stream
//! order goes to the sequence with the least room that still holds it
//! (ties to the lower rank), and as one is placed the next stream sample
//! joins the window; the step closes when no waiting sample fits any
//! sequence, and the ones left wait, in order, for the next step. The
//! plan is a pure function of the stream's token counts, computed whole
//! before any unit runs, so every sample is packed exactly once, ranks are
//! disjoint and resuming at any step gives the same bytes. A step's first
//! sample is always the oldest waiting one (every sequence is empty
//! then), so no sample waits behind the window for long; the stage keeps
//! the stream's proportions up to the window.

use std::path::{Path, PathBuf};

use arrow_schema::SchemaRef;
use jobs::{
    ErrorRecord, Executor, Job, JobError, JobReport, RunOptions, UnitContext, UnitFailure,
    UnitOutput, UnitRecord, UnitSpec,
};
use records::packed::{packed_batch, packed_schema, PackAttrs, PackedRow, PACK_FORMAT_VERSION};
use records::KindAttrs;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use shards::{InputFile, RecordKind, WrittenShard};

use crate::config::{FitRule, LabelRule, MixConfig, PackConfig};
use crate::source::{ImageTokens, VlmCounter};
use crate::stream::{Mixer, Sample};
use crate::MixError;

/// Job folder of the pack job inside the output dataset.
pub const PACK_JOB_DIR: &str = "pack";
/// Label of tokens without loss (PyTorch's cross-entropy default).
pub const IGNORE_INDEX: i32 = -100;

#[derive(Debug, Serialize, Deserialize)]
struct UnitPayload {
    start: u64,
    end: u64,
}

#[derive(Debug, Default, Serialize, Deserialize)]
struct UnitData {
    shards: Vec<WrittenShard>,
    packs: u64,
    samples: u64,
    tokens: u64,
}

/// The `mix.pack` job.
pub struct PackJob<'a> {
    mixer: &'a Mixer,
    cfg: &'a MixConfig,
    pack: PackConfig,
    /// Which stream positions each output step holds.
    plan: StepPlan,
    /// The mixer's: the tokenizer that counted the stream encodes it.
    counter: &'a VlmCounter,
    out: PathBuf,
    schema: SchemaRef,
    inputs: Vec<InputFile>,
}

impl<'a> PackJob<'a> {
    /// `cfg` must carry `[pack]` and `[tokens.vlm]` with `render_text`.
    pub fn new(mixer: &'a Mixer, cfg: &'a MixConfig, out: &Path) -> Result<Self, MixError> {
        let pack = cfg.pack.clone().ok_or_else(|| {
            MixError::config("pack", "add a [pack] table (max_len = ...) to pack a stage")
        })?;
        let counter = mixer.vlm().ok_or_else(|| {
            MixError::config(
                "tokens.vlm",
                "packing tokenizes: add [tokens.vlm] with the model's tokenizer",
            )
        })?;
        if !cfg.tokens.render_text {
            return Err(MixError::config(
                "tokens.render_text",
                "packing places the action tokens in the assistant turn: set it to true",
            ));
        }
        mixer.check_world(0, pack.world_size)?;
        let plan = match (pack.fit, pack.tokens_per_step) {
            (FitRule::Best, _) => StepPlan::Fit(best_fit_steps(mixer, &pack)?),
            (FitRule::Next, None) => StepPlan::Ranges(
                (0..=mixer.steps())
                    .map(|s| s * mixer.global_batch())
                    .collect(),
            ),
            (FitRule::Next, Some(n)) => StepPlan::Ranges(budget_steps(mixer, n)?),
        };
        Ok(PackJob {
            mixer,
            cfg,
            pack,
            plan,
            counter,
            out: out.to_path_buf(),
            schema: packed_schema(),
            inputs: crate::job::source_inputs(mixer)?,
        })
    }

    fn images(&self) -> Vec<ImageTokens<'_>> {
        self.mixer
            .sources()
            .iter()
            .map(|s| {
                ImageTokens::new(
                    self.cfg.source_def(&s.id),
                    self.counter.vision(),
                    s.frames.as_deref(),
                )
            })
            .collect()
    }

    /// Ids and labels of one sample, checked against the stream's count.
    fn encode(&self, s: &Sample, images: &mut ImageTokens) -> Result<(Vec<u32>, Vec<i32>), String> {
        let r = self.counter.render(&s.body, images)?;
        let e = self.counter.encoder().encode(&r, self.pack.label_newline)?;
        if e.ids.len() as u64 != s.body.tokens {
            return Err(format!(
                "encodes to {} tokens where the stream counted {}",
                e.ids.len(),
                s.body.tokens
            ));
        }
        let t = &self.cfg.tokens;
        let action =
            |id: u32| (t.action_offset..t.action_offset + t.action_count).contains(&(id as u64));
        let labels = e
            .ids
            .iter()
            .zip(&e.train)
            .map(|(&id, &train)| {
                let keep = match self.pack.labels {
                    LabelRule::Assistant => train,
                    LabelRule::Actions => action(id),
                    LabelRule::All => true,
                };
                if keep {
                    id as i32
                } else {
                    IGNORE_INDEX
                }
            })
            .collect();
        Ok((e.ids, labels))
    }

    /// The packed sequences of one rank at one step.
    fn pack_rank(
        &self,
        step: u64,
        rank: u64,
        slots: &[crate::Slot],
        images: &mut [ImageTokens],
    ) -> Result<Vec<PackedRow>, MixError> {
        let max = self.pack.max_len as usize;
        let mut packs: Vec<PackedRow> = Vec::new();
        for &at in slots {
            let s = self.mixer.sample(at)?;
            let record = |reason: String| MixError::Record {
                source_id: s.source_id.to_string(),
                path: self.mixer.sources()[at.source].path.clone(),
                row: at.row,
                reason: format!("stream sample {} ({}): {reason}", at.index, s.body.id),
            };
            let (ids, labels) = self.encode(&s, &mut images[at.source]).map_err(record)?;
            let n = ids.len();
            if n > max {
                return Err(record(format!(
                    "{n} tokens do not fit pack.max_len {max}; raise max_len"
                )));
            }
            if packs.last().is_none_or(|p| p.input_ids.len() + n > max) {
                packs.push(PackedRow {
                    step,
                    rank: rank as u32,
                    pack: packs.len() as u32,
                    ..Default::default()
                });
            }
            let p = packs.last_mut().expect("just pushed");
            p.input_ids.extend(ids);
            p.labels.extend(labels);
            p.position_ids.extend(0..n as u32);
            p.seq_lens.push(n as u32);
            p.sample_index.push(at.index);
        }
        Ok(packs)
    }

    /// The slot of stream position `p`, its stream step's slots computed
    /// once while consecutive positions fall in it.
    fn slot_at(&self, p: u64, cached: &mut Option<(u64, Vec<crate::Slot>)>) -> crate::Slot {
        let b = self.mixer.global_batch();
        let step = p / b;
        if cached.as_ref().is_none_or(|c| c.0 != step) {
            *cached = Some((step, self.mixer.step_slots(step)));
        }
        cached.as_ref().expect("cached").1[(p % b) as usize]
    }

    /// The slots of stream positions `lo..hi`, split over the ranks: the
    /// stream's slot ranges per step, or, with a token budget, each sample
    /// to the rank with the fewest tokens so far (ties to the lower rank).
    fn ranks(&self, lo: u64, hi: u64) -> Vec<Vec<crate::Slot>> {
        let w = self.pack.world_size as usize;
        let mut ranks = vec![Vec::new(); w];
        let mut load = vec![0u64; w];
        let b = self.mixer.global_batch();
        let mut cached = None;
        for p in lo..hi {
            let at = self.slot_at(p, &mut cached);
            let r = match self.pack.tokens_per_step {
                None => (p % b) as usize / (b as usize / w),
                Some(_) => (0..w).min_by_key(|&r| (load[r], r)).expect("w >= 1"),
            };
            load[r] += self.mixer.tokens_of(at);
            ranks[r].push(at);
        }
        ranks
    }

    fn run_range(&self, unit: u32, start: u64, end: u64) -> Result<UnitData, MixError> {
        let mut w = jobs::unit_shard_writer(
            &self.out,
            unit,
            self.schema.clone(),
            self.cfg.shards.clone(),
        )?;
        let mut images = self.images();
        let mut d = UnitData::default();
        let mut cached = None;
        for step in start..end {
            let parts = match &self.plan {
                StepPlan::Ranges(starts) => {
                    let (lo, hi) = (starts[step as usize], starts[step as usize + 1]);
                    self.ranks(lo, hi)
                }
                StepPlan::Fit(steps) => steps[step as usize]
                    .iter()
                    .map(|rank| rank.iter().map(|&p| self.slot_at(p, &mut cached)).collect())
                    .collect(),
            };
            let mut rows = Vec::new();
            for (rank, part) in parts.iter().enumerate() {
                rows.extend(self.pack_rank(step, rank as u64, part, &mut images)?);
            }
            d.packs += rows.len() as u64;
            d.samples += parts.iter().map(|r| r.len() as u64).sum::<u64>();
            d.tokens += rows.iter().map(|r| r.input_ids.len() as u64).sum::<u64>();
            w.write(&packed_batch(&rows))?;
        }
        d.shards = w.finish()?;
        Ok(d)
    }

    fn steps(&self) -> u64 {
        match &self.plan {
            StepPlan::Ranges(starts) => starts.len() as u64 - 1,
            StepPlan::Fit(steps) => steps.len() as u64,
        }
    }

    /// Stream samples in output steps `s..e`.
    fn samples_in(&self, s: u64, e: u64) -> u64 {
        match &self.plan {
            StepPlan::Ranges(starts) => starts[e as usize] - starts[s as usize],
            StepPlan::Fit(steps) => steps[s as usize..e as usize]
                .iter()
                .flatten()
                .map(|r| r.len() as u64)
                .sum(),
        }
    }

    fn batching(&self) -> Value {
        match (self.pack.fit, self.pack.tokens_per_step) {
            (FitRule::Best, _) => json!({"mode": "best_fit", "lookahead": self.pack.lookahead}),
            (FitRule::Next, None) => {
                json!({"mode": "samples", "samples_per_step": self.mixer.global_batch()})
            }
            (FitRule::Next, Some(n)) => json!({"mode": "tokens", "tokens_per_step": n}),
        }
    }
}

/// The stream positions of each output step.
enum StepPlan {
    /// Consecutive positions: the start of every step, and the end.
    Ranges(Vec<u64>),
    /// Per step, per rank, the positions of its one sequence in placement order.
    Fit(Vec<Vec<Vec<u64>>>),
}

/// The best-fit plan (module docs): per step, per rank, positions.
fn best_fit_steps(mixer: &Mixer, pack: &PackConfig) -> Result<Vec<Vec<Vec<u64>>>, MixError> {
    let (w, max, look) = (
        pack.world_size as usize,
        pack.max_len,
        pack.lookahead as usize,
    );
    let mut stream = (0..mixer.steps()).flat_map(|step| mixer.step_slots(step));
    let mut pull = || -> Result<Option<(u64, u64)>, MixError> {
        let Some(at) = stream.next() else {
            return Ok(None);
        };
        let t = mixer.tokens_of(at);
        if t > max {
            let s = mixer.sample(at)?;
            return Err(MixError::config(
                "pack.max_len",
                format!(
                    "{max} is below stream sample {} ({} of source `{}`, {t} tokens)",
                    at.index, s.body.id, s.source_id
                ),
            ));
        }
        Ok(Some((at.index, t)))
    };
    let mut waiting: std::collections::VecDeque<(u64, u64)> = Default::default();
    let mut steps = Vec::new();
    loop {
        while waiting.len() < look {
            match pull()? {
                Some(x) => waiting.push_back(x),
                None => break,
            }
        }
        if waiting.is_empty() {
            return Ok(steps);
        }
        let mut room = vec![max; w];
        let mut ranks = vec![Vec::new(); w];
        let mut kept = std::collections::VecDeque::new();
        while let Some((p, t)) = waiting.pop_front() {
            let best = (0..w)
                .filter(|&r| room[r] >= t)
                .min_by_key(|&r| (room[r], r));
            match best {
                Some(r) => {
                    room[r] -= t;
                    ranks[r].push(p);
                    if waiting.len() + kept.len() < look {
                        if let Some(x) = pull()? {
                            waiting.push_back(x);
                        }
                    }
                }
                None => kept.push_back((p, t)),
            }
        }
        waiting = kept;
        steps.push(ranks);
    }
}

/// Step starts of token-budget batches: consecutive stream samples while
/// their tokens fit `budget`.
fn budget_steps(mixer: &Mixer, budget: u64) -> Result<Vec<u64>, MixError> {
    let mut starts = vec![0u64];
    let mut used = 0u64;
    for step in 0..mixer.steps() {
        for at in mixer.step_slots(step) {
            let t = mixer.tokens_of(at);
            if t > budget {
                let s = mixer.sample(at)?;
                return Err(MixError::config(
                    "pack.tokens_per_step",
                    format!(
                        "{budget} is below stream sample {} ({} of source `{}`, {t} tokens)",
                        at.index, s.body.id, s.source_id
                    ),
                ));
            }
            if used + t > budget {
                starts.push(at.index);
                used = 0;
            }
            used += t;
        }
    }
    starts.push(mixer.len());
    Ok(starts)
}

impl Job for PackJob<'_> {
    fn kind(&self) -> &str {
        "mix.pack"
    }
    fn config(&self) -> Value {
        json!({
            "stream": self.mixer.description(),
            "stream_hash": self.mixer.config_hash(),
            "pack": self.pack,
            "tokenizer_xxh3": self.counter.tokenizer_xxh3,
            "steps_per_unit": self.cfg.steps_per_unit,
            "shards": self.cfg.shards,
            "schema": shards::schema_fingerprint(&self.schema),
        })
    }
    fn output_root(&self) -> PathBuf {
        self.out.clone()
    }
    fn plan(&self) -> Result<Vec<UnitSpec>, JobError> {
        let per = self.cfg.steps_per_unit;
        let steps = self.steps();
        Ok((0..steps.div_ceil(per))
            .map(|k| {
                let (s, e) = (k * per, ((k + 1) * per).min(steps));
                UnitSpec {
                    id: k as u32,
                    label: format!("steps {s}-{}", e - 1),
                    weight: self.samples_in(s, e),
                    payload: serde_json::to_value(UnitPayload { start: s, end: e })
                        .expect("payload serializes"),
                }
            })
            .collect())
    }
    fn run_unit(&self, unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutput, UnitFailure> {
        let p: UnitPayload = unit.payload_as()?;
        let d = self
            .run_range(unit.id, p.start, p.end)
            .map_err(|e| UnitFailure {
                file: None,
                record: Some(unit.label.clone()),
                reason: e.to_string(),
            })?;
        ctx.add_items(d.samples);
        let (shards, rows) = (d.shards.clone(), d.packs);
        let data = serde_json::to_value(&d).expect("unit data serializes");
        Ok(jobs::shard_unit_output(&shards, rows, d.samples, data))
    }
    fn commit(&self, done: &[UnitRecord], failed: &[ErrorRecord]) -> Result<(), JobError> {
        let mut m = jobs::manifest_of_units(
            RecordKind::PackedSequences,
            shards::schema_fingerprint(&self.schema),
            done,
        )?;
        let mut t = UnitData::default();
        for u in done {
            let d: UnitData = serde_json::from_value(u.output.data.clone())
                .map_err(|e| JobError::Commit(format!("unit {}: data: {e}", u.unit)))?;
            t.packs += d.packs;
            t.samples += d.samples;
            t.tokens += d.tokens;
        }
        let capacity = (t.packs * self.pack.max_len).max(1) as f64;
        PackAttrs {
            pack_format: PACK_FORMAT_VERSION,
            stage: self.mixer.stage(),
            stream_hash: self.mixer.config_hash().to_string(),
            global_batch: self.mixer.global_batch(),
            batching: self.batching(),
            steps: self.steps(),
            world_size: self.pack.world_size,
            max_len: self.pack.max_len,
            labels: serde_json::to_value(self.pack.labels)
                .ok()
                .and_then(|v| v.as_str().map(String::from))
                .unwrap_or_default(),
            label_newline: self.pack.label_newline,
            ignore_index: IGNORE_INDEX,
            tokenizer_xxh3: self.counter.tokenizer_xxh3.clone(),
            vocab_size: self.counter.vocab_size,
            packs: t.packs,
            samples: t.samples,
            tokens: t.tokens,
            padding_fraction: 1.0 - t.tokens as f64 / capacity,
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

/// Packs stage `mixer` of `cfg` into `out` (job state in `out/_jobs/pack`).
pub fn write_packed(
    mixer: &Mixer,
    cfg: &MixConfig,
    out: &Path,
    exec: &dyn Executor,
    run: &RunOptions,
) -> Result<JobReport, MixError> {
    crate::job::prepare_output(mixer, out, "packed dataset")?;
    let job = PackJob::new(mixer, cfg, out)?;
    let dir = out.join(records::JOBS_DIR).join(PACK_JOB_DIR);
    Ok(jobs::run(&job, &dir, exec, run)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stream::tests::fake;

    /// Two sources of 4-token and 1-token samples, equal weights, batches
    /// of 4: the stream's token counts are 4, 1, 4, 1, ... (the layout puts
    /// a's m-th sample before b's at equal keys).
    fn mixer() -> Mixer {
        let text = "global_batch = 4\n[[sources]]\nid = \"a\"\npath = \"a\"\n[[sources]]\nid = \"b\"\npath = \"b\"\n\
                    [[stage]]\nid = 1\nsteps = 2\n[[stage.sources]]\nsource = \"a\"\nweight = 1\n[[stage.sources]]\nsource = \"b\"\nweight = 1\n";
        let cfg = MixConfig::from_toml(text, Path::new("t.toml"), Path::new(".")).unwrap();
        Mixer::with_sources(&cfg, 1, vec![fake("a", 4, 4), fake("b", 4, 1)]).unwrap()
    }

    fn pack(world_size: u64, max_len: u64, lookahead: u64) -> PackConfig {
        PackConfig {
            max_len,
            world_size,
            labels: LabelRule::Assistant,
            label_newline: false,
            tokens_per_step: None,
            fit: FitRule::Best,
            lookahead,
        }
    }

    #[test]
    fn best_fit_plans_are_the_hand_computed_ones() {
        let m = mixer();
        let tokens: Vec<u64> = (0..8).map(|p| m.tokens_of(m.slot(p).unwrap())).collect();
        assert_eq!(tokens, [4, 1, 4, 1, 4, 1, 4, 1]);
        // One rank of 6, window 3. Step 0: 0 (room 2), 1 (room 1), 2 waits,
        // 3 (room 0) joins and fits, 4 and 5 wait. Step 1 starts with the
        // oldest, 2 (room 2), 4 waits, 5 (1), 6 waits, 7 (0). Then 4, then 6.
        let plan = best_fit_steps(&m, &pack(1, 6, 3)).unwrap();
        assert_eq!(
            plan,
            vec![
                vec![vec![0, 1, 3]],
                vec![vec![2, 5, 7]],
                vec![vec![4]],
                vec![vec![6]]
            ]
        );
        // Two ranks of 5, window 2: equal room goes to the lower rank, then
        // the least room that holds a sample.
        let plan = best_fit_steps(&m, &pack(2, 5, 2)).unwrap();
        assert_eq!(
            plan,
            vec![vec![vec![0, 1], vec![2, 3]], vec![vec![4, 5], vec![6, 7]]]
        );
        // A sample longer than a sequence is refused, naming it.
        let e = best_fit_steps(&m, &pack(1, 3, 2)).unwrap_err();
        assert!(e.to_string().contains("4 tokens"), "{e}");
    }
}
