//! The `report recon` config file: which tokenizers, which settings, how
//! the FACT and VQ variants are trained.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::baselines::PqConfig;
use crate::{FactConfig, ModelKind, TokenizeError, TrainConfig};

fn cfg_err(field: impl Into<String>, reason: impl Into<String>) -> TokenizeError {
    TokenizeError::ConfigField {
        field: field.into(),
        reason: reason.into(),
    }
}

fn d_val_fraction() -> f64 {
    0.1
}
fn is_zero(v: &f64) -> bool {
    *v == 0.0
}
fn is_val(s: &ScoredSplit) -> bool {
    *s == ScoredSplit::Val
}

/// The held-out part a report scores.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScoredSplit {
    #[default]
    Val,
    Test,
}
fn d_val_max_chunks() -> usize {
    1024
}
fn d_fit_max_chunks() -> usize {
    20_000
}
fn d_code_lens() -> Vec<usize> {
    vec![4, 8, 16, 32]
}
fn d_checkpoint_every() -> usize {
    100
}
fn d_scales() -> Vec<f64> {
    vec![2.0, 5.0, 10.0, 20.0, 50.0]
}
fn d_vocab() -> usize {
    1024
}
fn d_min_frequency() -> u64 {
    2
}
fn d_true() -> bool {
    true
}
fn d_bins() -> Vec<usize> {
    vec![256]
}
fn d_per_dim() -> Vec<String> {
    ["fact-L8", "vq-L8", "fast+", "binning-256"]
        .map(String::from)
        .to_vec()
}
fn d_vq() -> NeuralFamily {
    NeuralFamily::default()
}

/// A learned family (FACT or VQ): one model per code length.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NeuralFamily {
    /// L values to train; empty disables the family.
    #[serde(default = "d_code_lens")]
    pub code_lens: Vec<usize>,
    /// Architecture; `code_len` is set per variant, H and S come from the data.
    #[serde(default)]
    pub model: FactConfig,
    #[serde(default)]
    pub train: TrainConfig,
    /// Step checkpoints of every variant (0 = only at the end).
    #[serde(default = "d_checkpoint_every")]
    pub checkpoint_every: usize,
}

impl Default for NeuralFamily {
    fn default() -> Self {
        NeuralFamily {
            code_lens: d_code_lens(),
            model: FactConfig::default(),
            train: TrainConfig::default(),
            checkpoint_every: d_checkpoint_every(),
        }
    }
}

/// FAST: DCT + scale + round + BPE, fitted on the training chunks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FastFamily {
    /// DCT coefficient scales swept at `vocab_size`; empty disables the sweep.
    #[serde(default = "d_scales")]
    pub scales: Vec<f64>,
    #[serde(default = "d_vocab")]
    pub vocab_size: usize,
    #[serde(default = "d_min_frequency")]
    pub min_frequency: u64,
    /// Also evaluate the FAST+ recipe (scale 10, vocab 2048) as `fast+`.
    #[serde(default = "d_true")]
    pub fast_plus: bool,
}

impl Default for FastFamily {
    fn default() -> Self {
        FastFamily {
            scales: d_scales(),
            vocab_size: d_vocab(),
            min_frequency: d_min_frequency(),
            fast_plus: true,
        }
    }
}

/// Per-dimension uniform binning of every value.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BinningFamily {
    /// Bin counts; empty disables the family.
    #[serde(default = "d_bins")]
    pub bins: Vec<usize>,
}

impl Default for BinningFamily {
    fn default() -> Self {
        BinningFamily { bins: d_bins() }
    }
}

/// The `pipeline report recon` config file (TOML).
/// The classical code (PCA+PQ), one variant per code length; the rest of
/// the PQ config (axes, dealing, seed) is its default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PqFamily {
    pub code_lens: Vec<usize>,
    pub codebook: usize,
    pub iterations: usize,
}

