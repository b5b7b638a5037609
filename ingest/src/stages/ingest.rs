//! `pipeline ingest` as jobs over the same units: a statistics pass (partial
//! histograms per unit, merged in unit order), a quantile pass that re-reads
//! only the units whose dimensions need exact order statistics and commits
//! `stats.json`, then a chunking pass that normalizes with those statistics
//! and writes one shard group per unit, committed into the dataset manifest
//! in unit order. Separate passes because normalization needs global exact
//! quantiles; the same units because planning is then done once and every
//! pass resumes the same way.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use jobs::{
    ErrorRecord, Executor, Job, JobError, JobReport, OutputFile, RunOptions, UnitContext,
    UnitFailure, UnitOutput, UnitRecord, UnitSpec,
};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use shards::{InputFile, Manifest, RecordKind, WrittenShard};

use records::chunks::{chunk_schema_with, ChunkBatchBuilder};
use records::slots::{self, SlotTable};
use records::stats::{Field, StatsFile, STATS_FILE};
use records::JOBS_DIR;

use super::episode_cache;
use super::quality::{self, QualityDecisions, QualityJob};
use crate::sources::{merge_counts, open_source, EpisodeRef, ReadCounts, Source};
use crate::transform::chunking::{ChunkScratch, UnifiedEpisode};
use crate::transform::stats::{Refinement, StatsAcc, Targets};
use crate::{IngestConfig, IngestError};
/// The merged statistics pass, which the quantile pass refines.
const MERGED_STATS: &str = "_jobs/stats/merged.bin";
/// Per unit, the input files the statistics pass read (size and xxh3): the
/// quantile pass must read the same bytes.
const PASS1_INPUTS: &str = "_jobs/stats/inputs.json";
/// Per unit, each episode's index and frame count as the statistics pass
/// read them: where the chunk pass may split a long recording.
const PASS1_EPISODES: &str = "_jobs/stats/episodes.json";

