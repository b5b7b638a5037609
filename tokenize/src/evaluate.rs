//! `pipeline eval-tokenizer`: one trained tokenizer scored on a chunk
//! dataset, on the same episode split it was trained with.
//!
//! Why a command of its own: the report trains and fits its variants, but a
//! user with a shipped checkpoint needs the numbers of *that* model on
//! *their* data, in seconds, and the recipe study needs them on the test
//! episodes that no choice saw. The split comes from the model folder's
//! `run.json` (written by `train-tokenizer` and `fit-tokenizer`), so "test"
//! means the same episodes the model was kept away from. Every model kind
//! opens through [`open_model`] and is scored by the report's own
//! [`score`], so the numbers are comparable with `report.json`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::baselines::{Binning, Fast, Pq};
use crate::chunk_data::{strided_subset, ChunkDataset, OwnedChunks};
use crate::report::{score, Family, Scored, Units, VariantResult, VariantTiming};
use crate::{ActionTokenizer, DecodeOptions, Fact, ModelKind, TokenizeError, VqMse};

/// A tokenizer loaded from its folder, whatever its kind.
pub enum Model {
    Fact(Fact),
    VqMse(VqMse),
    /// Boxed: a fitted FAST tokenizer is several times larger than the others.
    Fast(Box<Fast>),
    Binning(Binning),
    Pq(Pq),
}

impl Model {
    pub fn family(&self) -> Family {
        match self {
            Model::Fact(_) => Family::Fact,
            Model::VqMse(_) => Family::VqMse,
            Model::Fast(f) if f.config().is_fast_plus() => Family::FastPlus,
            Model::Fast(_) => Family::Fast,
            Model::Binning(_) => Family::Binning,
            Model::Pq(_) => Family::Pq,
        }
    }

    pub fn tokenizer(&self) -> &dyn ActionTokenizer {
        match self {
            Model::Fact(m) => m,
            Model::VqMse(m) => m,
            Model::Fast(m) => m.as_ref(),
            Model::Binning(m) => m,
            Model::Pq(m) => m,
        }
    }

    /// The model as the report scores it.
    pub fn into_scored(self) -> Box<dyn Scored> {
        match self {
            Model::Fact(m) => Box::new(m),
            Model::VqMse(m) => Box::new(m),
            Model::Fast(m) => m,
            Model::Binning(m) => Box::new(m),
            Model::Pq(m) => Box::new(m),
        }
    }

    fn scored(&self) -> &dyn Scored {
        match self {
            Model::Fact(m) => m,
            Model::VqMse(m) => m,
            Model::Fast(m) => m.as_ref(),
            Model::Binning(m) => m,
            Model::Pq(m) => m,
        }
    }
}

/// Opens a model folder by the files it holds: `config.json` (a FACT or
/// VQ checkpoint), `fast.json` (FAST / FAST+), `binning.json` or `pq.json`
/// (PCA+PQ).
pub fn open_model(dir: &Path) -> Result<Model, TokenizeError> {
    if dir.join("config.json").is_file() {
        let fact = Fact::load(dir)?;
        if fact.config().bottleneck == crate::Bottleneck::None {
            return Err(TokenizeError::BadCheckpoint {
                path: dir.join("config.json"),
                reason: "a `bottleneck = \"none\"` model is a diagnostic without codes; its numbers are in its train_report.json".into(),
            });
        }
        return Ok(match fact.config().kind {
            ModelKind::Flow => Model::Fact(fact),
            ModelKind::VqMse => Model::VqMse(VqMse::from_fact(fact).expect("kind checked")),
        });
    }
    if dir.join(crate::baselines::fast::META_FILE).is_file() {
        return Ok(Model::Fast(Box::new(Fast::load(dir)?)));
    }
    if dir.join(crate::baselines::binning::FILE).is_file() {
        return Ok(Model::Binning(Binning::load(dir)?));
    }
    if dir.join(crate::baselines::pq::META_FILE).is_file() {
        return Ok(Model::Pq(Pq::load(dir)?));
    }
    Err(TokenizeError::BadCheckpoint {
        path: dir.to_path_buf(),
        reason: "not a tokenizer folder: no config.json (FACT/VQ), fast.json (FAST), binning.json or pq.json (PCA+PQ)".into(),
    })
}

