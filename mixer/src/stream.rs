//! The stream: which sample sits at every global position of a stage.
//!
//! Position `p` = `step * B + slot`. The step's per-source counts come from
//! the quota table, the slot's source and its rank among that source's
//! slots from the batch layout, the source's draw number from the table's
//! cumulative counts, and the row from the source's keyed permutation of the
//! draw's epoch. Every piece is a pure function of the config and `p`, so
//! any rank can start at any step without replaying anything, and the same
//! config always yields the same stream.

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::config::{MixConfig, Rule, StageConfig, TokenConfig, WeightBy};
use crate::quota::{batch_layout, largest_remainder, QuotaTable, ONE};
use crate::source::{load_counted, LoadedSource, SampleBody, VlmCounter};
use crate::MixError;
use records::perm::{epoch_key, FeistelPermutation};

pub const CURSOR_FORMAT: &str = "vla-mix-cursor";
pub const CURSOR_VERSION: u32 = 1;

/// Where a trainer is in a stage. Enough to resume: the stream from `step`
/// on is a function of the config, which `config_hash` pins.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cursor {
    pub format: String,
    pub version: u32,
    pub stage: u32,
    /// Next step to train on.
    pub step: u64,
    /// Epoch of each source at `step` (its next draw / its rows).
    pub epochs: BTreeMap<String, u64>,
    pub config_hash: String,
}

impl Cursor {
    pub fn load(path: &std::path::Path) -> Result<Self, MixError> {
        let text = std::fs::read(path).map_err(|e| MixError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        serde_json::from_slice(&text).map_err(|e| MixError::Cursor {
            path: path.display().to_string(),
            reason: format!("not a {CURSOR_FORMAT} file: {e}"),
        })
    }
}

/// How one source takes part in a stage.
#[derive(Debug, Clone, Serialize)]
pub struct SourcePlan {
    pub id: String,
    pub rule: Rule,
    /// Share of the stage's samples at step 0.
    pub fraction: f64,
}

/// Where one stream position comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Slot {
    pub index: u64,
    pub step: u64,
    pub slot: u64,
    /// Index into [`Mixer::sources`].
    pub source: usize,
    /// Draw number of the source in this stage (0, 1, ...).
    pub draw: u64,
    pub epoch: u64,
    /// Row of the source dataset.
    pub row: u64,
}

/// A stream sample: its position and the materialized source row.
#[derive(Debug, Clone)]
pub struct Sample<'a> {
    pub at: Slot,
    pub source_id: &'a str,
    pub body: SampleBody,
}

/// The deterministic stream of one stage.
pub struct Mixer {
    stage: u32,
    seed: u64,
    batch: u64,
    steps: u64,
    tokens: TokenConfig,
    weight_by: WeightBy,
    sources: Vec<Arc<LoadedSource>>,
    plans: Vec<SourcePlan>,
    perms_n: Vec<u64>,
    table: QuotaTable,
    config_hash: String,
    description: Value,
    /// The exact counter of `[tokens.vlm]`, kept for whoever encodes the
    /// stream (`pipeline pack`).
    vlm: Option<Arc<VlmCounter>>,
}

impl Mixer {
    /// Loads (and checksums) the stage's sources, then plans the stream.
    pub fn open(cfg: &MixConfig, stage: u32) -> Result<Self, MixError> {
        let st = cfg.stage(stage)?;
        let counter = open_counter(cfg)?;
        let mut loaded = Vec::new();
        for s in &st.sources {
            let def = cfg.source_def(&s.source);
            loaded.push(Arc::new(load_counted(
                def,
                &cfg.tokens,
                counter.as_deref(),
            )?));
        }
        Self::planned(cfg, stage, loaded, counter)
    }

    /// Plans the stream over already loaded sources (in the stage's order).
    pub fn with_sources(
        cfg: &MixConfig,
        stage: u32,
        sources: Vec<Arc<LoadedSource>>,
    ) -> Result<Self, MixError> {
        Self::planned(cfg, stage, sources, open_counter(cfg)?)
    }