/// The `inputs` a unit recorded in its marker.
fn unit_inputs(d: &UnitRecord) -> Result<Vec<InputFile>, JobError> {
    serde_json::from_value(d.output.data["inputs"].clone())
        .map_err(|e| JobError::Commit(format!("unit {}: inputs: {e}", d.unit)))
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct UnitPayload {
    source: usize,
    episodes: Vec<i64>,
}

/// Opened sources and the unit plan shared by both passes.
pub struct IngestPlan {
    pub cfg: IngestConfig,
    pub out: PathBuf,
    sources: Vec<Box<dyn Source>>,
    action_slots: Vec<Vec<Option<usize>>>,
    state_slots: Vec<Vec<Option<usize>>>,
    /// The smallest slot table holding every mapped slot (v1 unless a
    /// source maps a slot only v2 has).
    table: SlotTable,
    units: Vec<UnitSpec>,
    /// Episodes `[filter]`'s metadata rules left out:
    /// `{source, episode, frames, reason}`.
    dropped: Vec<Value>,
    /// What the quality pass decided, once it has committed (only when the
    /// config runs one).
    quality: OnceLock<QualityDecisions>,
}

impl IngestPlan {
    pub fn open(cfg: IngestConfig, out: &Path) -> Result<Self, IngestError> {
        let mut sources = Vec::new();
        let mut action_slots = Vec::new();
        let mut state_slots = Vec::new();
        for s in &cfg.sources {
            let src = open_source(s)?;
            action_slots.push(slots::resolve(&s.slots.action).expect("validated"));
            state_slots.push(
                slots::resolve(s.slots.state.as_ref().unwrap_or(&s.slots.action))
                    .expect("validated"),
            );
            sources.push(src);
        }
        let table = SlotTable::covering(
            action_slots
                .iter()
                .chain(&state_slots)
                .flatten()
                .flatten()
                .copied(),
        );
        // Group consecutive episodes of a source into units of about
        // frames_per_unit frames; never split an episode.
        let mut units = Vec::new();
        let mut dropped = Vec::new();
        for (si, src) in sources.iter().enumerate() {
            let mut group: Vec<&EpisodeRef> = Vec::new();
            let mut frames = 0u64;
            let flush =
                |group: &mut Vec<&EpisodeRef>, frames: &mut u64, units: &mut Vec<UnitSpec>| {
                    if group.is_empty() {
                        return;
                    }
                    let (a, b) = (group[0].index, group[group.len() - 1].index);
                    units.push(UnitSpec {
                        id: units.len() as u32,
                        label: format!("{} episodes {a}-{b}", src.name()),
                        weight: *frames,
                        payload: serde_json::to_value(UnitPayload {
                            source: si,
                            episodes: group.iter().map(|e| e.index).collect(),
                        })
                        .expect("payload serializes"),
                    });
                    group.clear();
                    *frames = 0;
                };
            for e in src.episodes() {
                if let Some(reason) = cfg.filter.reason(src.name(), e.index, e.frames) {
                    dropped.push(json!({"source": src.name(), "episode": e.index, "frames": e.frames, "reason": reason}));
                    continue;
                }
                if !group.is_empty() && frames + e.frames > cfg.units.frames_per_unit {
                    flush(&mut group, &mut frames, &mut units);
                }
                group.push(e);
                frames += e.frames;
            }
            flush(&mut group, &mut frames, &mut units);
        }
        Ok(IngestPlan {
            cfg,
            out: out.to_path_buf(),
            sources,
            action_slots,
            state_slots,
            table,
            units,
            dropped,
            quality: OnceLock::new(),
        })
    }

    /// A pass's job config with the `[filter]` it planned under and the
    /// quality record it skips episodes by (each absent without one, so
    /// other configs keep their hash).
    pub(super) fn with_filter(&self, mut config: Value) -> Value {
        if !self.cfg.filter.is_empty() {
            config["filter"] = json!(self.cfg.filter);
        }
        if let Some(q) = self.quality.get() {
            config["quality_xxh3"] = json!(q.xxh3);
        }
        config
    }

    /// Episodes `[filter]` left out, with the reason: the metadata rules'
    /// in plan order, then the data rules'.
    pub fn dropped(&self) -> Vec<Value> {
        let data = self.quality.get().map(|q| q.dropped.as_slice());
        self.dropped
            .iter()
            .chain(data.unwrap_or_default())
            .cloned()
            .collect()
    }

    /// The slot table the dataset is written with.
    pub fn slot_table(&self) -> SlotTable {
        self.table
    }

    pub fn sources(&self) -> &[Box<dyn Source>] {
        &self.sources
    }

    pub fn units(&self) -> &[UnitSpec] {
        &self.units
    }

    /// The source and every planned episode of `unit`.
    pub(super) fn unit_refs(
        &self,
        unit: &UnitSpec,
    ) -> Result<(usize, Vec<EpisodeRef>), UnitFailure> {
        let p: UnitPayload = unit.payload_as()?;
        let src = self
            .sources
            .get(p.source)
            .ok_or_else(|| UnitFailure::new("unit names a source that does not exist"))?;
        let eps = src
            .episodes()
            .iter()
            .filter(|e| p.episodes.binary_search(&e.index).is_ok())
            .cloned()
            .collect();
        Ok((p.source, eps))
    }

    /// The episodes of `unit` the statistics and chunk passes read: the
    /// planned ones less those the quality pass dropped.
    fn unit_episodes(&self, unit: &UnitSpec) -> Result<(usize, Vec<EpisodeRef>), UnitFailure> {
        let (si, mut eps) = self.unit_refs(unit)?;
        if let Some(q) = self.quality.get() {
            eps.retain(|e| !q.skip.contains(&(si, e.index)));
        }
        Ok((si, eps))
    }

    fn job_dir(&self, name: &str) -> PathBuf {
        self.out.join(JOBS_DIR).join(name)
    }

    /// Whether the quantile pass must read `unit`: its source maps a
    /// dimension with a target bucket.
    fn unit_needs(&self, unit: &UnitSpec, targets: &Targets) -> bool {
        let Ok(p) = serde_json::from_value::<UnitPayload>(unit.payload.clone()) else {
            return true; // run_unit reports the bad payload
        };
        let Some(src) = self.sources.get(p.source) else {
            return true;
        };
        let emb = src.embodiment();
        targets.wants(emb, Field::Action, &self.action_slots[p.source])
            || targets.wants(emb, Field::State, &self.state_slots[p.source])
    }
}

fn to_failure(e: IngestError) -> UnitFailure {
    e.to_failure()
}

// ---------------------------------------------------------------- statistics

pub struct StatsJob<'a> {
    plan: &'a IngestPlan,
}

impl StatsJob<'_> {
    fn parts_dir(&self) -> PathBuf {
        self.plan.job_dir("stats").join("parts")
    }
    fn part_rel(&self, id: u32) -> String {
        format!("{JOBS_DIR}/stats/parts/u{id:06}.bin")
    }
}

