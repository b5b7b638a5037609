//! Stage configs: which sources feed a training stage, in what proportion,
//! for how long. Written by people, so every check names the field and says
//! what to change; relative paths are resolved against the config's folder
//! so a config works from any working directory.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::MixError;

/// A whole mix config: shared source definitions plus one or more stages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixConfig {
    /// Output dataset (kind `mixed_samples`); `--out` overrides it.
    #[serde(default)]
    pub out: Option<PathBuf>,
    #[serde(default)]
    pub seed: u64,
    /// Samples per global batch (all ranks together).
    pub global_batch: u64,
    /// Steps per job unit when writing the stream.
    #[serde(default = "default_steps_per_unit")]
    pub steps_per_unit: u64,
    #[serde(default)]
    pub tokens: TokenConfig,
    #[serde(default)]
    pub shards: shards::ShardLimits,
    /// `pipeline pack`: token ids packed to a sequence length.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pack: Option<PackConfig>,
    pub sources: Vec<SourceDef>,
    pub stage: Vec<StageConfig>,
}

fn default_steps_per_unit() -> u64 {
    256
}

/// How action codes become VLM token ids, and how sample lengths are
/// estimated for token-based weighting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TokenConfig {
    /// First VLM token id reserved for action codes (code c -> offset + c).
    pub action_offset: u64,
    /// Number of reserved ids; a code vocabulary larger than this is refused.
    pub action_count: u64,
    /// Also render the action as text tokens `<act_N>` in the assistant turn.
    pub render_text: bool,
    /// Estimated tokens per image or video frame.
    pub image_tokens: u64,
    /// Estimated characters per text token: tokens = ceil(chars / this).
    pub chars_per_token: u64,
    /// Exact counts with the VLM's own tokenizer and chat layout; without
    /// it, the estimate above.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vlm: Option<VlmConfig>,
}

/// The VLM whose tokens the stream counts (chat.rs says how).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlmConfig {
    /// The model's Hugging Face `tokenizer.json`, without action tokens:
    /// `<act_N>` are added at `action_offset` the way `pipeline
    /// vlm-tokenizer` writes them. Identified by its xxh3 in the stream,
    /// so the path itself is not part of it.
    #[serde(skip_serializing)]
    pub tokenizer: PathBuf,
    /// The chat layout; `qwen-vl` (ChatML with vision pads) is the one.
    pub template: ChatTemplate,
    /// System prompt rendered before every sample ("" for none).
    #[serde(default)]
    pub system: String,
    /// The processor's image resize rule: a model preset (`"qwen2-vl"`,
    /// `"qwen2.5-vl"`, `"qwen3-vl"`) or a table of its four numbers
    /// (default: Qwen2-VL's).
    #[serde(default)]
    pub vision: crate::chat::VisionSpec,
}

/// How `pipeline pack` lays a stage's samples into sequences.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PackConfig {
    /// Tokens per packed sequence at most; a longer sample is an error.
    pub max_len: u64,
    /// Ranks the global batch is split over; each rank's slots of a step
    /// are packed on their own, so a rank reads only its rows.
    #[serde(default = "one")]
    pub world_size: u64,
    /// Which tokens carry loss.
    #[serde(default)]
    pub labels: LabelRule,
    /// With `labels = "assistant"`, the `\n` after each assistant turn's
    /// `<|im_end|>` carries loss too, as in Qwen's fine-tuning code (its
    /// targets are content + `<|im_end|>` + `\n`); off, the turn's loss
    /// ends at `<|im_end|>`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub label_newline: bool,
    /// Token-budget batches: consecutive stream samples are grouped into
    /// steps of at most this many tokens (all ranks together) instead of
    /// the stream's `global_batch` samples per step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokens_per_step: Option<u64>,
    /// `"next"`: each rank's samples of a step next-fit into sequences
    /// (the stream's steps, or token-budget steps). `"best"`: steps of one
    /// `max_len` sequence per rank, filled best-fit from a window of the
    /// next `lookahead` stream samples (pack.rs says how).
    #[serde(default, skip_serializing_if = "FitRule::is_next")]
    pub fit: FitRule,
    /// Samples the best-fit window holds (`fit = "best"`).
    #[serde(default = "d_lookahead", skip_serializing_if = "is_d_lookahead")]
    pub lookahead: u64,
}

/// How samples are placed into sequences.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FitRule {
    #[default]
    Next,
    Best,
}

impl FitRule {
    fn is_next(&self) -> bool {
        *self == FitRule::Next
    }
}

fn d_lookahead() -> u64 {
    64
}

fn is_d_lookahead(v: &u64) -> bool {
    *v == d_lookahead()
}