    fn planned(
        cfg: &MixConfig,
        stage: u32,
        sources: Vec<Arc<LoadedSource>>,
        vlm: Option<Arc<VlmCounter>>,
    ) -> Result<Self, MixError> {
        cfg.validate()?;
        let st = cfg.stage(stage)?;
        if sources.len() != st.sources.len() {
            return Err(MixError::Invalid(format!(
                "stage {stage} has {} sources, {} were given",
                st.sources.len(),
                sources.len()
            )));
        }
        let b = cfg.global_batch;
        let field = |j: usize| format!("stage {stage}.sources[{j}] ({})", st.sources[j].source);
        let rules: Vec<Rule> = st
            .sources
            .iter()
            .enumerate()
            .map(|(j, s)| s.rule(&field(j)))
            .collect::<Result<_, _>>()?;
        let counted: Vec<Option<u64>> = rules
            .iter()
            .zip(&sources)
            .map(|(r, s)| match *r {
                Rule::Repeat(k) => Some(k * s.len()),
                Rule::Choose(n) => Some(n),
                _ => None,
            })
            .collect();
        let prop: f64 = rules
            .iter()
            .map(|r| if let Rule::Proportion(p) = r { *p } else { 0.0 })
            .sum();
        let weighted: Vec<usize> = (0..rules.len())
            .filter(|&j| matches!(rules[j], Rule::Weight(_) | Rule::Scheduled))
            .collect();
        let count_sum: u64 = counted.iter().flatten().sum();
        let stage_f = format!("stage {stage}");
        let (steps, total) = match st.steps {
            Some(s) => (s, (s * b) as f64),
            None => {
                if !weighted.is_empty() {
                    return Err(MixError::config(
                        format!("{stage_f}.steps"),
                        format!(
                            "source `{}` has a weight, which needs a stage length: set `steps`, or give every source `repeat`, `choose` or `proportion`",
                            st.sources[weighted[0]].source
                        ),
                    ));
                }
                if prop >= 1.0 - 1e-12 {
                    return Err(MixError::config(
                        format!("{stage_f}.steps"),
                        "the proportions take the whole stage, so its length cannot be derived: set `steps`",
                    ));
                }
                if count_sum == 0 {
                    return Err(MixError::config(
                        format!("{stage_f}.steps"),
                        "no source has `repeat` or `choose`: set `steps`",
                    ));
                }
                let total = count_sum as f64 / (1.0 - prop);
                let steps = (total / b as f64).floor() as u64;
                if steps == 0 {
                    return Err(MixError::config(
                        format!("{stage_f}.steps"),
                        format!(
                            "the epoch rules give {total:.0} samples, less than one global batch of {b}"
                        ),
                    ));
                }
                (steps, total)
            }
        };
        let fixed: Vec<f64> = (0..rules.len())
            .map(|j| match rules[j] {
                Rule::Proportion(p) => p,
                _ => counted[j].map(|n| n as f64 / total).unwrap_or(0.0),
            })
            .collect();
        let fixed_sum: f64 = fixed.iter().sum();
        if fixed_sum > 1.0 + 1e-9 {
            return Err(MixError::config(
                &stage_f,
                format!(
                    "the epoch rules ask for {:.4} of the stage's {} samples; raise `steps` or lower `repeat`/`choose`/`proportion`",
                    fixed_sum,
                    steps * b
                ),
            ));
        }
        let rest = (1.0 - fixed_sum).max(0.0);
        if weighted.is_empty() && rest > 1e-9 && st.steps.is_some() {
            return Err(MixError::config(
                &stage_f,
                format!(
                    "the epoch rules fill only {fixed_sum:.4} of the stage's {} samples and no source has a weight to fill the rest; add a weighted source or remove `steps` to derive the length",
                    steps * b
                ),
            ));
        }
        let per_token: Vec<f64> = sources
            .iter()
            .map(|s| match st.weight_by {
                WeightBy::Samples => 1.0,
                WeightBy::Tokens => 1.0 / s.mean_tokens().max(1.0),
            })
            .collect();
        let scheduled = rules.iter().any(|r| matches!(r, Rule::Scheduled));
        let fractions_at = |step: u64| -> Result<Vec<f64>, MixError> {
            let mut f = fixed.clone();
            if !weighted.is_empty() && rest > 0.0 {
                let w: Vec<f64> = weighted
                    .iter()
                    .map(|&j| st.sources[j].weight_at(step) * per_token[j])
                    .collect();
                let ws: f64 = w.iter().sum();
                if ws <= 0.0 {
                    return Err(MixError::config(
                        &stage_f,
                        format!(
                            "the weights of {} sum to zero at step {step}; give at least one a positive weight",
                            weighted
                                .iter()
                                .map(|&j| st.sources[j].source.as_str())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    ));
                }
                for (k, &j) in weighted.iter().enumerate() {
                    f[j] = rest * w[k] / ws;
                }
            }
            Ok(f)
        };
        let f0 = fractions_at(0)?;
        if scheduled {
            // Zero-sum weights anywhere in the stage are refused up front.
            for st_s in st.sources.iter().filter_map(|s| s.schedule.as_ref()) {
                for &(s, _) in st_s {
                    if s < steps {
                        fractions_at(s)?;
                    }
                }
            }
        }
        let e0 = largest_remainder(b * ONE, &f0);
        let table = QuotaTable::build(steps, b, sources.len(), |s| {
            if scheduled && s > 0 {
                let f = fractions_at(s).unwrap_or_else(|_| f0.clone());
                largest_remainder(b * ONE, &f)
            } else {
                e0.clone()
            }
        });
        let plans: Vec<SourcePlan> = (0..rules.len())
            .map(|j| SourcePlan {
                id: sources[j].id.clone(),
                rule: rules[j],
                fraction: f0[j],
            })
            .collect();
        let seed = st.seed.unwrap_or(cfg.seed);
        let description = stream_description(cfg, st, seed, steps, &sources, vlm.as_deref());
        let config_hash = jobs::config_hash(&description);
        Ok(Mixer {
            stage,
            seed,
            batch: b,
            steps,
            tokens: cfg.tokens.clone(),
            weight_by: st.weight_by,
            perms_n: sources.iter().map(|s| s.len()).collect(),
            sources,
            plans,
            table,
            config_hash,
            description,
            vlm,
        })
    }

    pub fn stage(&self) -> u32 {
        self.stage
    }
    pub fn steps(&self) -> u64 {
        self.steps
    }
    pub fn global_batch(&self) -> u64 {
        self.batch
    }
    /// Samples in the whole stage.
    pub fn len(&self) -> u64 {
        self.steps * self.batch
    }
    pub fn is_empty(&self) -> bool {
        self.steps == 0
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    pub fn tokens(&self) -> &TokenConfig {
        &self.tokens
    }
    pub fn weight_by(&self) -> WeightBy {
        self.weight_by
    }
    pub fn sources(&self) -> &[Arc<LoadedSource>] {
        &self.sources
    }
    pub fn plans(&self) -> &[SourcePlan] {
        &self.plans
    }
    /// xxh3 of everything that determines the stream (stage, seed, batch,
    /// token mapping, sources with their manifest checksums).
    pub fn config_hash(&self) -> &str {
        &self.config_hash
    }
    /// The canonical JSON hashed into [`Mixer::config_hash`].
    /// The exact token counter, when the config has `[tokens.vlm]`.
    pub fn vlm(&self) -> Option<&VlmCounter> {
        self.vlm.as_deref()
    }

    pub fn description(&self) -> &Value {
        &self.description
    }

    /// Samples of each source in `step`.
    pub fn batch_counts(&self, step: u64) -> Vec<u64> {
        self.table.counts(step)
    }

    /// Samples of each source before `step`.
    pub fn draws_before(&self, step: u64) -> &[u64] {
        self.table.before(step)
    }

    fn resolve(&self, step: u64, slot: u64, source: usize, m: u64) -> Slot {
        let draw = self.table.before(step)[source] + m;
        let n = self.perms_n[source];
        let epoch = draw / n;
        // Stages draw their own orders: post-training does not replay the
        // pre-training order of a source it shares.
        let key = epoch_key(
            self.seed,
            &format!("{}/{}", self.stage, self.sources[source].id),
            epoch,
        );
        let perm = FeistelPermutation::new(n, key);
        Slot {
            index: step * self.batch + slot,
            step,
            slot,
            source,
            draw,
            epoch,
            row: perm.apply(draw % n),
        }
    }

    /// The slots of one step, in batch order.
    pub fn step_slots(&self, step: u64) -> Vec<Slot> {
        let layout = batch_layout(&self.table.counts(step));
        layout
            .into_iter()
            .enumerate()
            .map(|(k, (src, m))| self.resolve(step, k as u64, src, m))
            .collect()
    }

    /// The slot at global position `p`.
    pub fn slot(&self, p: u64) -> Result<Slot, MixError> {
        if p >= self.len() {
            return Err(MixError::Invalid(format!(
                "position {p} is past the stage's {} samples",
                self.len()
            )));
        }
        let step = p / self.batch;
        Ok(self.step_slots(step)[(p % self.batch) as usize])
    }

    /// The sample at `at`, its row read from its source.
    pub fn sample(&self, at: Slot) -> Result<Sample<'_>, MixError> {
        let src = &self.sources[at.source];
        Ok(Sample {
            at,
            source_id: &src.id,
            body: src.body(at.row)?,
        })
    }

    /// The samples at `slots`, in order, their rows read source by source
    /// in row order, so each decoded row group serves every slot of the
    /// call that lies in it.
    pub fn samples(&self, slots: &[Slot]) -> Result<Vec<Sample<'_>>, MixError> {
        let mut order: Vec<usize> = (0..slots.len()).collect();
        order.sort_by_key(|&k| (slots[k].source, slots[k].row));
        let mut bodies: Vec<Option<SampleBody>> = vec![None; slots.len()];
        for k in order {
            let at = slots[k];
            bodies[k] = Some(self.sources[at.source].body(at.row)?);
        }
        Ok(slots
            .iter()
            .zip(bodies)
            .map(|(&at, b)| Sample {
                at,
                source_id: &self.sources[at.source].id,
                body: b.expect("every slot read"),
            })
            .collect())
    }