/// Which episodes to score.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SplitPart {
    Val,
    Test,
    All,
}

impl std::str::FromStr for SplitPart {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "val" => Ok(SplitPart::Val),
            "test" => Ok(SplitPart::Test),
            "all" => Ok(SplitPart::All),
            _ => Err(format!("split must be val, test or all, got {s:?}")),
        }
    }
}

/// The episode split a model was trained with (from its `run.json`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplitFractions {
    pub val_fraction: f64,
    pub test_fraction: f64,
}

impl SplitFractions {
    /// Reads `dir/run.json`: `config.val_fraction` and, when present,
    /// `config.test_fraction` (absent = 0).
    pub fn of_model(dir: &Path) -> Result<Option<SplitFractions>, TokenizeError> {
        let path = dir.join(crate::train_stage::RUN_FILE);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(source) => return Err(TokenizeError::Io { path, source }),
        };
        let v: Value = serde_json::from_slice(&bytes).map_err(|e| TokenizeError::Data {
            path: path.clone(),
            reason: format!("unreadable: {e}"),
        })?;
        let cfg = &v["config"];
        let val = cfg["val_fraction"]
            .as_f64()
            .ok_or_else(|| TokenizeError::Data {
                path: path.clone(),
                reason: "config.val_fraction is missing".into(),
            })?;
        Ok(Some(SplitFractions {
            val_fraction: val,
            test_fraction: cfg["test_fraction"].as_f64().unwrap_or(0.0),
        }))
    }
}

/// What to score and how.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub split: SplitPart,
    /// Overrides the model's `run.json` split (required when it has none).
    pub fractions: Option<SplitFractions>,
    /// At most this many chunks, spread evenly (None = all).
    pub max_chunks: Option<usize>,
    /// FACT only: decode with these options instead of the model's own.
    pub decode: Option<DecodeOptions>,
    /// Decode noise and the corruption test.
    pub seed: u64,
}

/// `eval-tokenizer`'s JSON output.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub format: String,
    pub version: u32,
    pub model: String,
    pub data: String,
    pub data_manifest_xxh3: String,
    pub split: SplitPart,
    pub fractions: SplitFractions,
    pub episodes: usize,
    /// FACT decode settings used (null for the other kinds).
    pub decode: Option<Value>,
    pub result: VariantResult,
    pub timing: VariantTiming,
}

/// A FACT model decoding with explicit options.
struct WithDecode<'a> {
    fact: &'a Fact,
    opts: DecodeOptions,
}

impl ActionTokenizer for WithDecode<'_> {
    fn id(&self) -> String {
        self.fact.id()
    }
    fn code_len(&self) -> Option<usize> {
        self.fact.code_len()
    }
    fn vocab_size(&self) -> usize {
        self.fact.vocab_size()
    }
    fn encode(&self, chunks: &crate::ChunkBatch) -> Result<Vec<Vec<u32>>, TokenizeError> {
        self.fact.encode(chunks)
    }
    fn decode(&self, codes: &[Vec<u32>], _seed: u64) -> Result<Vec<f32>, TokenizeError> {
        self.fact.decode_with(codes, &self.opts)
    }
}

impl Scored for WithDecode<'_> {
    fn tokenizer(&self) -> &dyn ActionTokenizer {
        self
    }
}

fn decode_json(o: &DecodeOptions) -> Value {
    serde_json::json!({
        "steps": o.steps,
        "noise": match o.noise {
            crate::DecodeNoise::Mean => Value::from("mean"),
            crate::DecodeNoise::Seeded(s) => Value::from(format!("seed:{s}")),
        },
        "solver": o.solver,
        "grid_shift": o.grid_shift,
    })
}