fn one() -> u64 {
    1
}

/// Which tokens of a packed sequence are trained on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LabelRule {
    /// Each assistant turn's content and its `<|im_end|>`.
    #[default]
    Assistant,
    /// Only the action tokens.
    Actions,
    /// Every token.
    All,
}

/// Chat layouts the stream can count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ChatTemplate {
    #[serde(rename = "qwen-vl")]
    QwenVl,
}

impl Default for TokenConfig {
    fn default() -> Self {
        TokenConfig {
            // Qwen2.5-VL: 151643 base tokens + 22 special tokens.
            action_offset: 151_665,
            action_count: 8192,
            render_text: true,
            image_tokens: 256,
            chars_per_token: 4,
            vlm: None,
        }
    }
}

/// A named shard dataset (`action_codes` or `vqa`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceDef {
    pub id: String,
    pub path: PathBuf,
    /// Folder the records' image paths resolve against (the `data_root`
    /// of `ingest-vqa`); exact token counts read each image's size there.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_root: Option<PathBuf>,
    /// `[height, width]` of the video frames the samples refer to, for
    /// exact token counts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_size: Option<[u64; 2]>,
    /// The `images` dataset (`pipeline frames --from <this source>`) the
    /// trainer loads the samples' video frames from: with exact counts,
    /// each frame is counted at the size stored there, and a `frame_size`
    /// that disagrees with it is refused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub images: Option<PathBuf>,
}

/// Whether weights share out samples or tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum WeightBy {
    #[default]
    Samples,
    Tokens,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    /// Stage number (`pipeline mix --stage N`).
    pub id: u32,
    #[serde(default)]
    pub name: String,
    /// Stage length; when absent it is derived from the epoch rules.
    #[serde(default)]
    pub steps: Option<u64>,
    #[serde(default)]
    pub weight_by: WeightBy,
    /// Seed of this stage (defaults to the top-level seed).
    #[serde(default)]
    pub seed: Option<u64>,
    pub sources: Vec<StageSource>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageSource {
    /// A `[[sources]]` id.
    pub source: String,
    /// Share of the samples not fixed by an epoch rule.
    #[serde(default)]
    pub weight: Option<f64>,
    /// Every sample of the source appears this many times in the stage.
    #[serde(default)]
    pub repeat: Option<u64>,
    /// This many samples of the source appear in the stage.
    #[serde(default)]
    pub choose: Option<u64>,
    /// This fraction of the stage's samples comes from the source.
    #[serde(default)]
    pub proportion: Option<f64>,
    /// Piecewise-linear weight over steps: `[[step, weight], ...]`, steps
    /// increasing; constant before the first and after the last point.
    #[serde(default)]
    pub schedule: Option<Vec<(u64, f64)>>,
}

/// The rule that fixes how much of a source a stage takes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    Weight(f64),
    Scheduled,
    Repeat(u64),
    Choose(u64),
    Proportion(f64),
}

impl StageSource {
    pub fn rule(&self, field: &str) -> Result<Rule, MixError> {
        let set = [
            self.weight.is_some() || self.schedule.is_some(),
            self.repeat.is_some(),
            self.choose.is_some(),
            self.proportion.is_some(),
        ];
        if set.iter().filter(|x| **x).count() != 1 {
            return Err(MixError::config(
                field,
                "set exactly one of `weight` (optionally with `schedule`), `repeat`, `choose`, `proportion`",
            ));
        }
        if let Some(s) = &self.schedule {
            if s.is_empty() {
                return Err(MixError::config(
                    format!("{field}.schedule"),
                    "needs at least one [step, weight] point",
                ));
            }
            for (k, w) in s.iter().enumerate() {
                if !(w.1.is_finite() && w.1 >= 0.0) {
                    return Err(MixError::config(
                        format!("{field}.schedule[{k}]"),
                        format!("weight {} must be finite and >= 0", w.1),
                    ));
                }
                if k > 0 && s[k - 1].0 >= w.0 {
                    return Err(MixError::config(
                        format!("{field}.schedule[{k}]"),
                        "steps must increase",
                    ));
                }
            }
            if self.weight.is_some() {
                return Err(MixError::config(
                    field,
                    "`schedule` replaces `weight`: set one of them",
                ));
            }
            return Ok(Rule::Scheduled);
        }
        if let Some(w) = self.weight {
            if !(w.is_finite() && w >= 0.0) {
                return Err(MixError::config(
                    format!("{field}.weight"),
                    format!("{w} must be finite and >= 0"),
                ));
            }
            return Ok(Rule::Weight(w));
        }
        if let Some(k) = self.repeat {
            if k == 0 {
                return Err(MixError::config(
                    format!("{field}.repeat"),
                    "must be >= 1 (drop the source to leave it out)",
                ));
            }
            return Ok(Rule::Repeat(k));
        }
        if let Some(n) = self.choose {
            if n == 0 {
                return Err(MixError::config(
                    format!("{field}.choose"),
                    "must be >= 1 (drop the source to leave it out)",
                ));
            }
            return Ok(Rule::Choose(n));
        }
        let p = self.proportion.expect("one rule is set");
        if !(p.is_finite() && p > 0.0 && p <= 1.0) {
            return Err(MixError::config(
                format!("{field}.proportion"),
                format!("{p} must be in (0, 1]"),
            ));
        }
        Ok(Rule::Proportion(p))
    }

