//! `pipeline report recon`: the reconstruction comparison behind the
//! tokenizer claim (FACT vs VQ-MSE of the same architecture vs FAST/FAST+
//! vs uniform binning) as a reproducible pipeline stage.
//!
//! Why it is shaped this way:
//! * The learned variants are expensive and independent, so they are units
//!   of one job (`report.train`, in `OUT/_jobs/report.train`) that a cluster
//!   executor can fan out; each unit is a `train-tokenizer` run, so a
//!   finished model is reused and an interrupted one resumes.
//! * FAST and binning fit in seconds, so they are fitted during evaluation
//!   on the same training chunks (split by episode) the learned models see:
//!   no stale artefacts to invalidate.
//! * Every number in `report.json` is a deterministic function of the data,
//!   the config and the seed; wall-clock rates live in `timings.json` so
//!   that `report.json` is byte-identical across reruns and worker counts.
//!
//! # Output directory
//!
//! ```text
//! OUT/
//!   report.json        every number + the config + the data's checksums
//!   timings.json       encode/decode chunks/s, fit and training wall time
//!   report.md          the tables and notes
//!   mse_vs_tokens.{png,svg}   MSE vs tokens per chunk, one line per family
//!   per_dim.{png,svg}  per-dimension MSE of the `per_dim` variants
//!   models/<name>/     train-tokenizer output of each FACT/VQ variant
//!   _jobs/report.train/   the training job's folder (plan, done markers)
//! ```

mod config;
mod eval;
mod markdown;
mod plot;
mod train_job;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

pub use config::{
    BinningFamily, Family, FastFamily, NeuralFamily, ReportConfig, ScoredSplit, VariantSpec,
};
pub use eval::{
    corrupt, score, Dist, ErrorSummary, Robustness, Scored, Units, VariantResult, VariantTiming,
};
pub use train_job::{model_dir, TrainJob, MODELS_DIR, TRAIN_JOB_KIND};

use crate::baselines::{Binning, Fast, FastConfig, GaussianReference, Pq};
use crate::chunk_data::{strided_subset, ChunkDataset, OwnedChunks};
use crate::{ActionTokenizer, Fact, ModelKind, TokenizeError, VqMse};

pub const REPORT_JSON: &str = "report.json";
pub const TIMINGS_JSON: &str = "timings.json";
pub const REPORT_MD: &str = "report.md";
pub const JOBS_DIR: &str = "_jobs";
pub const REPORT_FORMAT: &str = "tokenizer-recon-report";
pub const REPORT_VERSION: u32 = 1;

impl Scored for Fast {
    fn tokenizer(&self) -> &dyn ActionTokenizer {
        self
    }
    fn decode_detailed(
        &self,
        codes: &[Vec<u32>],
        _seed: u64,
    ) -> Result<(Vec<f32>, Vec<bool>), TokenizeError> {
        Fast::decode_detailed(self, codes)
    }
    fn out_of_range_decodes(&self, codes: &[Vec<u32>]) -> Result<Option<Vec<bool>>, TokenizeError> {
        Ok(Some(self.decode_checked(codes)?.out_of_range))
    }
}

impl Scored for Binning {
    fn tokenizer(&self) -> &dyn ActionTokenizer {
        self
    }
}

/// Run-time options that do not change report.json.
pub struct ReportOptions<'a> {
    pub executor: &'a dyn jobs::Executor,
    pub run: jobs::RunOptions,
    /// Threads scoring tokenizers in parallel.
    pub workers: usize,
}

/// The dataset the report was computed on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DataRecord {
    pub manifest_xxh3: String,
    pub stats_xxh3: String,
    pub horizon: usize,
    pub slots: usize,
    pub chunks: usize,
    pub episodes: usize,
    pub embodiments: Vec<String>,
    pub train_episodes: usize,
    pub train_chunks: usize,
    pub val_episodes: usize,
    pub val_chunks: usize,
    /// Validation chunks scored (at most `val_max_chunks`, spread evenly).
    pub val_chunks_used: usize,
    /// Training chunks FAST and binning were fitted on.
    pub fit_chunks: usize,
}