/// Scores the model in `model_dir` on `data_dir` (see the module docs).
pub fn eval_tokenizer(
    model_dir: &Path,
    data_dir: &Path,
    opts: &EvalOptions,
) -> Result<EvalReport, TokenizeError> {
    let model = open_model(model_dir)?;
    let fractions = match opts.fractions {
        Some(f) => f,
        None => SplitFractions::of_model(model_dir)?.ok_or_else(|| TokenizeError::Data {
            path: model_dir.to_path_buf(),
            reason: "no run.json saying which episodes the model was trained on: pass --val-fraction and --test-fraction".into(),
        })?,
    };
    let data = ChunkDataset::open(data_dir)?;
    let stats = data.stats()?;
    let set = data.load()?;
    let split = set.split3(fractions.val_fraction, fractions.test_fraction);
    let (rows, episodes) = match opts.split {
        SplitPart::Val => (split.val, split.val_episodes),
        SplitPart::Test => (split.test, split.test_episodes),
        SplitPart::All => ((0..set.len()).collect(), set.episodes.len()),
    };
    if rows.is_empty() {
        return Err(TokenizeError::Data {
            path: data_dir.to_path_buf(),
            reason: format!(
                "the {:?} part of the split (val {}, test {}) has no chunks",
                opts.split, fractions.val_fraction, fractions.test_fraction
            ),
        });
    }
    let rows = match opts.max_chunks {
        Some(m) => strided_subset(&rows, m),
        None => rows,
    };
    let mut chunks = OwnedChunks::default();
    set.gather(&rows, &mut chunks);
    let stats_path = data_dir.join(records::STATS_FILE);
    let norms = crate::chunk_data::action_normalizers(&stats, &stats_path, &set.embodiments)?;
    let units = Units {
        embodiments: &set.embodiments,
        norms: &norms,
    };
    let name = model_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model".into());
    let (decode, scored): (Option<Value>, Box<dyn Scored + '_>) = match (&model, opts.decode) {
        (Model::Fact(f), Some(o)) => (
            Some(decode_json(&o)),
            Box::new(WithDecode { fact: f, opts: o }),
        ),
        (Model::Fact(f), None) => (
            Some(decode_json(&f.default_decode_options(opts.seed))),
            Box::new(WithDecode {
                fact: f,
                opts: f.default_decode_options(opts.seed),
            }),
        ),
        (_, _) => (None, Box::new(ScoredRef(model.scored()))),
    };
    let (result, timing) = score(
        &name,
        model.family(),
        Value::Null,
        scored.as_ref(),
        &chunks,
        &units,
        opts.seed,
    )?;
    Ok(EvalReport {
        format: "tokenizer-eval".into(),
        version: 1,
        model: model_dir.display().to_string(),
        data: data_dir.display().to_string(),
        data_manifest_xxh3: data.manifest_xxh3().to_string(),
        split: opts.split,
        fractions,
        episodes,
        decode,
        result,
        timing,
    })
}

/// Borrowed [`Scored`] (the report scores owned values).
struct ScoredRef<'a>(&'a dyn Scored);

impl Scored for ScoredRef<'_> {
    fn tokenizer(&self) -> &dyn ActionTokenizer {
        self.0.tokenizer()
    }
    fn decode_detailed(
        &self,
        codes: &[Vec<u32>],
        seed: u64,
    ) -> Result<(Vec<f32>, Vec<bool>), TokenizeError> {
        self.0.decode_detailed(codes, seed)
    }
    fn out_of_range_decodes(&self, codes: &[Vec<u32>]) -> Result<Option<Vec<bool>>, TokenizeError> {
        self.0.out_of_range_decodes(codes)
    }
}

/// Where `eval-tokenizer --json` would conventionally go for a model.
pub fn default_json_path(model_dir: &Path, split: SplitPart) -> PathBuf {
    model_dir.join(format!(
        "eval-{}.json",
        match split {
            SplitPart::Val => "val",
            SplitPart::Test => "test",
            SplitPart::All => "all",
        }
    ))
}