    /// Weight at `step` (weight rules only).
    pub fn weight_at(&self, step: u64) -> f64 {
        if let Some(s) = &self.schedule {
            if step <= s[0].0 {
                return s[0].1;
            }
            for w in s.windows(2) {
                let ((s0, w0), (s1, w1)) = (w[0], w[1]);
                if step <= s1 {
                    let t = (step - s0) as f64 / (s1 - s0) as f64;
                    return w0 + (w1 - w0) * t;
                }
            }
            return s[s.len() - 1].1;
        }
        self.weight.unwrap_or(0.0)
    }
}

impl MixConfig {
    /// Parse TOML; relative paths are resolved against `base`.
    pub fn from_toml(text: &str, origin: &Path, base: &Path) -> Result<Self, MixError> {
        let mut cfg: MixConfig = toml::from_str(text).map_err(|e| MixError::ConfigFile {
            path: origin.to_path_buf(),
            reason: e.to_string(),
        })?;
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        if let Some(o) = cfg.out.as_mut() {
            fix(o);
        }
        for s in &mut cfg.sources {
            fix(&mut s.path);
            if let Some(r) = s.image_root.as_mut() {
                fix(r);
            }
            if let Some(r) = s.images.as_mut() {
                fix(r);
            }
        }
        if let Some(v) = cfg.tokens.vlm.as_mut() {
            fix(&mut v.tokenizer);
        }
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Self, MixError> {
        let text = std::fs::read_to_string(path).map_err(|e| MixError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml(&text, path, base)
    }

    pub fn validate(&self) -> Result<(), MixError> {
        if self.global_batch == 0 {
            return Err(MixError::config("global_batch", "must be >= 1"));
        }
        if self.steps_per_unit == 0 {
            return Err(MixError::config("steps_per_unit", "must be >= 1"));
        }
        if self.tokens.chars_per_token == 0 {
            return Err(MixError::config("tokens.chars_per_token", "must be >= 1"));
        }
        if self.tokens.action_count == 0 {
            return Err(MixError::config("tokens.action_count", "must be >= 1"));
        }
        if let Some(v) = &self.tokens.vlm {
            v.vision
                .rule()
                .validate()
                .map_err(|r| MixError::config("tokens.vlm.vision", r))?;
        }
        if let Some(p) = &self.pack {
            if p.max_len == 0 {
                return Err(MixError::config("pack.max_len", "must be >= 1"));
            }
            if p.label_newline && p.labels != LabelRule::Assistant {
                return Err(MixError::config(
                    "pack.label_newline",
                    "only applies to labels = \"assistant\" (the other rules do not end at a turn)",
                ));
            }
            if p.fit == FitRule::Best && p.tokens_per_step.is_some() {
                return Err(MixError::config(
                    "pack.fit",
                    "\"best\" makes its own steps (one max_len sequence per rank): remove tokens_per_step",
                ));
            }
            if p.fit == FitRule::Best && p.lookahead == 0 {
                return Err(MixError::config("pack.lookahead", "must be >= 1"));
            }
            if p.tokens_per_step == Some(0) {
                return Err(MixError::config("pack.tokens_per_step", "must be >= 1"));
            }
            if p.world_size == 0 || !self.global_batch.is_multiple_of(p.world_size) {
                return Err(MixError::config(
                    "pack.world_size",
                    format!(
                        "{} must be >= 1 and divide global_batch {}",
                        p.world_size, self.global_batch
                    ),
                ));
            }
        }
        self.shards
            .validate()
            .map_err(|r| MixError::config("shards", r))?;
        let mut ids = std::collections::BTreeSet::new();
        for (k, s) in self.sources.iter().enumerate() {
            if s.id.is_empty()
                || !s
                    .id
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
            {
                return Err(MixError::config(
                    format!("sources[{k}].id"),
                    format!(
                        "{:?} must be non-empty ASCII letters, digits, `_`, `-` or `.`",
                        s.id
                    ),
                ));
            }
            if s.images.is_some() && self.tokens.vlm.is_none() {
                return Err(MixError::config(
                    format!("sources[{k}].images"),
                    "sizes the frames for exact counts only: add [tokens.vlm], or remove images",
                ));
            }
            if !ids.insert(s.id.as_str()) {
                return Err(MixError::config(
                    format!("sources[{k}].id"),
                    format!("{:?} is defined twice", s.id),
                ));
            }
        }
        if self.stage.is_empty() {
            return Err(MixError::config("stage", "define at least one [[stage]]"));
        }
        let mut stages = std::collections::BTreeSet::new();
        for (k, st) in self.stage.iter().enumerate() {
            let f = format!("stage[{k}] (id {})", st.id);
            if !stages.insert(st.id) {
                return Err(MixError::config(f, "stage id defined twice"));
            }
            if st.sources.is_empty() {
                return Err(MixError::config(
                    format!("{f}.sources"),
                    "a stage needs at least one source",
                ));
            }
            if st.steps == Some(0) {
                return Err(MixError::config(format!("{f}.steps"), "must be >= 1"));
            }
            let mut used = std::collections::BTreeSet::new();
            for (j, src) in st.sources.iter().enumerate() {
                let sf = format!("{f}.sources[{j}]");
                if !ids.contains(src.source.as_str()) {
                    return Err(MixError::config(
                        format!("{sf}.source"),
                        format!(
                            "{:?} is not a [[sources]] id (defined: {})",
                            src.source,
                            ids.iter().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    ));
                }
                if !used.insert(src.source.as_str()) {
                    return Err(MixError::config(
                        sf,
                        format!("source {:?} listed twice", src.source),
                    ));
                }
                src.rule(&sf)?;
            }
        }
        Ok(())
    }

    pub fn stage(&self, id: u32) -> Result<&StageConfig, MixError> {
        self.stage.iter().find(|s| s.id == id).ok_or_else(|| {
            MixError::config(
                "stage",
                format!(
                    "no [[stage]] with id {id} (defined: {})",
                    self.stage
                        .iter()
                        .map(|s| s.id.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )
        })
    }

    pub fn source_def(&self, id: &str) -> &SourceDef {
        self.sources.iter().find(|s| s.id == id).expect("validated")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_mix_configs_parse_and_validate() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            if name.starts_with("mix-") && name.ends_with(".toml") {
                let c = MixConfig::load(&p).unwrap_or_else(|e| panic!("{name}: {e}"));
                assert!(c.stage(2).is_ok() && c.stage(3).is_ok(), "{name}");
                n += 1;
            }
        }
        assert_eq!(n, 6, "mix-paper.toml + 5 ablation rows");
    }

    #[test]
    fn errors_name_the_field() {
        let base = "global_batch = 4\n[[sources]]\nid = \"a\"\npath = \"a\"\n";
        let load =
            |s: &str| MixConfig::from_toml(&format!("{base}{s}"), Path::new("t"), Path::new("."));
        let e = load("[[stage]]\nid = 1\n[[stage.sources]]\nsource = \"a\"\nweight = -1\n")
            .unwrap_err();
        assert!(e.to_string().contains("weight"), "{e}");
        let e = load("[[stage]]\nid = 1\n[[stage.sources]]\nsource = \"a\"\nschedule = [[5, 1.0], [5, 2.0]]\n").unwrap_err();
        assert!(e.to_string().contains("steps must increase"), "{e}");
        let e = load("[[stage]]\nid = 1\nsources = []\n").unwrap_err();
        assert!(e.to_string().contains("at least one source"), "{e}");
        let e = load("[[stage]]\nid = 1\n[[stage.sources]]\nsource = \"a\"\nproportion = 1.5\n")
            .unwrap_err();
        assert!(e.to_string().contains("(0, 1]"), "{e}");
        let e = load("bogus = 1\n").unwrap_err();
        assert!(e.to_string().contains("bogus"), "{e}");
        let stage = "[[stage]]\nid = 1\n[[stage.sources]]\nsource = \"a\"\nweight = 1\n";
        let e = MixConfig::from_toml(
            &format!(
                "global_batch = 4\n[[sources]]\nid = \"a\"\npath = \"a\"\nimages = \"f\"\n{stage}"
            ),
            Path::new("t"),
            Path::new("."),
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("sources[0].images") && e.to_string().contains("[tokens.vlm]"),
            "{e}"
        );
        let e = load(&format!(
            "[pack]\nmax_len = 8\nlabels = \"all\"\nlabel_newline = true\n{stage}"
        ))
        .unwrap_err();
        assert!(e.to_string().contains("pack.label_newline"), "{e}");
    }
}
