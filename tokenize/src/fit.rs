//! `pipeline fit-tokenizer`: a tokenizer that is fitted, not trained (the
//! PCA+PQ classical code), fitted on the training episodes of a chunk
//! dataset and saved as a model folder every command accepts.
//!
//! Why a stage of its own: `eval-tokenizer`, `report recon --pretrained`
//! and the study need the classical code as a model folder with the same
//! episode split as the FACT checkpoints it is compared with, so that
//! "test" means the same episodes. The folder holds the tokenizer's files,
//! `stats.json` (the units it works in, like `train-tokenizer`'s output)
//! and `run.json` (the dataset's identity, the split and the config).

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::baselines::{Pq, PqConfig};
use crate::chunk_data::{data_err, ChunkDataset, OwnedChunks};
use crate::train_stage::RUN_FILE;
use crate::{ActionTokenizer, TokenizeError};

const RUN_FORMAT: &str = "pq-fit-run";

/// What `fit-tokenizer` fits, on which episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitConfig {
    pub pq: PqConfig,
    pub val_fraction: f64,
    pub test_fraction: f64,
}

#[derive(Serialize)]
struct RunFile<'a> {
    format: &'a str,
    version: u32,
    config: RunConfig<'a>,
}

#[derive(Serialize)]
struct RunConfig<'a> {
    data: DataId<'a>,
    pq: &'a PqConfig,
    val_fraction: f64,
    test_fraction: f64,
}

#[derive(Serialize)]
struct DataId<'a> {
    manifest_xxh3: &'a str,
}

/// What was fitted.
#[derive(Clone, Debug, Serialize)]
pub struct FitOutcome {
    pub out: PathBuf,
    pub tokenizer: String,
    pub train_chunks: usize,
    pub train_episodes: usize,
    pub fit_s: f64,
    /// Share of the training variance the kept axes hold.
    pub variance_kept: f64,
}

/// Fits on `data_dir`'s training episodes and writes the model folder `out`.
pub fn fit_tokenizer(
    cfg: &FitConfig,
    data_dir: &Path,
    out: &Path,
) -> Result<FitOutcome, TokenizeError> {
    let bad_fraction = |f: f64| !(0.0..1.0).contains(&f);
    if bad_fraction(cfg.val_fraction)
        || bad_fraction(cfg.test_fraction)
        || cfg.val_fraction + cfg.test_fraction >= 1.0
    {
        return Err(TokenizeError::ConfigField {
            field: "val_fraction".into(),
            reason: format!(
                "val {} + test {} must leave episodes to fit on",
                cfg.val_fraction, cfg.test_fraction
            ),
        });
    }
    let data = ChunkDataset::open(data_dir)?;
    let set = data.load()?;
    // Both fractions 0: fit on every episode (the split would still hold
    // one back for validation).
    let (rows, episodes) = if cfg.val_fraction == 0.0 && cfg.test_fraction == 0.0 {
        ((0..set.len()).collect(), set.episodes.len())
    } else {
        let split = set.split3(cfg.val_fraction, cfg.test_fraction);
        (split.train, split.train_episodes)
    };
    if rows.is_empty() {
        return Err(data_err(data_dir, "the split leaves no training chunks"));
    }
    let mut train = OwnedChunks::default();
    set.gather(&rows, &mut train);
    let t0 = Instant::now();
    let pq = Pq::fit(&cfg.pq, &train.batch()).map_err(|e| match e {
        TokenizeError::InvalidInput(reason) => data_err(data_dir, reason),
        other => other,
    })?;
    let fit_s = t0.elapsed().as_secs_f64();
    pq.save(out)?;
    let stats =
        std::fs::read(data_dir.join(records::STATS_FILE)).map_err(|source| TokenizeError::Io {
            path: data_dir.join(records::STATS_FILE),
            source,
        })?;
    shards::fsio::write_atomic(&out.join(records::STATS_FILE), &stats)?;
    let run = RunFile {
        format: RUN_FORMAT,
        version: 1,
        config: RunConfig {
            data: DataId {
                manifest_xxh3: data.manifest_xxh3(),
            },
            pq: &cfg.pq,
            val_fraction: cfg.val_fraction,
            test_fraction: cfg.test_fraction,
        },
    };
    let mut bytes = serde_json::to_vec_pretty(&run).expect("plain struct serializes");
    bytes.push(b'\n');
    shards::fsio::write_atomic(&out.join(RUN_FILE), &bytes)?;
    let kept: f64 = pq.variances().iter().sum();
    Ok(FitOutcome {
        out: out.to_path_buf(),
        tokenizer: pq.id(),
        train_chunks: train.n,
        train_episodes: episodes,
        fit_s,
        variance_kept: kept / pq.total_variance().max(f64::MIN_POSITIVE),
    })
}