impl Job for StatsJob<'_> {
    fn kind(&self) -> &str {
        "ingest.stats"
    }
    fn config(&self) -> Value {
        self.plan.with_filter(json!({
            "sources": self.plan.cfg.sources,
            "units": self.plan.cfg.units,
            "slot_table": self.plan.table.tag(),
        }))
    }
    fn output_root(&self) -> PathBuf {
        self.plan.out.clone()
    }
    fn plan(&self) -> Result<Vec<UnitSpec>, JobError> {
        Ok(self.plan.units.clone())
    }
    fn run_unit(&self, unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutput, UnitFailure> {
        let (si, eps) = self.plan.unit_episodes(unit)?;
        let src = &self.plan.sources[si];
        let mut acc = StatsAcc::default();
        let mut inputs = Vec::new();
        let mut frames = 0u64;
        let mut read: Vec<(i64, u64)> = Vec::new();
        let (aslots, sslots) = (&self.plan.action_slots[si], &self.plan.state_slots[si]);
        episode_cache::read(
            &self.plan.out,
            unit.id,
            src.as_ref(),
            &eps,
            &mut inputs,
            &mut |ep| {
                acc.push_frames(
                    src.embodiment(),
                    Field::Action,
                    &ep.action,
                    ep.action_dim,
                    aslots,
                );
                acc.push_frames(
                    src.embodiment(),
                    Field::State,
                    &ep.state,
                    ep.state_dim,
                    sslots,
                );
                frames += ep.frames() as u64;
                read.push((ep.index, ep.frames() as u64));
                ctx.add_items(ep.frames() as u64);
                Ok(())
            },
        )
        .map_err(to_failure)?;
        let bytes = acc.encode();
        std::fs::create_dir_all(self.parts_dir())
            .map_err(|e| UnitFailure::new(format!("{}: {e}", self.parts_dir().display())))?;
        let rel = self.part_rel(unit.id);
        shards::fsio::write_atomic(&self.plan.out.join(&rel), &bytes)?;
        Ok(UnitOutput {
            files: vec![OutputFile {
                path: rel,
                bytes: bytes.len() as u64,
                xxh3: shards::xxh3_hex(&bytes),
            }],
            rows: eps.len() as u64,
            items: frames,
            data: json!({ "inputs": inputs, "episodes": read }),
        })
    }
    fn commit(&self, done: &[UnitRecord], _failed: &[ErrorRecord]) -> Result<(), JobError> {
        let mut all = StatsAcc::default();
        let mut inputs: BTreeMap<u32, Vec<InputFile>> = BTreeMap::new();
        let mut episodes: BTreeMap<u32, Value> = BTreeMap::new();
        for d in done {
            let path = self.plan.out.join(&d.output.files[0].path);
            let bytes = std::fs::read(&path).map_err(|e| JobError::io(&path, e))?;
            let part =
                StatsAcc::decode(&bytes, &path).map_err(|e| JobError::Commit(e.to_string()))?;
            all.merge(&part);
            inputs.insert(d.unit, unit_inputs(d)?);
            episodes.insert(d.unit, d.output.data["episodes"].clone());
        }
        let json = serde_json::to_vec(&inputs).expect("inputs serialize");
        shards::fsio::write_atomic(&self.plan.out.join(PASS1_INPUTS), &json)?;
        let json = serde_json::to_vec(&episodes).expect("episodes serialize");
        shards::fsio::write_atomic(&self.plan.out.join(PASS1_EPISODES), &json)?;
        shards::fsio::write_atomic(&self.plan.out.join(MERGED_STATS), &all.encode())?;
        Ok(())
    }
    fn clear_outputs(&self) -> Result<(), JobError> {
        for dir in [self.parts_dir(), self.plan.job_dir(episode_cache::DIR)] {
            if dir.exists() {
                std::fs::remove_dir_all(&dir).map_err(|e| JobError::io(&dir, e))?;
            }
        }
        jobs::remove_if_exists(&self.plan.out.join(MERGED_STATS))?;
        jobs::remove_if_exists(&self.plan.out.join(PASS1_INPUTS))?;
        jobs::remove_if_exists(&self.plan.out.join(PASS1_EPISODES))?;
        jobs::remove_if_exists(&self.plan.out.join(STATS_FILE))
    }
}

// ---------------------------------------------------------------- quantiles

/// Pass 2 of the statistics: counts the values of the target buckets of the
/// merged pass 1, then commits `stats.json` with exact quantiles.
pub struct QuantileJob<'a> {
    plan: &'a IngestPlan,
    pass1: StatsAcc,
    pass1_xxh3: String,
    pass1_inputs: BTreeMap<u32, Vec<InputFile>>,
    targets: Targets,
    units: Vec<UnitSpec>,
}

impl<'a> QuantileJob<'a> {
    /// From the committed statistics pass: its merged file and its failed
    /// units (left out of pass 1, so left out here).
    fn new(plan: &'a IngestPlan, stats: &JobReport) -> Result<Self, IngestError> {
        let path = plan.out.join(MERGED_STATS);
        let bytes = std::fs::read(&path).map_err(|e| IngestError::io(&path, e))?;
        let pass1 = StatsAcc::decode(&bytes, &path)?;
        let ipath = plan.out.join(PASS1_INPUTS);
        let ibytes = std::fs::read(&ipath).map_err(|e| IngestError::io(&ipath, e))?;
        let pass1_inputs = serde_json::from_slice(&ibytes)
            .map_err(|e| IngestError::meta(&ipath, format!("malformed: {e}")))?;
        let targets = pass1.targets();
        let failed: HashSet<u32> = stats.failed.iter().map(|f| f.unit).collect();
        let units = plan
            .units
            .iter()
            .filter(|u| !failed.contains(&u.id) && plan.unit_needs(u, &targets))
            .cloned()
            .collect();
        Ok(QuantileJob {
            plan,
            pass1,
            pass1_xxh3: shards::xxh3_hex(&bytes),
            pass1_inputs,
            targets,
            units,
        })
    }
    fn parts_dir(&self) -> PathBuf {
        self.plan.job_dir("quantiles").join("parts")
    }
    fn part_rel(&self, id: u32) -> String {
        format!("{JOBS_DIR}/quantiles/parts/u{id:06}.bin")
    }
    /// Unit `d` of this pass read the files its statistics pass read.
    fn same_inputs_as_pass1(&self, d: &UnitRecord) -> Result<(), String> {
        let before: BTreeMap<&str, &InputFile> = self
            .pass1_inputs
            .get(&d.unit)
            .map(|v| v.iter().map(|f| (f.path.as_str(), f)).collect())
            .unwrap_or_default();
        for f in unit_inputs(d).map_err(|e| e.to_string())? {
            match before.get(f.path.as_str()) {
                Some(b) if **b == f => {}
                Some(b) => {
                    return Err(format!(
                        "input {} changed between the statistics pass and the quantile pass ({} bytes, xxh3 {} -> {} bytes, xxh3 {})",
                        f.path, b.bytes, b.xxh3, f.bytes, f.xxh3
                    ))
                }
                None => {
                    return Err(format!(
                        "unit {} read {}, which the statistics pass did not",
                        d.unit, f.path
                    ))
                }
            }
        }
        Ok(())
    }
}