/// report.json.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub format: String,
    pub version: u32,
    pub config: Value,
    pub data: DataRecord,
    pub results: Vec<VariantResult>,
    /// Variants of the config that could not be produced, with the reason.
    pub skipped: Vec<String>,
    /// The Gaussian rate-distortion reference at each result's bits
    /// (baselines::GaussianReference, from the chunks FAST and binning are
    /// fitted on); None when they span several slot layouts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gaussian_rd: Option<GaussianRd>,
}

/// The reference of [`Report::gaussian_rd`]: per result, in result order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GaussianRd {
    /// Values per chunk the spectrum is over (H x active slots).
    pub values: usize,
    pub points: Vec<RdPoint>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RdPoint {
    pub name: String,
    pub bits_per_chunk: f64,
    /// MSE per value (normalized units) of the ideal Gaussian code at these bits.
    pub mse: f64,
}

/// The reference for `results`, or why there is none (pushed to `skipped`).
fn gaussian_rd(fit: &OwnedChunks, results: &[VariantResult]) -> Result<GaussianRd, String> {
    let r = GaussianReference::fit(&fit.batch()).map_err(|e| {
        format!(
            "Gaussian rate-distortion reference: needs one slot layout in the fitted chunks ({e})"
        )
    })?;
    let points = results
        .iter()
        .map(|v| RdPoint {
            name: v.name.clone(),
            bits_per_chunk: v.bits_per_chunk,
            mse: r.mse_at(v.bits_per_chunk),
        })
        .collect();
    Ok(GaussianRd {
        values: r.values(),
        points,
    })
}

/// What `recon_report` did.
pub struct ReportOutcome {
    pub report: Report,
    pub timings: Value,
    pub train_job: Option<jobs::JobReport>,
    pub out: PathBuf,
}