    /// The sample at `at` without its row (`--plan-only` writes positions
    /// only): an empty body with the index's token count.
    pub fn position(&self, at: Slot) -> Sample<'_> {
        let src = &self.sources[at.source];
        Sample {
            at,
            source_id: &src.id,
            body: SampleBody {
                category: String::new(),
                id: String::new(),
                conversation: Vec::new(),
                observations: Vec::new(),
                action_ids: Vec::new(),
                tokens: src.tokens_of(at.row),
            },
        }
    }

    /// The tokens of the sample at `at`, from its source's index (no row
    /// is read).
    pub fn tokens_of(&self, at: Slot) -> u64 {
        self.sources[at.source].tokens_of(at.row)
    }

    /// Checks that `world_size` splits the global batch evenly.
    pub fn check_world(&self, rank: u64, world_size: u64) -> Result<(), MixError> {
        if world_size == 0 || rank >= world_size {
            return Err(MixError::Invalid(format!(
                "rank {rank} of world size {world_size}: need 0 <= rank < world_size"
            )));
        }
        if !self.batch.is_multiple_of(world_size) {
            return Err(MixError::Invalid(format!(
                "global batch {} is not divisible by world size {world_size}: every rank must read the same number of samples per step",
                self.batch
            )));
        }
        Ok(())
    }

    /// Rank `rank`'s part of steps `start_step..`: slots
    /// `[rank * B / W, (rank + 1) * B / W)` of every global batch.
    pub fn rank_stream(
        &self,
        rank: u64,
        world_size: u64,
        start_step: u64,
    ) -> Result<impl Iterator<Item = Result<Sample<'_>, MixError>> + '_, MixError> {
        self.check_world(rank, world_size)?;
        if start_step > self.steps {
            return Err(MixError::Invalid(format!(
                "start step {start_step} is past the stage's {} steps",
                self.steps
            )));
        }
        let per = self.batch / world_size;
        let lo = (rank * per) as usize;
        let hi = lo + per as usize;
        Ok((start_step..self.steps).flat_map(move |s| {
            let slots = self.step_slots(s);
            slots[lo..hi]
                .iter()
                .map(|&at| self.sample(at))
                .collect::<Vec<_>>()
        }))
    }

    /// The whole global stream from `start_step`.
    pub fn stream(
        &self,
        start_step: u64,
    ) -> impl Iterator<Item = Result<Sample<'_>, MixError>> + '_ {
        (start_step.min(self.steps)..self.steps)
            .flat_map(move |s| self.step_slots(s).into_iter().map(|at| self.sample(at)))
    }

    /// The cursor of a trainer about to run `step`.
    pub fn cursor(&self, step: u64) -> Cursor {
        let before = self.table.before(step.min(self.steps));
        Cursor {
            format: CURSOR_FORMAT.into(),
            version: CURSOR_VERSION,
            stage: self.stage,
            step,
            epochs: self
                .sources
                .iter()
                .zip(before)
                .map(|(s, &d)| (s.id.clone(), d / s.len()))
                .collect(),
            config_hash: self.config_hash.clone(),
        }
    }

    /// The step a cursor resumes at, after checking it belongs to this stream.
    pub fn resume_step(&self, c: &Cursor, origin: &str) -> Result<u64, MixError> {
        let bad = |reason: String| MixError::Cursor {
            path: origin.to_string(),
            reason,
        };
        if c.format != CURSOR_FORMAT || c.version != CURSOR_VERSION {
            return Err(bad(format!(
                "format {:?} version {} is not {CURSOR_FORMAT} version {CURSOR_VERSION}",
                c.format, c.version
            )));
        }
        if c.stage != self.stage {
            return Err(bad(format!(
                "it is a cursor of stage {}, this is stage {}",
                c.stage, self.stage
            )));
        }
        if c.config_hash != self.config_hash {
            return Err(bad(format!(
                "it was made for a different mix (config hash {}, this stream has {}): the sources, weights, seed, batch or token mapping changed, so its position means nothing here",
                c.config_hash, self.config_hash
            )));
        }
        if c.step > self.steps {
            return Err(bad(format!(
                "step {} is past the stage's {} steps",
                c.step, self.steps
            )));
        }
        let want = self.cursor(c.step).epochs;
        if want != c.epochs {
            return Err(bad(format!(
                "epochs {:?} do not match step {} of this stream ({want:?})",
                c.epochs, c.step
            )));
        }
        Ok(c.step)
    }

    /// Per-source quota facts over the whole stage (for the manifest).
    pub fn quota_summary(&self) -> Vec<Value> {
        let n = self.sources.len();
        let mut min = vec![u64::MAX; n];
        let mut max = vec![0u64; n];
        for s in 0..self.steps {
            for (i, c) in self.table.counts(s).into_iter().enumerate() {
                min[i] = min[i].min(c);
                max[i] = max[i].max(c);
            }
        }
        let total = self.table.before(self.steps);
        (0..n)
            .map(|i| {
                json!({
                    "source": self.sources[i].id,
                    "expected_per_batch": self.plans[i].fraction * self.batch as f64,
                    "min_per_batch": if self.steps == 0 { 0 } else { min[i] },
                    "max_per_batch": max[i],
                    "total": total[i],
                    "epochs": total[i] as f64 / self.sources[i].len() as f64,
                })
            })
            .collect()
    }
}