impl Job for QuantileJob<'_> {
    fn kind(&self) -> &str {
        "ingest.quantiles"
    }
    fn config(&self) -> Value {
        self.plan.with_filter(json!({
            "sources": self.plan.cfg.sources,
            "units": self.plan.cfg.units,
            "slot_table": self.plan.table.tag(),
            "pass1_xxh3": self.pass1_xxh3,
        }))
    }
    fn output_root(&self) -> PathBuf {
        self.plan.out.clone()
    }
    fn plan(&self) -> Result<Vec<UnitSpec>, JobError> {
        Ok(self.units.clone())
    }
    fn run_unit(&self, unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutput, UnitFailure> {
        let (si, eps) = self.plan.unit_episodes(unit)?;
        let src = &self.plan.sources[si];
        let mut refined = Refinement::default();
        let mut inputs = Vec::new();
        let mut frames = 0u64;
        let (aslots, sslots) = (&self.plan.action_slots[si], &self.plan.state_slots[si]);
        let (emb, t) = (src.embodiment(), &self.targets);
        episode_cache::read(
            &self.plan.out,
            unit.id,
            src.as_ref(),
            &eps,
            &mut inputs,
            &mut |ep| {
                refined.push_frames(t, emb, Field::Action, &ep.action, ep.action_dim, aslots);
                refined.push_frames(t, emb, Field::State, &ep.state, ep.state_dim, sslots);
                frames += ep.frames() as u64;
                ctx.add_items(ep.frames() as u64);
                Ok(())
            },
        )
        .map_err(to_failure)?;
        let bytes = refined.encode();
        std::fs::create_dir_all(self.parts_dir())
            .map_err(|e| UnitFailure::new(format!("{}: {e}", self.parts_dir().display())))?;
        let rel = self.part_rel(unit.id);
        shards::fsio::write_atomic(&self.plan.out.join(&rel), &bytes)?;
        Ok(UnitOutput {
            files: vec![OutputFile {
                path: rel,
                bytes: bytes.len() as u64,
                xxh3: shards::xxh3_hex(&bytes),
            }],
            rows: eps.len() as u64,
            items: frames,
            data: json!({ "inputs": inputs }),
        })
    }
    /// Exact quantiles need every unit pass 1 read: a unit failing here (it
    /// read fine in pass 1) fails the commit, and the next run retries it.
    fn commit(&self, done: &[UnitRecord], failed: &[ErrorRecord]) -> Result<(), JobError> {
        let redo = format!(
            "remove {} to recompute the statistics from the inputs as they are now",
            self.plan.job_dir("stats").display()
        );
        if let Some(f) = failed.first() {
            return Err(JobError::Commit(format!(
                "the quantile pass failed on {} unit(s) that the statistics pass read (unit {} {}: {}); exact quantiles need every one: rerun once the input reads again, or {redo}",
                failed.len(),
                f.unit,
                f.label,
                f.error
            )));
        }
        for d in done {
            self.same_inputs_as_pass1(d)
                .map_err(|e| JobError::Commit(format!("{e}; {redo}")))?;
        }
        let mut refined = Refinement::default();
        for d in done {
            let path = self.plan.out.join(&d.output.files[0].path);
            let bytes = std::fs::read(&path).map_err(|e| JobError::io(&path, e))?;
            let part =
                Refinement::decode(&bytes, &path).map_err(|e| JobError::Commit(e.to_string()))?;
            refined.merge(&part);
        }
        let mut file = self
            .pass1
            .finish(&refined)
            .map_err(|e| JobError::Commit(format!("{e}; {redo}")))?;
        // The dataset's table, even if the units that filled its v2 slots failed.
        file.slot_table = self.plan.table.tag().into();
        shards::fsio::write_atomic(&self.plan.out.join(STATS_FILE), &file.to_bytes())?;
        Ok(())
    }
    fn clear_outputs(&self) -> Result<(), JobError> {
        let parts = self.parts_dir();
        if parts.exists() {
            std::fs::remove_dir_all(&parts).map_err(|e| JobError::io(&parts, e))?;
        }
        jobs::remove_if_exists(&self.plan.out.join(STATS_FILE))
    }
}

// ---------------------------------------------------------------- chunks