impl Default for PqFamily {
    fn default() -> Self {
        let d = PqConfig::default();
        PqFamily {
            code_lens: Vec::new(),
            codebook: d.codebook,
            iterations: d.iterations,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportConfig {
    /// The `action_chunks` dataset (relative to the config file).
    #[serde(default)]
    pub data: Option<PathBuf>,
    /// Output directory (relative to the config file).
    #[serde(default)]
    pub out: Option<PathBuf>,
    /// Fraction of episodes held out (split by episode, as train-tokenizer).
    #[serde(default = "d_val_fraction")]
    pub val_fraction: f64,
    /// Fraction of episodes held out as the test set (0 = none); the
    /// report's own models are trained with the same three-way split.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub test_fraction: f64,
    /// Which held-out episodes are scored: `val` or `test`.
    #[serde(default, skip_serializing_if = "is_val")]
    pub split: ScoredSplit,
    /// Model folders scored as they are, besides (or instead of) training
    /// (train-tokenizer outputs, FAST or binning folders; relative to the
    /// config file). Each is named by its folder name.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pretrained: Vec<PathBuf>,
    /// Held-out chunks evaluated (spread evenly over the validation split).
    #[serde(default = "d_val_max_chunks")]
    pub val_max_chunks: usize,
    /// Training chunks FAST and binning are fitted on (spread evenly).
    #[serde(default = "d_fit_max_chunks")]
    pub fit_max_chunks: usize,
    /// Seed of the decode noise and of the token-corruption test.
    #[serde(default)]
    pub seed: u64,
    /// Variants shown in the per-dimension plot (names as in report.json).
    #[serde(default = "d_per_dim")]
    pub per_dim: Vec<String>,
    #[serde(default)]
    pub fact: NeuralFamily,
    #[serde(default = "d_vq")]
    pub vq: NeuralFamily,
    #[serde(default)]
    pub fast: FastFamily,
    #[serde(default)]
    pub binning: BinningFamily,
    #[serde(default, skip_serializing_if = "is_default_pq")]
    pub pq: PqFamily,
}

fn is_default_pq(p: &PqFamily) -> bool {
    *p == PqFamily::default()
}

impl Default for ReportConfig {
    fn default() -> Self {
        ReportConfig {
            data: None,
            out: None,
            val_fraction: d_val_fraction(),
            test_fraction: 0.0,
            split: ScoredSplit::Val,
            pretrained: Vec::new(),
            val_max_chunks: d_val_max_chunks(),
            fit_max_chunks: d_fit_max_chunks(),
            seed: 0,
            per_dim: d_per_dim(),
            fact: NeuralFamily::default(),
            vq: NeuralFamily::default(),
            fast: FastFamily::default(),
            binning: BinningFamily::default(),
            pq: PqFamily::default(),
        }
    }
}

/// Which tokenizer family a variant belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    Fact,
    #[serde(rename = "vq")]
    VqMse,
    Fast,
    FastPlus,
    Binning,
    /// PCA + product quantization (the classical code).
    Pq,
}

impl Family {
    /// Display name in tables and plot legends.
    pub fn label(self) -> &'static str {
        match self {
            Family::Fact => "FACT",
            Family::VqMse => "VQ-MSE",
            Family::Fast => "FAST",
            Family::FastPlus => "FAST+",
            Family::Binning => "Binning",
            Family::Pq => "PCA+PQ",
        }
    }
}

/// One tokenizer x setting of the sweep.
#[derive(Clone, Debug, PartialEq)]
#[allow(clippy::large_enum_variant)] // a handful per report
pub enum VariantSpec {
    /// FACT or VQ: trained as a unit of the `report.train` job.
    Neural {
        name: String,
        family: Family,
        model: FactConfig,
        train: TrainConfig,
        checkpoint_every: usize,
    },
    Fast {
        name: String,
        family: Family,
        scale: f64,
        vocab_size: usize,
        min_frequency: u64,
    },
    Binning {
        name: String,
        bins: usize,
    },
    /// PCA+PQ, fitted on the fit chunks like FAST and binning.
    Pq {
        name: String,
        config: PqConfig,
    },
    /// A model folder scored as it is.
    Pretrained {
        name: String,
        family: Family,
        dir: PathBuf,
    },
}

impl VariantSpec {
    pub fn name(&self) -> &str {
        match self {
            VariantSpec::Neural { name, .. }
            | VariantSpec::Fast { name, .. }
            | VariantSpec::Binning { name, .. }
            | VariantSpec::Pq { name, .. }
            | VariantSpec::Pretrained { name, .. } => name,
        }
    }

    pub fn family(&self) -> Family {
        match self {
            VariantSpec::Neural { family, .. }
            | VariantSpec::Fast { family, .. }
            | VariantSpec::Pretrained { family, .. } => *family,
            VariantSpec::Binning { .. } => Family::Binning,
            VariantSpec::Pq { .. } => Family::Pq,
        }
    }

