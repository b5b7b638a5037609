//! The quality pass of `pipeline ingest`: runs before the statistics when
//! the config asks for `quality.json` or filters on the data, over the same
//! units. Each unit reads its episodes in raw units (NaN and Inf let
//! through, so such an episode is measured and can be dropped rather than
//! fail its unit) and records one [`EpisodeQuality`] per episode in its
//! marker. The commit walks them in plan order, decides `[filter]`'s data
//! rules (a duplicate is a later episode with an earlier kept one's
//! `content_xxh3`, so which copy stays does not depend on the workers) and
//! writes `quality.json`; the later passes then skip the dropped episodes,
//! so they enter neither the statistics nor the chunks.
//!
//! It reads the sources directly, not through the episode cache: the cache
//! holds validated episodes for the later passes, and these may not be.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use jobs::{
    ErrorRecord, Job, JobError, UnitContext, UnitFailure, UnitOutput, UnitRecord, UnitSpec,
};
use records::{EpisodeQuality, QualityFile, QUALITY_FILE};
use serde_json::{json, Value};

use super::ingest::IngestPlan;
use crate::sources::allowing_non_finite;
use crate::transform::quality::measure;
use crate::{FilterConfig, QualityConfig};

/// What the committed quality pass decided, read back from `quality.json`.
#[derive(Debug, Default)]
pub struct QualityDecisions {
    /// `(source index, episode)` the later passes skip.
    pub skip: BTreeSet<(usize, i64)>,
    /// `{source, episode, frames, reason}` of each, in plan order.
    pub dropped: Vec<Value>,
    /// xxh3 of `quality.json`: the later passes' configs carry it.
    pub xxh3: String,
}

pub struct QualityJob<'a> {
    pub plan: &'a IngestPlan,
    pub quality: QualityConfig,
}

impl Job for QualityJob<'_> {
    fn kind(&self) -> &str {
        "ingest.quality"
    }
    fn config(&self) -> Value {
        self.plan.with_filter(json!({
            "sources": self.plan.cfg.sources,
            "units": self.plan.cfg.units,
            "quality": self.quality,
        }))
    }
    fn output_root(&self) -> PathBuf {
        self.plan.out.clone()
    }
    fn plan(&self) -> Result<Vec<UnitSpec>, JobError> {
        Ok(self.plan.units().to_vec())
    }
    fn run_unit(&self, unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutput, UnitFailure> {
        let (si, eps) = self.plan.unit_refs(unit)?;
        let src = &self.plan.sources()[si];
        let files: BTreeMap<i64, &str> = eps.iter().map(|e| (e.index, e.file.as_str())).collect();
        let (mut inputs, mut measured) = (Vec::new(), Vec::new());
        allowing_non_finite(|| {
            src.read(&eps, &mut inputs, &mut |ep| {
                let file = files.get(&ep.index).copied().unwrap_or_default();
                measured.push(measure(&ep, src.fps(), &self.quality, src.name(), file));
                ctx.add_items(ep.frames() as u64);
                Ok(())
            })
        })
        .map_err(|e| e.to_failure())?;
        let frames = measured.iter().map(|q| q.frames).sum();
        Ok(UnitOutput {
            files: Vec::new(),
            rows: measured.len() as u64,
            items: frames,
            data: json!({ "episodes": measured, "inputs": inputs }),
        })
    }
    fn commit(&self, done: &[UnitRecord], _failed: &[ErrorRecord]) -> Result<(), JobError> {
        let mut all: Vec<EpisodeQuality> = Vec::new();
        for d in done {
            let eps: Vec<EpisodeQuality> =
                serde_json::from_value(d.output.data["episodes"].clone())
                    .map_err(|e| JobError::Commit(format!("unit {}: episodes: {e}", d.unit)))?;
            all.extend(eps);
        }
        decide(&self.plan.cfg.filter, &self.quality, &mut all);
        let file = QualityFile::new(self.quality.idle_tolerance, self.quality.gap_factor, all);
        let mut bytes = serde_json::to_vec_pretty(&file).expect("quality serializes");
        bytes.push(b'\n');
        shards::fsio::write_atomic(&self.plan.out.join(QUALITY_FILE), &bytes)?;
        Ok(())
    }
    fn clear_outputs(&self) -> Result<(), JobError> {
        jobs::remove_if_exists(&self.plan.out.join(QUALITY_FILE))
    }
}

/// Sets `dropped` on each episode a data rule of `filter` drops, in order:
/// non-finite values, gaps, idle share, then duplicates of an earlier kept
/// episode.
fn decide(filter: &FilterConfig, q: &QualityConfig, all: &mut [EpisodeQuality]) {
    let mut seen: BTreeMap<String, String> = BTreeMap::new();
    for e in all.iter_mut() {
        e.dropped = data_reason(filter, q, e);
        if e.dropped.is_some() || !filter.drop_duplicates {
            continue;
        }
        let me = format!("{}/{}", e.source, e.episode);
        match seen.get(&e.content_xxh3) {
            Some(first) => {
                e.dropped = Some(format!(
                    "duplicate of {first} (content xxh3 {})",
                    e.content_xxh3
                ))
            }
            None => {
                seen.insert(e.content_xxh3.clone(), me);
            }
        }
    }
}

fn data_reason(filter: &FilterConfig, q: &QualityConfig, e: &EpisodeQuality) -> Option<String> {
    if let Some(what) = e.non_finite.as_ref().filter(|_| filter.drop_non_finite) {
        return Some(format!("non-finite: {what} (filter.drop_non_finite)"));
    }
    if filter.drop_gaps && e.gaps > 0 {
        return Some(format!(
            "gaps: {} step(s) longer than {} control periods, the longest {:.4} s (filter.drop_gaps)",
            e.gaps, q.gap_factor, e.max_step_s
        ));
    }
    match filter.max_idle_fraction {
        Some(m) if e.idle_fraction > m => Some(format!(
            "idle: {:.4} of the steps, filter.max_idle_fraction is {m}",
            e.idle_fraction
        )),
        _ => None,
    }
}

/// Reads the committed `quality.json` of `plan` into what the later passes
/// need.
pub fn decisions(plan: &IngestPlan) -> Result<QualityDecisions, crate::IngestError> {
    let path = plan.out.join(QUALITY_FILE);
    let bytes = std::fs::read(&path).map_err(|e| crate::IngestError::io(&path, e))?;
    let file = QualityFile::load(&path)?;
    let index: BTreeMap<&str, usize> = plan
        .sources()
        .iter()
        .enumerate()
        .map(|(i, s)| (s.name(), i))
        .collect();
    let mut out = QualityDecisions {
        xxh3: shards::xxh3_hex(&bytes),
        ..Default::default()
    };
    for e in &file.episodes {
        let (Some(reason), Some(&si)) = (&e.dropped, index.get(e.source.as_str())) else {
            continue;
        };
        out.skip.insert((si, e.episode));
        out.dropped.push(json!({
            "source": e.source, "episode": e.episode, "frames": e.frames, "reason": reason,
        }));
    }
    Ok(out)
}