pub struct ChunkJob<'a> {
    plan: &'a IngestPlan,
    stats: StatsFile,
    stats_xxh3: String,
    /// Units whose statistics failed in the statistics pass: their chunks
    /// are skipped (their data is not in the statistics).
    stats_failed: BTreeMap<u32, ErrorRecord>,
    /// The pass's units: the statistics units, long episodes of sources
    /// that keep their episodes split into ranges of start frames.
    units: Vec<UnitSpec>,
}

/// What a chunk unit writes: the chunks of one statistics unit, or of one
/// range of start frames of one of its episodes. Its payload is the
/// statistics unit's own (so plans made before ranges existed still
/// resume), plus `stats_unit` where the ids no longer line up and `range`
/// for a range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct ChunkPart {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    stats_unit: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    range: Option<StartRange>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StartRange {
    episode: i64,
    from: usize,
    to: usize,
}

impl ChunkPart {
    /// The part and its statistics unit's id.
    fn of(unit: &UnitSpec) -> Result<(ChunkPart, u32), UnitFailure> {
        let p: ChunkPart = unit.payload_as()?;
        let stats_unit = p.stats_unit.unwrap_or(unit.id);
        Ok((p, stats_unit))
    }

    /// The start frames of episode `index` (of `frames` frames) this unit
    /// writes, or `None` for an episode it does not write.
    fn starts(&self, index: i64, frames: usize) -> Option<std::ops::Range<usize>> {
        match &self.range {
            None => Some(0..frames.max(1)),
            Some(r) if r.episode == index => Some(r.from..r.to),
            Some(_) => None,
        }
    }
}

/// The chunk pass's units. A statistics unit of a source that keeps its
/// episodes (a recording, read once) whose episodes have more than
/// `frames_per_unit` frames becomes one unit per range of that many start
/// frames, so one long recording's chunks are written by every worker and a
/// crash loses at most a range; replaying the kept episodes makes that
/// cheap. The records are those of one unit, in the same order. Frame
/// counts come from the statistics pass (`PASS1_EPISODES`); without them
/// (statistics taken from another dataset) nothing is split.
fn chunk_units(plan: &IngestPlan) -> Result<Vec<UnitSpec>, IngestError> {
    let path = plan.out.join(PASS1_EPISODES);
    // A unit of an older statistics pass has no list (null): not split.
    let read: BTreeMap<u32, Option<Vec<(i64, u64)>>> = match std::fs::read(&path) {
        _ if plan.cfg.stats_from.is_some() => BTreeMap::new(),
        Ok(b) => serde_json::from_slice(&b).map_err(|e| {
            IngestError::meta(
                &path,
                format!("not the statistics pass's episode list: {e}"),
            )
        })?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => BTreeMap::new(),
        Err(e) => return Err(IngestError::io(&path, e)),
    };
    let per = plan.cfg.units.frames_per_unit as usize;
    let mut units = Vec::new();
    for u in &plan.units {
        let keeps = serde_json::from_value::<UnitPayload>(u.payload.clone())
            .ok()
            .and_then(|p| plan.sources.get(p.source))
            .is_some_and(|s| s.keep_between_passes());
        let episodes = read.get(&u.id).and_then(Option::as_ref).filter(|_| keeps);
        let long = episodes.is_some_and(|e| e.iter().any(|&(_, n)| n as usize > per));
        // The statistics unit's payload, naming the unit once ids differ.
        let part = |range: Option<StartRange>, id: usize| {
            let mut p = u.payload.clone();
            if id != u.id as usize || range.is_some() {
                p["stats_unit"] = json!(u.id);
            }
            if let Some(r) = range {
                p["range"] = serde_json::to_value(r).expect("range serializes");
            }
            p
        };
        if !long {
            units.push((u.label.clone(), u.weight, part(None, units.len())));
            continue;
        }
        for &(episode, n) in episodes.expect("long implies read") {
            let n = (n as usize).max(1);
            for from in (0..n).step_by(per) {
                // The last range is open: it takes whatever follows.
                let last = from + per >= n;
                let to = if last { usize::MAX } else { from + per };
                let label = format!("{} episode {episode} starts {from}-", u.label);
                let weight = (n.min(from + per) - from) as u64;
                let p = part(Some(StartRange { episode, from, to }), units.len());
                units.push((label, weight, p));
            }
        }
    }
    Ok(units
        .into_iter()
        .enumerate()
        .map(|(id, (label, weight, payload))| UnitSpec {
            id: id as u32,
            label,
            weight,
            payload,
        })
        .collect())
}

#[derive(Debug, Serialize, Deserialize)]
struct ChunkUnitData {
    inputs: Vec<InputFile>,
    episodes: u64,
    frames: u64,
    shards: Vec<WrittenShard>,
    #[serde(default, skip_serializing_if = "ReadCounts::is_empty")]
    counts: ReadCounts,
}