    /// The settings that define this variant, for report.json.
    pub fn setting(&self) -> serde_json::Value {
        match self {
            VariantSpec::Neural { model, train, .. } => serde_json::json!({
                "code_len": model.code_len,
                "code_bits": model.code_bits,
                "d_model": model.d_model,
                "enc_layers": model.enc_layers,
                "dec_layers": model.dec_layers,
                "steps": train.steps,
                "batch_size": train.batch_size,
                "lr": train.lr,
            }),
            VariantSpec::Fast {
                scale,
                vocab_size,
                min_frequency,
                ..
            } => serde_json::json!({
                "scale": scale,
                "vocab_size": vocab_size,
                "min_frequency": min_frequency,
            }),
            VariantSpec::Binning { bins, .. } => serde_json::json!({ "bins": bins }),
            VariantSpec::Pq { config, .. } => serde_json::json!(config),
            VariantSpec::Pretrained { dir, .. } => serde_json::json!({
                "pretrained": dir.file_name().map(|n| n.to_string_lossy().into_owned()),
            }),
        }
    }
}

fn fmt_scale(s: f64) -> String {
    format!("{s}")
}

impl ReportConfig {
    /// Parses a config file's text; relative paths resolve against `base`.
    pub fn from_toml(text: &str, origin: &Path, base: &Path) -> Result<Self, TokenizeError> {
        let mut cfg: ReportConfig = toml::from_str(text)
            .map_err(|e| cfg_err(origin.display().to_string(), e.to_string()))?;
        let raw: toml::Table = toml::from_str(text)
            .map_err(|e| cfg_err(origin.display().to_string(), e.to_string()))?;
        for fam in ["fact", "vq"] {
            let sect = raw.get(fam).and_then(|v| v.as_table());
            if sect
                .and_then(|s| s.get("train"))
                .and_then(|t| t.as_table())
                .is_some_and(|t| t.contains_key("checkpoint_every"))
            {
                return Err(cfg_err(
                    format!("{fam}.train.checkpoint_every"),
                    format!(
                        "set `{fam}.checkpoint_every` instead (it does not change the weights)"
                    ),
                ));
            }
            let model = sect.and_then(|s| s.get("model")).and_then(|m| m.as_table());
            for key in ["horizon", "slots", "code_len", "kind"] {
                if model.is_some_and(|m| m.contains_key(key)) {
                    let why = match key {
                        "code_len" => {
                            format!("set per variant: list the values in `{fam}.code_lens`")
                        }
                        "kind" => "implied by the section ([fact] = flow, [vq] = vq)".to_string(),
                        _ => "comes from the chunk dataset's manifest".to_string(),
                    };
                    return Err(cfg_err(format!("{fam}.model.{key}"), why));
                }
            }
        }
        for p in [&mut cfg.data, &mut cfg.out]
            .into_iter()
            .flatten()
            .chain(cfg.pretrained.iter_mut())
        {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        }
        cfg.fact.model.kind = ModelKind::Flow;
        cfg.vq.model.kind = ModelKind::VqMse;
        cfg.validate_own()?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Self, TokenizeError> {
        let text = std::fs::read_to_string(path).map_err(|e| TokenizeError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        Self::from_toml(&text, path, path.parent().unwrap_or(Path::new(".")))
    }

    /// Checks everything that does not need the dataset.
    pub fn validate_own(&self) -> Result<(), TokenizeError> {
        if !(self.val_fraction > 0.0 && self.val_fraction < 1.0) {
            return Err(cfg_err(
                "val_fraction",
                format!("must be in (0, 1), got {}", self.val_fraction),
            ));
        }
        if !(self.test_fraction >= 0.0 && self.val_fraction + self.test_fraction < 1.0) {
            return Err(cfg_err(
                "test_fraction",
                format!(
                    "must be >= 0 with val_fraction + test_fraction < 1, got {}",
                    self.test_fraction
                ),
            ));
        }
        if self.split == ScoredSplit::Test && self.test_fraction == 0.0 {
            return Err(cfg_err(
                "split",
                "\"test\" needs a test_fraction > 0 (the episodes no choice saw)",
            ));
        }
        if self.val_max_chunks == 0 {
            return Err(cfg_err("val_max_chunks", "must be >= 1"));
        }
        if self.fit_max_chunks == 0 {
            return Err(cfg_err("fit_max_chunks", "must be >= 1"));
        }
        for (fam, f) in [("fact", &self.fact), ("vq", &self.vq)] {
            let mut seen = std::collections::BTreeSet::new();
            for &l in &f.code_lens {
                if l == 0 {
                    return Err(cfg_err(format!("{fam}.code_lens"), "values must be >= 1"));
                }
                if !seen.insert(l) {
                    return Err(cfg_err(
                        format!("{fam}.code_lens"),
                        format!("{l} is listed twice"),
                    ));
                }
            }
            f.train.validate().map_err(|e| match e {
                TokenizeError::Config { field, reason } => {
                    cfg_err(format!("{fam}.train.{field}"), reason)
                }
                other => other,
            })?;
        }
        let mut seen = Vec::new();
        for &s in &self.fast.scales {
            if !(s.is_finite() && s > 0.0) {
                return Err(cfg_err(
                    "fast.scales",
                    format!("values must be positive and finite, got {s}"),
                ));
            }
            if seen.contains(&s) {
                return Err(cfg_err("fast.scales", format!("{s} is listed twice")));
            }
            seen.push(s);
        }
        if self.fast.vocab_size < 2 {
            return Err(cfg_err("fast.vocab_size", "must be >= 2"));
        }
        let mut seen = std::collections::BTreeSet::new();
        for &b in &self.binning.bins {
            if !(2..=65_536).contains(&b) {
                return Err(cfg_err(
                    "binning.bins",
                    format!("values must be in 2..=65536, got {b}"),
                ));
            }
            if !seen.insert(b) {
                return Err(cfg_err("binning.bins", format!("{b} is listed twice")));
            }
        }
        let mut seen = std::collections::BTreeSet::new();
        for &l in &self.pq.code_lens {
            let c = PqConfig {
                tokens: l,
                codebook: self.pq.codebook,
                iterations: self.pq.iterations,
                ..PqConfig::default()
            };
            c.validate().map_err(|e| match e {
                TokenizeError::Config { field, reason } => cfg_err(
                    format!(
                        "pq.{}",
                        if field == "tokens" {
                            "code_lens"
                        } else {
                            field
                        }
                    ),
                    reason,
                ),
                other => other,
            })?;
            if !seen.insert(l) {
                return Err(cfg_err("pq.code_lens", format!("{l} is listed twice")));
            }
        }
        Ok(())
    }

    /// Every variant of the sweep, in report order, with H and S from the
    /// data, and the settings that cannot apply to this data (L > H: a
    /// token per timestep is the most FACT can have), with the reason.
    pub fn variants(
        &self,
        horizon: usize,
        slots: usize,
    ) -> Result<(Vec<VariantSpec>, Vec<String>), TokenizeError> {
        let mut out = Vec::new();
        let mut skipped = Vec::new();
        for (fam, family, f) in [
            ("fact", Family::Fact, &self.fact),
            ("vq", Family::VqMse, &self.vq),
        ] {
            for &l in &f.code_lens {
                if l > horizon {
                    skipped.push(format!(
                        "{fam}-L{l}: L = {l} exceeds the chunk horizon H = {horizon}"
                    ));
                    continue;
                }
                let mut model = f.model.clone();
                model.horizon = horizon;
                model.slots = slots;
                model.code_len = l;
                model.validate().map_err(|e| match e {
                    TokenizeError::Config { field, reason } => cfg_err(
                        format!("{fam}.model.{field}"),
                        format!("{reason} (variant L={l}, H={horizon}, S={slots})"),
                    ),
                    other => other,
                })?;
                if model.code_bits > 16 {
                    return Err(cfg_err(
                        format!("{fam}.model.code_bits"),
                        format!("must be <= 16, got {}", model.code_bits),
                    ));
                }
                out.push(VariantSpec::Neural {
                    name: format!("{fam}-L{l}"),
                    family,
                    model,
                    train: f.train.clone(),
                    checkpoint_every: f.checkpoint_every,
                });
            }
        }
        for &s in &self.fast.scales {
            out.push(VariantSpec::Fast {
                name: format!("fast-s{}-v{}", fmt_scale(s), self.fast.vocab_size),
                family: Family::Fast,
                scale: s,
                vocab_size: self.fast.vocab_size,
                min_frequency: self.fast.min_frequency,
            });
        }
        if self.fast.fast_plus {
            out.push(VariantSpec::Fast {
                name: "fast+".into(),
                family: Family::FastPlus,
                scale: 10.0,
                vocab_size: 2048,
                min_frequency: self.fast.min_frequency,
            });
        }
        for &b in &self.binning.bins {
            out.push(VariantSpec::Binning {
                name: format!("binning-{b}"),
                bins: b,
            });
        }
        for &l in &self.pq.code_lens {
            out.push(VariantSpec::Pq {
                name: format!("pq-L{l}-K{}", self.pq.codebook),
                config: PqConfig {
                    tokens: l,
                    codebook: self.pq.codebook,
                    iterations: self.pq.iterations,
                    ..PqConfig::default()
                },
            });
        }
        for dir in &self.pretrained {
            let name = dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| dir.display().to_string());
            if out.iter().any(|v| v.name() == name) {
                return Err(cfg_err(
                    "pretrained",
                    format!("{name} is already a variant name: rename the folder"),
                ));
            }
            let family = crate::evaluate::open_model(dir)
                .map_err(|e| cfg_err("pretrained", e.to_string()))?
                .family();
            out.push(VariantSpec::Pretrained {
                name,
                family,
                dir: dir.clone(),
            });
        }
        if out.is_empty() {
            return Err(cfg_err(
                "fact.code_lens",
                "every family is empty: nothing to compare",
            ));
        }
        Ok((out, skipped))
    }

    /// The config as report.json records it: without the machine-specific
    /// paths (the data is identified by its checksums instead).
    pub fn recorded(&self) -> serde_json::Value {
        let mut c = self.clone();
        c.data = None;
        c.out = None;
        let mut v = serde_json::to_value(&c).unwrap_or(serde_json::Value::Null);
        if let Some(m) = v.as_object_mut() {
            m.remove("data");
            m.remove("out");
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<ReportConfig, TokenizeError> {
        ReportConfig::from_toml(text, Path::new("r.toml"), Path::new("/base"))
    }

    #[test]
    fn defaults_give_the_full_sweep() {
        let c = parse("data = \"d\"").unwrap();
        assert_eq!(c.data.as_deref(), Some(Path::new("/base/d")));
        let (v, skipped) = c.variants(32, 49).unwrap();
        assert!(skipped.is_empty());
        let names: Vec<String> = v.iter().map(|v| v.name().to_string()).collect();
        assert_eq!(
            names,
            [
                "fact-L4",
                "fact-L8",
                "fact-L16",
                "fact-L32",
                "vq-L4",
                "vq-L8",
                "vq-L16",
                "vq-L32",
                "fast-s2-v1024",
                "fast-s5-v1024",
                "fast-s10-v1024",
                "fast-s20-v1024",
                "fast-s50-v1024",
                "fast+",
                "binning-256"
            ]
        );
        // L = 32 > H = 30 cannot apply: skipped, and the reason recorded.
        let (v, skipped) = c.variants(30, 49).unwrap();
        assert_eq!(v.len(), names.len() - 2);
        assert_eq!(skipped.len(), 2);
        assert!(skipped[0].contains("fact-L32") && skipped[0].contains("H = 30"));
    }

    #[test]
    fn bad_fields_are_named() {
        let err = |t: &str| parse(t).unwrap_err().to_string();
        assert!(err("val_fraction = 1.5").contains("`val_fraction`"));
        assert!(err("[fact]\ncode_lens = [4, 4]").contains("`fact.code_lens`"));
        assert!(err("[vq.model]\ncode_len = 4").contains("`vq.model.code_len`"));
        assert!(err("[vq.model]\nkind = \"flow\"").contains("`vq.model.kind`"));
        assert!(err("[fast]\nscales = [0.0]").contains("`fast.scales`"));
        assert!(err("[binning]\nbins = [1]").contains("`binning.bins`"));
        assert!(err("[pq]\ncode_lens = [0]").contains("`pq.code_lens`"));
        assert!(err("[pq]\ncode_lens = [4]\ncodebook = 1").contains("`pq.codebook`"));
        assert!(err("[pq]\ncode_lens = [4, 4]").contains("`pq.code_lens`"));
        assert!(err("[fact.train]\ncheckpoint_every = 5").contains("fact.checkpoint_every"));
        assert!(err("[fact.train]\nlr = -1.0").contains("`fact.train.lr`"));
        assert!(err("nonsense = 1").contains("unknown field"));
        let c = parse("[fact.model]\nheads = 3").unwrap();
        let e = c.variants(30, 49).unwrap_err().to_string();
        assert!(e.contains("fact.model.d_model") && e.contains("L=4"), "{e}");
    }

    #[test]
    fn shipped_configs_are_valid() {
        for name in ["report-g1.toml", "report-demo.toml"] {
            let p = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../configs")
                .join(name);
            let c = ReportConfig::load(&p).unwrap_or_else(|e| panic!("{name}: {e}"));
            let (v, _) = c.variants(30, 49).unwrap();
            for n in &c.per_dim {
                assert!(v.iter().any(|x| x.name() == n), "{name}: per_dim {n}");
            }
        }
    }

    #[test]
    fn vq_section_trains_vq_models() {
        let c = parse("[vq]\ncode_lens = [8]\n[fact]\ncode_lens = []").unwrap();
        let (v, _) = c.variants(30, 49).unwrap();
        match &v[0] {
            VariantSpec::Neural { model, name, .. } => {
                assert_eq!(name, "vq-L8");
                assert_eq!(model.kind, ModelKind::VqMse);
            }
            other => panic!("{other:?}"),
        }
    }
}