fn stream_description(
    cfg: &MixConfig,
    st: &StageConfig,
    seed: u64,
    steps: u64,
    sources: &[Arc<LoadedSource>],
    vlm: Option<&VlmCounter>,
) -> Value {
    let mut d = json!({
        "stage": st,
        "seed": seed,
        "global_batch": cfg.global_batch,
        "steps": steps,
        "tokens": cfg.tokens,
        "sources": sources.iter().map(|s| json!({
            "id": s.id,
            "kind": s.kind.to_string(),
            "manifest_xxh3": s.manifest_xxh3,
            "rows": s.len(),
        })).collect::<Vec<_>>(),
        "schedule": "vla-mix-schedule-1",
    });
    // Exact counts steer token weighting: the stream names the tokenizer
    // by content and each source's total, so a change of either is a new
    // stream.
    if let Some(v) = vlm {
        d["vlm"] = json!({
            "tokenizer_xxh3": v.tokenizer_xxh3,
            "source_tokens": sources.iter().map(|s| s.token_sum()).collect::<Vec<_>>(),
        });
    }
    d
}

/// The exact counter of `[tokens.vlm]` (the tokenizer loaded once per mix).
/// The exact counter of a config's `[tokens.vlm]`, if it has one.
pub fn open_counter(cfg: &MixConfig) -> Result<Option<Arc<VlmCounter>>, MixError> {
    cfg.tokens
        .vlm
        .as_ref()
        .map(|v| VlmCounter::open(v, &cfg.tokens).map(Arc::new))
        .transpose()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::source::SampleBody;
    use shards::RecordKind;

    /// A loaded source of `n` samples of `tokens` tokens each.
    pub(crate) fn fake(id: &str, n: usize, tokens: u64) -> Arc<LoadedSource> {
        let samples = (0..n)
            .map(|i| SampleBody {
                category: "general".into(),
                id: format!("{id}:{i}"),
                conversation: vec![],
                observations: vec![],
                action_ids: vec![],
                tokens,
            })
            .collect();
        let mut s = LoadedSource::in_memory(id, RecordKind::Vqa, samples);
        s.manifest_xxh3 = "0123456789abcdef".into();
        Arc::new(s)
    }

    fn cfg(stage: &str) -> MixConfig {
        let text = format!(
            "seed = 3\nglobal_batch = 12\n[[sources]]\nid = \"a\"\npath = \"a\"\n[[sources]]\nid = \"b\"\npath = \"b\"\n{stage}"
        );
        MixConfig::from_toml(
            &text,
            std::path::Path::new("t.toml"),
            std::path::Path::new("."),
        )
        .unwrap()
    }

    fn mixer(stage: &str, na: usize, nb: usize, ta: u64, tb: u64) -> Mixer {
        Mixer::with_sources(&cfg(stage), 1, vec![fake("a", na, ta), fake("b", nb, tb)]).unwrap()
    }

    const W: &str = "[[stage]]\nid = 1\nsteps = 50\n[[stage.sources]]\nsource = \"a\"\nweight = 1\n[[stage.sources]]\nsource = \"b\"\nweight = 2\n";

    #[test]
    fn positions_are_pure_and_ranks_partition_each_batch() {
        let m = mixer(W, 7, 100, 1, 1);
        let all: Vec<Slot> = m.stream(0).map(|s| s.unwrap().at).collect();
        assert_eq!(all.len(), 600);
        for (p, s) in all.iter().enumerate() {
            assert_eq!(m.slot(p as u64).unwrap(), *s);
        }
        let mut union: Vec<u64> = Vec::new();
        for r in 0..4 {
            union.extend(m.rank_stream(r, 4, 0).unwrap().map(|s| s.unwrap().at.index));
        }
        union.sort();
        assert_eq!(union, (0..600).collect::<Vec<_>>());
        assert!(m.check_world(0, 5).is_err());
        let tail: Vec<Slot> = m.stream(20).map(|s| s.unwrap().at).collect();
        assert_eq!(tail, all[240..]);
        // source a (7 rows) is exhausted every epoch: each row once per epoch
        let mut per_epoch: BTreeMap<u64, Vec<u64>> = BTreeMap::new();
        for s in all.iter().filter(|s| s.source == 0) {
            per_epoch.entry(s.epoch).or_default().push(s.row);
        }
        let last = *per_epoch.keys().last().unwrap();
        for (e, mut rows) in per_epoch {
            rows.sort();
            if e < last {
                assert_eq!(rows, (0..7).collect::<Vec<_>>(), "epoch {e}");
            } else {
                rows.dedup();
                assert_eq!(rows.len(), per_epoch_len(&all, e));
            }
        }
    }

    fn per_epoch_len(all: &[Slot], e: u64) -> usize {
        all.iter().filter(|s| s.source == 0 && s.epoch == e).count()
    }

    #[test]
    fn token_weighting_and_schedules_change_the_quotas() {
        // equal token weights: a's samples are 3x longer, so b gets 3x the samples
        let t = "[[stage]]\nid = 1\nsteps = 10\nweight_by = \"tokens\"\n[[stage.sources]]\nsource = \"a\"\nweight = 1\n[[stage.sources]]\nsource = \"b\"\nweight = 1\n";
        let m = mixer(t, 10, 10, 300, 100);
        assert_eq!(m.batch_counts(0), vec![3, 9]);
        let s = "[[stage]]\nid = 1\nsteps = 11\n[[stage.sources]]\nsource = \"a\"\nschedule = [[0, 1.0], [10, 0.0]]\n[[stage.sources]]\nsource = \"b\"\nweight = 1\n";
        let m = mixer(s, 10, 10, 1, 1);
        assert_eq!(m.batch_counts(0), vec![6, 6]);
        assert_eq!(m.batch_counts(10), vec![0, 12]);
        let a: Vec<u64> = (0..11).map(|k| m.batch_counts(k)[0]).collect();
        assert!(a.windows(2).all(|w| w[0] >= w[1]), "{a:?}");
    }

    #[test]
    fn cursors_of_other_configs_or_stages_are_refused() {
        let m = mixer(W, 7, 100, 1, 1);
        let c = m.cursor(13);
        assert_eq!(m.resume_step(&c, "c").unwrap(), 13);
        let other = Mixer::with_sources(
            &MixConfig { seed: 4, ..cfg(W) },
            1,
            vec![fake("a", 7, 1), fake("b", 100, 1)],
        )
        .unwrap();
        let e = other.resume_step(&c, "c").unwrap_err().to_string();
        assert!(e.contains("different mix"), "{e}");
        let mut bad = c.clone();
        bad.epochs.insert("a".into(), 99);
        assert!(m.resume_step(&bad, "c").is_err());
        let mut past = m.cursor(50);
        past.step = 51;
        assert!(m.resume_step(&past, "c").is_err());
    }

    #[test]
    fn epoch_rules_derive_the_length() {
        let r = "[[stage]]\nid = 1\n[[stage.sources]]\nsource = \"a\"\nrepeat = 3\n[[stage.sources]]\nsource = \"b\"\nchoose = 15\n";
        let m = mixer(r, 10, 100, 1, 1);
        assert_eq!(m.steps(), 45 / 12);
        let zero = "[[stage]]\nid = 1\nsteps = 5\n[[stage.sources]]\nsource = \"a\"\nweight = 0\n[[stage.sources]]\nsource = \"b\"\nweight = 0\n";
        let e = Mixer::with_sources(&cfg(zero), 1, vec![fake("a", 1, 1), fake("b", 1, 1)]);
        assert!(e.err().unwrap().to_string().contains("sum to zero"));
        let over = "[[stage]]\nid = 1\nsteps = 1\n[[stage.sources]]\nsource = \"a\"\nrepeat = 2\n[[stage.sources]]\nsource = \"b\"\nweight = 1\n";
        let e = Mixer::with_sources(&cfg(over), 1, vec![fake("a", 10, 1), fake("b", 1, 1)]);
        assert!(e.err().unwrap().to_string().contains("raise `steps`"));
    }
}