impl ChunkJob<'_> {
    /// The failure of a unit whose statistics failed: same file and record,
    /// and a pointer to the statistics pass's error record.
    fn skipped(&self, unit: u32) -> Option<UnitFailure> {
        let e = self.stats_failed.get(&unit)?;
        let marker = self
            .plan
            .job_dir("stats")
            .join("failed")
            .join(format!("{unit:06}.json"));
        Some(UnitFailure {
            file: e.error.file.clone(),
            record: e.error.record.clone(),
            reason: format!(
                "skipped: statistics for this unit failed (see {}): {}",
                marker.display(),
                e.error.reason
            ),
        })
    }

    /// A chunk unit's part and the statistics unit whose chunks it writes.
    fn part_of(&self, unit: &UnitSpec) -> Result<(ChunkPart, &UnitSpec), UnitFailure> {
        let (part, id) = ChunkPart::of(unit)?;
        let stats_unit = self
            .plan
            .units
            .get(id as usize)
            .filter(|u| u.id == id)
            .ok_or_else(|| UnitFailure::bad_payload(format!("no statistics unit {id}")))?;
        Ok((part, stats_unit))
    }
}

impl Job for ChunkJob<'_> {
    fn kind(&self) -> &str {
        "ingest.chunks"
    }
    fn config(&self) -> Value {
        let c = &self.plan.cfg;
        self.plan.with_filter(json!({
            "sources": c.sources,
            "chunk": c.chunk,
            "units": c.units,
            "shards": c.shards,
            "stats_xxh3": self.stats_xxh3,
            "slot_table": self.plan.table.tag(),
            "schema": shards::schema_fingerprint(&chunk_schema_with(c.chunk.horizon, self.plan.table)),
        }))
    }
    fn output_root(&self) -> PathBuf {
        self.plan.out.clone()
    }
    fn plan(&self) -> Result<Vec<UnitSpec>, JobError> {
        Ok(self.units.clone())
    }
    fn run_unit(&self, unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutput, UnitFailure> {
        let (part, stats_unit) = self.part_of(unit)?;
        let stats_id = stats_unit.id;
        if let Some(f) = self.skipped(stats_id) {
            return Err(f);
        }
        let (si, eps) = self.plan.unit_episodes(stats_unit)?;
        let src = &self.plan.sources[si];
        let cfg = &self.plan.cfg;
        let table = self.plan.table;
        let anorm = self
            .stats
            .normalizer(src.embodiment(), Field::Action)
            .map_err(UnitFailure::new)?;
        let snorm = if src.state_dim() > 0 {
            Some(
                self.stats
                    .normalizer(src.embodiment(), Field::State)
                    .map_err(UnitFailure::new)?,
            )
        } else {
            None
        };
        for (d, slot) in self.plan.action_slots[si].iter().enumerate() {
            if let Some(slot) = slot {
                if !anorm.has(*slot) {
                    return Err(UnitFailure::new(format!(
                        "statistics of {} have no action slot {} (input dimension {d})",
                        src.embodiment(),
                        table.names()[*slot]
                    )));
                }
            }
        }
        let schema = chunk_schema_with(cfg.chunk.horizon, table);
        let mut writer =
            jobs::unit_shard_writer(&self.plan.out, unit.id, schema, cfg.shards.clone())?;
        let block = cfg.shards.row_group_rows.max(1);
        let mut builder = ChunkBatchBuilder::with_table(cfg.chunk.horizon, table);
        let mut scratch = ChunkScratch::default();
        let mut inputs = Vec::new();
        let mut counts = ReadCounts::new();
        let (mut n_eps, mut frames, mut rows) = (0u64, 0u64, 0u64);
        let write_err = |e: shards::ShardError| IngestError::Shards(e);
        episode_cache::read(
            &self.plan.out,
            stats_id,
            src.as_ref(),
            &eps,
            &mut inputs,
            &mut |ep| {
                let Some(starts) = part.starts(ep.index, ep.frames()) else {
                    return Ok(());
                };
                let uni = UnifiedEpisode::new(
                    src.name(),
                    src.embodiment(),
                    src.fps(),
                    table,
                    &ep,
                    &self.plan.action_slots[si],
                    &self.plan.state_slots[si],
                    &anorm,
                    snorm.as_ref(),
                );
                let in_range = |s: &usize| starts.contains(s);
                for s in uni.starts(cfg.chunk.stride).filter(in_range) {
                    uni.push_chunk(&mut builder, cfg.chunk.horizon, s, &mut scratch);
                    if builder.len() == block {
                        rows += builder.len() as u64;
                        writer.write(&builder.finish()).map_err(write_err)?;
                    }
                }
                // An episode split into ranges is counted by its first one.
                if starts.start == 0 {
                    n_eps += 1;
                    frames += ep.frames() as u64;
                    merge_counts(&mut counts, &ep.counts);
                }
                let written = starts.end.min(ep.frames()).saturating_sub(starts.start);
                ctx.add_items(written as u64);
                Ok(())
            },
        )
        .map_err(to_failure)?;
        if !builder.is_empty() {
            rows += builder.len() as u64;
            writer.write(&builder.finish())?;
        }
        let written = writer.finish()?;
        let data = serde_json::to_value(ChunkUnitData {
            inputs,
            episodes: n_eps,
            frames,
            shards: written.clone(),
            counts,
        })
        .expect("unit data serializes");
        Ok(jobs::shard_unit_output(&written, rows, frames, data))
    }
    fn commit(&self, done: &[UnitRecord], failed: &[ErrorRecord]) -> Result<(), JobError> {
        let cfg = &self.plan.cfg;
        let table = self.plan.table;
        let schema = chunk_schema_with(cfg.chunk.horizon, table);
        let mut m = jobs::manifest_of_units(
            RecordKind::ActionChunks,
            shards::schema_fingerprint(&schema),
            done,
        )?;
        let mut inputs: BTreeMap<String, InputFile> = BTreeMap::new();
        for src in &self.plan.sources {
            for f in src
                .meta_inputs()
                .map_err(|e| JobError::Commit(e.to_string()))?
            {
                inputs.insert(f.path.clone(), f);
            }
        }
        let (mut episodes, mut frames) = (0u64, 0u64);
        let mut counts: Vec<ReadCounts> = vec![ReadCounts::new(); self.plan.sources.len()];
        for d in done {
            let data: ChunkUnitData = serde_json::from_value(d.output.data.clone())
                .map_err(|e| JobError::Commit(format!("unit {}: {e}", d.unit)))?;
            if let Some(unit) = self.units.iter().find(|u| u.id == d.unit) {
                let (si, _) = self
                    .part_of(unit)
                    .and_then(|(_, stats_unit)| self.plan.unit_episodes(stats_unit))
                    .map_err(|e| JobError::Commit(format!("unit {}: {e}", d.unit)))?;
                merge_counts(&mut counts[si], &data.counts);
            }
            for f in data.inputs {
                inputs.insert(f.path.clone(), f);
            }
            episodes += data.episodes;
            frames += data.frames;
        }
        let attr = |m: &mut Manifest, k: &str, v: Value| {
            m.attrs.insert(k.to_string(), v);
        };
        attr(&mut m, "horizon", json!(cfg.chunk.horizon));
        attr(&mut m, "stride", json!(cfg.chunk.stride));
        attr(&mut m, "slots", json!(table.len()));
        attr(&mut m, "slot_table", json!(table.tag()));
        attr(&mut m, "slot_names", json!(table.names()));
        attr(
            &mut m,
            "stats",
            json!({"file": STATS_FILE, "xxh3": self.stats_xxh3}),
        );
        let sources = self
            .plan
            .sources
            .iter()
            .zip(&counts)
            .map(|(s, c)| with_counts(s.describe(), c))
            .collect();
        attr(&mut m, "sources", Value::Array(sources));
        attr(&mut m, "episodes", json!(episodes));
        attr(&mut m, "frames", json!(frames));
        if let Some(q) = self.plan.quality.get() {
            attr(
                &mut m,
                "quality",
                json!({"file": records::QUALITY_FILE, "xxh3": q.xxh3}),
            );
        }
        let dropped = self.plan.dropped();
        if !dropped.is_empty() {
            attr(&mut m, "dropped_episodes", json!(dropped));
        }
        attr(&mut m, "failed_units", jobs::failed_units_attr(failed));
        m.provenance = jobs::provenance(&self.config(), inputs.into_values().collect());
        m.store(&self.plan.out)?;
        Ok(())
    }
    fn clear_outputs(&self) -> Result<(), JobError> {
        jobs::clear_shard_dataset(&self.plan.out)
    }
}