fn io_err(path: &Path, source: std::io::Error) -> TokenizeError {
    TokenizeError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn write_json(path: &Path, v: &impl Serialize) -> Result<(), TokenizeError> {
    let mut b = serde_json::to_vec_pretty(v)
        .map_err(|e| TokenizeError::InvalidInput(format!("serialising {}: {e}", path.display())))?;
    b.push(b'\n');
    Ok(shards::fsio::write_atomic(path, &b)?)
}

fn cfg_err(field: &str, reason: impl Into<String>) -> TokenizeError {
    TokenizeError::ConfigField {
        field: field.to_string(),
        reason: reason.into(),
    }
}

enum Built {
    Tok(Box<dyn Scored>, f64),
    /// Its training unit failed, or a baseline cannot be fitted with these
    /// settings (e.g. FAST's vocabulary smaller than its coefficient range).
    Skipped(String),
}

fn build(
    v: &VariantSpec,
    out: &Path,
    fit: &OwnedChunks,
    failed_units: &BTreeMap<String, String>,
) -> Result<Built, TokenizeError> {
    let t0 = Instant::now();
    let tok: Box<dyn Scored> = match v {
        VariantSpec::Neural { name, model, .. } => {
            if let Some(reason) = failed_units.get(name) {
                return Ok(Built::Skipped(format!("{name}: training failed: {reason}")));
            }
            let dir = model_dir(out, name);
            let f = Fact::load(&dir)?;
            if f.config() != model {
                return Err(TokenizeError::BadCheckpoint {
                    path: dir.join("config.json"),
                    reason: "the model does not match the report config".into(),
                });
            }
            match model.kind {
                ModelKind::Flow => Box::new(f),
                ModelKind::VqMse => {
                    Box::new(
                        VqMse::from_fact(f).map_err(|k| TokenizeError::BadCheckpoint {
                            path: dir.join("config.json"),
                            reason: format!("model.kind is {k:?}, expected vq"),
                        })?,
                    )
                }
            }
        }
        VariantSpec::Fast {
            name,
            scale,
            vocab_size,
            min_frequency,
            ..
        } => {
            let fc = FastConfig {
                scale: *scale,
                vocab_size: *vocab_size,
                min_frequency: *min_frequency,
            };
            match Fast::fit(&fc, &fit.batch()) {
                Ok(f) => Box::new(f),
                Err(e @ (TokenizeError::Config { .. } | TokenizeError::ConfigField { .. })) => {
                    return Ok(Built::Skipped(format!("{name}: cannot be fitted: {e}")))
                }
                Err(e) => return Err(e),
            }
        }
        VariantSpec::Binning { bins, .. } => Box::new(Binning::fit(*bins, &fit.batch())?),
        VariantSpec::Pq { name, config } => match Pq::fit(config, &fit.batch()) {
            Ok(p) => Box::new(p),
            Err(TokenizeError::InvalidInput(reason)) => {
                return Ok(Built::Skipped(format!(
                    "{name}: cannot be fitted: {reason}"
                )))
            }
            Err(e) => return Err(e),
        },
        VariantSpec::Pretrained { dir, .. } => crate::evaluate::open_model(dir)?.into_scored(),
    };
    Ok(Built::Tok(tok, t0.elapsed().as_secs_f64()))
}

/// Trains what is missing, scores every variant and writes the report.
pub fn recon_report(
    cfg: &ReportConfig,
    opts: &ReportOptions,
) -> Result<ReportOutcome, TokenizeError> {
    cfg.validate_own()?;
    let data_dir = cfg
        .data
        .clone()
        .ok_or_else(|| cfg_err("data", "no chunk dataset: set `data` in the config"))?;
    let out = cfg
        .out
        .clone()
        .ok_or_else(|| cfg_err("out", "no output directory: set `out` or pass --out"))?;
    let data = ChunkDataset::open(&data_dir)?;
    let (variants, mut skipped) = cfg.variants(data.horizon(), data.slots())?;
    check_per_dim(cfg, &variants, &skipped)?;
    std::fs::create_dir_all(&out).map_err(|e| io_err(&out, e))?;
    // 1. Train the FACT/VQ variants as units of one job.
    let (train_job, failed_units) = train_neural(cfg, opts, &data, &data_dir, &out, &variants)?;
    // 2. Data: the same split by episode as train-tokenizer.
    let scored = ScoredData::load(cfg, &data, &data_dir)?;
    // 3. Fit/load and score every variant.
    let (results, timings) = score_variants(cfg, opts, &variants, &out, &scored, &failed_units)?;
    skipped.extend(results.iter().filter_map(|r| r.as_ref().err().cloned()));
    let results: Vec<VariantResult> = results.into_iter().filter_map(Result::ok).collect();
    let gaussian_rd = gaussian_rd(&scored.fit, &results)
        .map_err(|why| skipped.push(why))
        .ok();
    let report = Report {
        format: REPORT_FORMAT.into(),
        version: REPORT_VERSION,
        config: cfg.recorded(),
        data: scored.record(&data),
        results,
        skipped,
        gaussian_rd,
    };
    let timings = json!({
        "threads": opts.workers.max(1),
        "variants": Value::Object(timings),
    });
    // 4. Files: JSON, figures, markdown.
    write_outputs(cfg, &out, &data_dir, &report, &timings)?;
    Ok(ReportOutcome {
        report,
        timings,
        train_job,
        out,
    })
}

/// Every `per_dim` entry must name a variant of the config.
fn check_per_dim(
    cfg: &ReportConfig,
    variants: &[VariantSpec],
    skipped: &[String],
) -> Result<(), TokenizeError> {
    for name in &cfg.per_dim {
        if !variants.iter().any(|v| v.name() == name)
            && !skipped.iter().any(|s| s.starts_with(&format!("{name}:")))
        {
            let names: Vec<&str> = variants.iter().map(|v| v.name()).collect();
            return Err(cfg_err(
                "per_dim",
                format!("{name} is not a variant of this config (variants: {names:?})"),
            ));
        }
    }
    Ok(())
}

/// Runs the training job of the neural variants (none: no job). A unit
/// that failed is reported per variant, not fatal; a job that did not
/// finish is.
fn train_neural(
    cfg: &ReportConfig,
    opts: &ReportOptions,
    data: &ChunkDataset,
    data_dir: &Path,
    out: &Path,
    variants: &[VariantSpec],
) -> Result<(Option<jobs::JobReport>, BTreeMap<String, String>), TokenizeError> {
    let neural: Vec<VariantSpec> = variants
        .iter()
        .filter(|v| matches!(v, VariantSpec::Neural { .. }))
        .cloned()
        .collect();
    let mut failed_units = BTreeMap::new();
    if neural.is_empty() {
        return Ok((None, failed_units));
    }
    let job = TrainJob {
        data: data_dir.to_path_buf(),
        manifest_xxh3: data.manifest_xxh3().to_string(),
        out: out.to_path_buf(),
        val_fraction: cfg.val_fraction,
        test_fraction: cfg.test_fraction,
        variants: neural,
        force: opts.run.force,
    };
    let job_dir = out.join(JOBS_DIR).join(TRAIN_JOB_KIND);
    let r = jobs::run(&job, &job_dir, opts.executor, &opts.run)?;
    if !r.committed {
        return Err(TokenizeError::InvalidInput(format!(
            "the {TRAIN_JOB_KIND} job did not finish ({} units failed, {} not run); see pipeline jobs status {}",
            r.failed.len(),
            r.not_run,
            job_dir.display()
        )));
    }
    for f in &r.failed {
        failed_units.insert(f.label.clone(), f.error.to_string());
    }
    Ok((Some(r), failed_units))
}

/// The chunks every variant is scored on (the configured split) and fitted
/// on (the training episodes), in memory, with the units to score in.
struct ScoredData {
    stats_bytes: Vec<u8>,
    set: crate::ChunkSet,
    split: crate::Split,
    val: OwnedChunks,
    fit: OwnedChunks,
    norms: Vec<records::Normalizer>,
}

impl ScoredData {
    fn load(
        cfg: &ReportConfig,
        data: &ChunkDataset,
        data_dir: &Path,
    ) -> Result<ScoredData, TokenizeError> {
        let stats = data.stats()?;
        let stats_path = data_dir.join(records::STATS_FILE);
        let stats_bytes = std::fs::read(&stats_path).map_err(|e| io_err(&stats_path, e))?;
        let set = data.load()?;
        let split = set.split3(cfg.val_fraction, cfg.test_fraction);
        let scored_rows = match cfg.split {
            ScoredSplit::Val => &split.val,
            ScoredSplit::Test => &split.test,
        };
        if scored_rows.is_empty() || split.train.is_empty() {
            return Err(TokenizeError::Data {
                path: data_dir.to_path_buf(),
                reason: format!(
                    "val_fraction {} / test_fraction {} leave {} training, {} validation and {} test episodes; the training and scored parts must be non-empty",
                    cfg.val_fraction, cfg.test_fraction, split.train_episodes, split.val_episodes, split.test_episodes
                ),
            });
        }
        let mut val = OwnedChunks::default();
        set.gather(&strided_subset(scored_rows, cfg.val_max_chunks), &mut val);
        let mut fit = OwnedChunks::default();
        set.gather(&strided_subset(&split.train, cfg.fit_max_chunks), &mut fit);
        let norms = crate::chunk_data::action_normalizers(&stats, &stats_path, &set.embodiments)?;
        Ok(ScoredData {
            stats_bytes,
            set,
            split,
            val,
            fit,
            norms,
        })
    }

    fn record(&self, data: &ChunkDataset) -> DataRecord {
        DataRecord {
            manifest_xxh3: data.manifest_xxh3().to_string(),
            stats_xxh3: shards::xxh3_hex(&self.stats_bytes),
            horizon: data.horizon(),
            slots: data.slots(),
            chunks: self.set.len(),
            episodes: self.set.episodes.len(),
            embodiments: self.set.embodiments.clone(),
            train_episodes: self.split.train_episodes,
            train_chunks: self.split.train.len(),
            val_episodes: self.split.val_episodes,
            val_chunks: self.split.val.len(),
            val_chunks_used: self.val.n,
            fit_chunks: self.fit.n,
        }
    }
}

/// A variant's result, or why it was skipped.
type VariantOutcome = Result<VariantResult, String>;

/// Fits or loads and scores every variant on `workers` threads; results
/// come back in config order whatever the scheduling, with each variant's
/// timings.
fn score_variants(
    cfg: &ReportConfig,
    opts: &ReportOptions,
    variants: &[VariantSpec],
    out: &Path,
    data: &ScoredData,
    failed_units: &BTreeMap<String, String>,
) -> Result<(Vec<VariantOutcome>, serde_json::Map<String, Value>), TokenizeError> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.workers.max(1))
        .build()
        .map_err(|e| TokenizeError::InvalidInput(format!("thread pool: {e}")))?;
    let units = eval::Units {
        embodiments: &data.set.embodiments,
        norms: &data.norms,
    };
    type Scoredv = Result<Result<(VariantResult, VariantTiming, f64), String>, TokenizeError>;
    let scored: Vec<(String, Scoredv)> = pool.install(|| {
        variants
            .par_iter()
            .map(|v| {
                let r = (|| -> Scoredv {
                    match build(v, out, &data.fit, failed_units)? {
                        Built::Skipped(why) => Ok(Err(why)),
                        Built::Tok(tok, fit_s) => {
                            tracing::info!("scoring {}", v.name());
                            let (res, t) = eval::score(
                                v.name(),
                                v.family(),
                                v.setting(),
                                tok.as_ref(),
                                &data.val,
                                &units,
                                cfg.seed,
                            )?;
                            Ok(Ok((res, t, fit_s)))
                        }
                    }
                })();
                (v.name().to_string(), r)
            })
            .collect()
    });
    let mut results = Vec::new();
    let mut timings = serde_json::Map::new();
    for (name, r) in scored {
        match r? {
            Ok((res, t, fit_s)) => {
                let tv = variant_timing(out, &name, &t, fit_s, failed_units);
                timings.insert(name, tv);
                results.push(Ok(res));
            }
            Err(why) => results.push(Err(why)),
        }
    }
    Ok((results, timings))
}