/// A source's manifest description with the read counts of its committed
/// units under `read_counts` (only when there are any, so sources that
/// count nothing describe themselves as before).
fn with_counts(mut desc: Value, counts: &ReadCounts) -> Value {
    if !counts.is_empty() {
        desc["read_counts"] = json!(counts);
    }
    desc
}

// ---------------------------------------------------------------- driver

/// What `ingest` did, pass by pass.
#[derive(Debug)]
pub struct IngestOutcome {
    pub quality: Option<JobReport>,
    pub stats: Option<JobReport>,
    pub quantiles: Option<JobReport>,
    pub chunks: Option<JobReport>,
    pub out: PathBuf,
}

impl IngestOutcome {
    pub fn reports(&self) -> impl Iterator<Item = &JobReport> {
        self.quality
            .iter()
            .chain(self.stats.iter())
            .chain(self.quantiles.iter())
            .chain(self.chunks.iter())
    }

    fn new(out: &Path) -> Self {
        IngestOutcome {
            quality: None,
            stats: None,
            quantiles: None,
            chunks: None,
            out: out.to_path_buf(),
        }
    }

    /// Whether `stats.json` was committed by this run's statistics passes.
    pub fn stats_committed(&self) -> bool {
        self.quantiles.as_ref().is_some_and(|q| q.committed)
    }
}

/// Options for a job whose config records a checksum of data derived by an
/// earlier pass: when only that checksum changed (a repaired input now
/// contributes), every unit is redone without asking for --force.
fn redo_if_derived_changed(
    job: &dyn Job,
    dir: &Path,
    keys: &[&str],
    opts: &RunOptions,
) -> Result<RunOptions, IngestError> {
    let mut opts = opts.clone();
    if let Some(mut old) = jobs::stored_config(dir)? {
        let new = job.config();
        let changed: Vec<&str> = keys
            .iter()
            .copied()
            .filter(|k| old.get(k) != new.get(k))
            .collect();
        for k in &changed {
            match new.get(k) {
                Some(v) => old[k] = v.clone(),
                None => {
                    old.as_object_mut().map(|o| o.remove(*k));
                }
            }
        }
        if !changed.is_empty() && old == new {
            tracing::warn!(
                "{}: {} changed: redoing every unit",
                job.kind(),
                changed.join(", ")
            );
            opts.force = true;
        }
    }
    Ok(opts)
}

/// Runs the quality pass when the config has one and hands its decisions
/// to the later passes; false when it did not commit (they must not run).
fn run_quality(
    plan: &IngestPlan,
    exec: &dyn Executor,
    opts: &RunOptions,
    outcome: &mut IngestOutcome,
) -> Result<bool, IngestError> {
    let Some(q) = plan.cfg.quality_pass() else {
        return Ok(true);
    };
    let job = QualityJob { plan, quality: q };
    let r = jobs::run(&job, &plan.job_dir("quality"), exec, opts).map_err(IngestError::Job)?;
    let committed = r.committed;
    outcome.quality = Some(r);
    if committed {
        // One plan runs one ingest; a second call decides the same.
        let _ = plan.quality.set(quality::decisions(plan)?);
    }
    Ok(committed)
}

/// Run the statistics passes only (`pipeline stats`): the histograms, then
/// the exact quantiles, which commit `stats.json`.
pub fn compute_stats(
    plan: &IngestPlan,
    exec: &dyn Executor,
    opts: &RunOptions,
) -> Result<IngestOutcome, IngestError> {
    std::fs::create_dir_all(&plan.out).map_err(|e| IngestError::io(&plan.out, e))?;
    let mut outcome = IngestOutcome::new(&plan.out);
    if !run_quality(plan, exec, opts, &mut outcome)? {
        return Ok(outcome);
    }
    stats_passes(plan, exec, opts, outcome)
}

/// The statistics pass, then the quantile pass that commits `stats.json`.
fn stats_passes(
    plan: &IngestPlan,
    exec: &dyn Executor,
    opts: &RunOptions,
    mut outcome: IngestOutcome,
) -> Result<IngestOutcome, IngestError> {
    let stats = StatsJob { plan };
    let dir = plan.job_dir("stats");
    let sopts = redo_if_derived_changed(&stats, &dir, &["quality_xxh3"], opts)?;
    let r = jobs::run(&stats, &dir, exec, &sopts).map_err(IngestError::Job)?;
    let committed = r.committed;
    outcome.stats = Some(r);
    if !committed {
        return Ok(outcome);
    }
    let job = QuantileJob::new(plan, outcome.stats.as_ref().expect("set above"))?;
    tracing::info!(
        "ingest.quantiles: {} target buckets; {} of {} units to re-read",
        job.targets.buckets(),
        job.units.len(),
        plan.units.len()
    );
    let dir = plan.job_dir("quantiles");
    let qopts = redo_if_derived_changed(&job, &dir, &["pass1_xxh3", "quality_xxh3"], opts)?;
    outcome.quantiles = Some(jobs::run(&job, &dir, exec, &qopts).map_err(IngestError::Job)?);
    Ok(outcome)
}

/// Run every pass (`pipeline ingest`). The chunk pass runs only once the
/// statistics are committed; a statistics pass with failed units still
/// commits (its stats cover the good episodes) unless over the failure budget.
pub fn ingest(
    plan: &IngestPlan,
    exec: &dyn Executor,
    opts: &RunOptions,
) -> Result<IngestOutcome, IngestError> {
    std::fs::create_dir_all(&plan.out).map_err(|e| IngestError::io(&plan.out, e))?;
    let (mut outcome, stats_path) = match &plan.cfg.stats_from {
        Some(p) => {
            let mut o = IngestOutcome::new(&plan.out);
            if !run_quality(plan, exec, opts, &mut o)? {
                return Ok(o);
            }
            (o, p.clone())
        }
        None => {
            let o = compute_stats(plan, exec, opts)?;
            if !o.stats_committed() {
                return Ok(o);
            }
            (o, plan.out.join(STATS_FILE))
        }
    };
    let stats = StatsFile::load(&stats_path)?;
    // Hash the file as stored: it is what the manifest points readers to.
    let bytes = std::fs::read(&stats_path).map_err(|e| IngestError::io(&stats_path, e))?;
    if plan.cfg.stats_from.is_some() {
        shards::fsio::write_atomic(&plan.out.join(STATS_FILE), &bytes)?;
    }
    let stats_failed = outcome
        .stats
        .iter()
        .flat_map(|r| &r.failed)
        .map(|e| (e.unit, e.clone()))
        .collect();
    let job = ChunkJob {
        plan,
        stats,
        stats_xxh3: shards::xxh3_hex(&bytes),
        stats_failed,
        units: chunk_units(plan)?,
    };
    // New statistics invalidate every chunk, but they are derived data, not
    // a config change.
    let dir = plan.job_dir("chunks");
    let chunk_opts = redo_if_derived_changed(&job, &dir, &["stats_xxh3", "quality_xxh3"], opts)?;
    outcome.chunks = Some(jobs::run(&job, &dir, exec, &chunk_opts).map_err(IngestError::Job)?);
    Ok(outcome)
}