/// The timings entry of one variant, with its training speed when it was
/// trained here.
fn variant_timing(
    out: &Path,
    name: &str,
    t: &VariantTiming,
    fit_s: f64,
    failed_units: &BTreeMap<String, String>,
) -> Value {
    let mut tv = serde_json::to_value(t).unwrap_or(Value::Null);
    tv["fit_or_load_s"] = json!(fit_s);
    if let Some(reason) = failed_units.get(name) {
        tv["note"] = json!(reason);
    }
    let tr = model_dir(out, name).join(crate::train_stage::REPORT_FILE);
    if let Ok(b) = std::fs::read(&tr) {
        if let Ok(v) = serde_json::from_slice::<Value>(&b) {
            tv["train_wall_s_total"] = v["wall_s_total"].clone();
            tv["train_steps_per_s"] = v["steps_per_s"].clone();
        }
    }
    tv
}

/// `report.json`, `timings.json`, the figures (SVG and PNG) and `report.md`.
fn write_outputs(
    cfg: &ReportConfig,
    out: &Path,
    data_dir: &Path,
    report: &Report,
    timings: &Value,
) -> Result<(), TokenizeError> {
    write_json(&out.join(REPORT_JSON), report)?;
    write_json(&out.join(TIMINGS_JSON), timings)?;
    let per_dim: Vec<&VariantResult> = cfg
        .per_dim
        .iter()
        .filter_map(|n| report.results.iter().find(|r| &r.name == n))
        .collect();
    for (stem, fig) in [
        ("mse_vs_tokens", plot::Figure::MseVsTokens(&report.results)),
        ("per_dim", plot::Figure::PerDim(&per_dim)),
    ] {
        let svg = plot::svg(&fig)?;
        shards::fsio::write_atomic(&out.join(format!("{stem}.svg")), svg.as_bytes())?;
        let png = plot::png(&fig)?;
        shards::fsio::write_atomic(&out.join(format!("{stem}.png")), &png)?;
    }
    let md = markdown::render(report, timings, data_dir);
    shards::fsio::write_atomic(&out.join(REPORT_MD), md.as_bytes())?;
    Ok(())
}
