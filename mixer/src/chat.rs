//! A sample as the VLM reads it: the chat layout, the image placeholders
//! expanded to the vision encoder's token count, encoded with the model's
//! own tokenizer. `weight_by = "tokens"` and every token budget are only
//! right if they count exactly these tokens, so the count comes from the
//! real tokenizer over the real rendered text, never from a chars/4 guess.
//!
//! The layout is the Qwen-VL chat format (ChatML with vision pads), the one
//! the Qwen2-VL / Qwen2.5-VL / Qwen3-VL templates produce for training data
//! (no generation prompt):
//!
//! ```text
//! <|im_start|>system\n{system}<|im_end|>\n          (when `system` is set)
//! <|im_start|>{role}\n{content}<|im_end|>\n          (each turn)
//! ```
//!
//! In `content` each `<image>` tag becomes `<|vision_start|>` + `n` x
//! `<|image_pad|>` + `<|vision_end|>`, `n` from the processor's resize rule
//! ([`VisionRule`]); images without a tag go first in the first user turn,
//! as the template places them. Loss falls on each assistant turn's content
//! and its `<|im_end|>`.

use std::ops::Range;

use tokenizers::Tokenizer;

/// The tag a record's text uses for "an image goes here".
pub const IMAGE_TAG: &str = "<image>";
const VISION_START: &str = "<|vision_start|>";
const IMAGE_PAD: &str = "<|image_pad|>";
const VISION_END: &str = "<|vision_end|>";

/// The Qwen-VL processor's image resize rule (`smart_resize`): both sides
/// rounded to multiples of `patch_size * merge_size`, the area kept within
/// `[min_pixels, max_pixels]`; one token per merged patch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VisionRule {
    pub patch_size: u64,
    pub merge_size: u64,
    pub min_pixels: u64,
    pub max_pixels: u64,
}

impl Default for VisionRule {
    /// Qwen2-VL / Qwen2.5-VL `preprocessor_config.json`.
    fn default() -> Self {
        VisionRule {
            patch_size: 14,
            merge_size: 2,
            min_pixels: 56 * 56,
            max_pixels: 28 * 28 * 16384,
        }
    }
}

/// The resize rules of the models' own `preprocessor_config.json`, by name:
/// the rule must be the one of the model the stream trains, and a name
/// cannot drift the way four copied numbers can.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum VisionPreset {
    /// Qwen2-VL: patch 14, merge 2, 3,136 to 12,845,056 pixels.
    #[serde(rename = "qwen2-vl")]
    Qwen2Vl,
    /// Qwen2.5-VL: the same rule as Qwen2-VL.
    #[serde(rename = "qwen2.5-vl")]
    Qwen25Vl,
    /// Qwen3-VL: patch 16, merge 2, 65,536 to 16,777,216 pixels
    /// (`size = {shortest_edge, longest_edge}` in its config).
    #[serde(rename = "qwen3-vl")]
    Qwen3Vl,
}

impl VisionPreset {
    pub fn rule(self) -> VisionRule {
        match self {
            VisionPreset::Qwen2Vl | VisionPreset::Qwen25Vl => VisionRule::default(),
            VisionPreset::Qwen3Vl => VisionRule {
                patch_size: 16,
                merge_size: 2,
                min_pixels: 65_536,
                max_pixels: 16_777_216,
            },
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            VisionPreset::Qwen2Vl => "qwen2-vl",
            VisionPreset::Qwen25Vl => "qwen2.5-vl",
            VisionPreset::Qwen3Vl => "qwen3-vl",
        }
    }
}

/// `tokens.vlm.vision`: a model's preset by name, or the rule spelled out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(untagged, try_from = "serde_json::Value")]
pub enum VisionSpec {
    Preset(VisionPreset),
    Rule(VisionRule),
}

impl TryFrom<serde_json::Value> for VisionSpec {
    type Error = String;
    /// A name must be a preset's and a table the rule's four fields, each
    /// refused with what is accepted (an untagged enum's error names neither).
    fn try_from(v: serde_json::Value) -> Result<Self, String> {
        const ALL: [VisionPreset; 3] = [
            VisionPreset::Qwen2Vl,
            VisionPreset::Qwen25Vl,
            VisionPreset::Qwen3Vl,
        ];
        match v {
            serde_json::Value::String(name) => ALL
                .into_iter()
                .find(|p| p.name() == name)
                .map(VisionSpec::Preset)
                .ok_or_else(|| {
                    let names: Vec<&str> = ALL.iter().map(|p| p.name()).collect();
                    format!("unknown vision preset {name:?} (presets: {})", names.join(", "))
                }),
            v @ serde_json::Value::Object(_) => serde_json::from_value(v)
                .map(VisionSpec::Rule)
                .map_err(|e| format!("vision table: {e}")),
            other => Err(format!(
                "vision must be a preset name or a table of patch_size, merge_size, min_pixels, max_pixels, not {other}"
            )),
        }
    }
}

impl Default for VisionSpec {
    /// The rule written out with Qwen2-VL's values (what a config without
    /// `vision` always meant).
    fn default() -> Self {
        VisionSpec::Rule(VisionRule::default())
    }
}

impl VisionSpec {
    pub fn rule(&self) -> VisionRule {
        match self {
            VisionSpec::Preset(p) => p.rule(),
            VisionSpec::Rule(r) => *r,
        }
    }

    pub fn preset(&self) -> Option<VisionPreset> {
        match self {
            VisionSpec::Preset(p) => Some(*p),
            VisionSpec::Rule(_) => None,
        }
    }
}

impl VisionRule {
    /// Resized `(height, width)` of an image, as the processor computes it
    /// (Python's `round`, ties to even).
    pub fn resize(&self, height: u64, width: u64) -> Result<(u64, u64), String> {
        let (h, w) = (height as f64, width as f64);
        if height == 0 || width == 0 {
            return Err(format!("image of {width}x{height} pixels"));
        }
        if h.max(w) / h.min(w) > 200.0 {
            return Err(format!(
                "aspect ratio of {width}x{height} is over 200, which the processor refuses"
            ));
        }
        let f = (self.patch_size * self.merge_size) as f64;
        let mut hb = (h / f).round_ties_even() * f;
        let mut wb = (w / f).round_ties_even() * f;
        let (min, max) = (self.min_pixels as f64, self.max_pixels as f64);
        if hb * wb > max {
            let beta = (h * w / max).sqrt();
            hb = (h / beta / f).floor() * f;
            wb = (w / beta / f).floor() * f;
        } else if hb * wb < min {
            let beta = (min / (h * w)).sqrt();
            hb = (h * beta / f).ceil() * f;
            wb = (w * beta / f).ceil() * f;
        }
        Ok((hb as u64, wb as u64))
    }

    /// Vision tokens of one image of `height` x `width` pixels.
    pub fn image_tokens(&self, height: u64, width: u64) -> Result<u64, String> {
        let (hb, wb) = self.resize(height, width)?;
        let m = self.merge_size * self.merge_size;
        match (hb / self.patch_size) * (wb / self.patch_size) / m {
            0 => Err(format!("{width}x{height} resizes to no vision tokens")),
            n => Ok(n),
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.patch_size == 0 || self.merge_size == 0 {
            return Err("patch_size and merge_size must be >= 1".into());
        }
        if self.min_pixels > self.max_pixels {
            return Err(format!(
                "min_pixels {} is above max_pixels {}",
                self.min_pixels, self.max_pixels
            ));
        }
        Ok(())
    }
}

/// Token and pad counts of texts already tokenized (by a 64-bit hash of the text),
/// at most [`TextMemo::MAX`] of them: identical texts (templated
/// questions, repeated instructions) are tokenized once per source.
#[derive(Debug, Default)]
pub struct TextMemo {
    seen: std::collections::HashMap<u64, (u64, u64)>,
}

impl TextMemo {
    pub const MAX: usize = 1 << 20;
}

/// One sample, rendered: the text with one `<|image_pad|>` per image, the
/// extra pads each image adds, and the byte spans that carry loss.
#[derive(Debug, Clone, PartialEq)]
pub struct Rendered {
    pub text: String,
    /// Per image, in order: its vision tokens (its pad run's length).
    pub image_tokens: Vec<u64>,
    /// Byte ranges of `text` that are trained on (assistant content and its
    /// `<|im_end|>`).
    pub train: Vec<Range<usize>>,
}

/// Renders `turns` in the layout above (no system turn when `system` is
/// empty); `image_tokens[i]` belongs to the
/// i-th image (tags first, in order; untagged images lead the first user
/// turn).
pub fn render(
    system: &str,
    turns: &[(String, String)],
    image_tokens: &[u64],
) -> Result<Rendered, String> {
    let tags: usize = turns.iter().map(|t| t.1.matches(IMAGE_TAG).count()).sum();
    if tags > image_tokens.len() {
        return Err(format!(
            "{tags} {IMAGE_TAG} tags for {} images",
            image_tokens.len()
        ));
    }
    let mut leading = image_tokens.len() - tags;
    if leading > 0 && !turns.iter().any(|t| t.0 == "user") {
        return Err(format!("{leading} untagged images and no user turn"));
    }
    let mut text = String::new();
    let mut train = Vec::new();
    if !system.is_empty() {
        text.push_str(&format!("<|im_start|>system\n{system}<|im_end|>\n"));
    }
    for (role, content) in turns {
        text.push_str(&format!("<|im_start|>{role}\n"));
        let start = text.len();
        if role == "user" {
            for _ in 0..std::mem::take(&mut leading) {
                push_image(&mut text);
            }
        }
        let mut parts = content.split(IMAGE_TAG);
        text.push_str(parts.next().unwrap_or(""));
        for p in parts {
            push_image(&mut text);
            text.push_str(p);
        }
        text.push_str("<|im_end|>");
        if role == "assistant" {
            train.push(start..text.len());
        }
        text.push('\n');
    }
    Ok(Rendered {
        text,
        image_tokens: image_tokens.to_vec(),
        train,
    })
}

fn push_image(text: &mut String) {
    text.push_str(VISION_START);
    text.push_str(IMAGE_PAD);
    text.push_str(VISION_END);
}

/// Token ids of a rendered sample with the pads expanded, and per token
/// whether it carries loss.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Encoded {
    pub ids: Vec<u32>,
    pub train: Vec<bool>,
}

/// Counts and encodes rendered samples with one tokenizer.
pub struct ChatEncoder {
    tokenizer: Tokenizer,
    image_pad: u32,
}

impl ChatEncoder {
    /// `tokenizer` must know `<|image_pad|>` (every Qwen-VL tokenizer does).
    pub fn new(tokenizer: Tokenizer) -> Result<Self, String> {
        let image_pad = tokenizer
            .token_to_id(IMAGE_PAD)
            .ok_or_else(|| format!("the tokenizer has no {IMAGE_PAD} token"))?;
        Ok(ChatEncoder {
            tokenizer,
            image_pad,
        })
    }

    fn encode_text(&self, text: &str, offsets: bool) -> Result<tokenizers::Encoding, String> {
        let e = if offsets {
            // Byte offsets into `text`, like the train spans.
            self.tokenizer.encode(text, false)
        } else {
            self.tokenizer.encode_fast(text, false)
        };
        e.map_err(|e| format!("tokenizer: {e}"))
    }

    /// Exact token count: the rendered text's tokens plus each image's
    /// pads beyond the one in the text.
    pub fn count(&self, r: &Rendered) -> Result<u64, String> {
        self.count_memo(r, &mut TextMemo::default())
    }

    /// [`ChatEncoder::count`], a text already tokenized in `memo` not
    /// tokenized again (its token and pad counts are the same).
    pub fn count_memo(&self, r: &Rendered, memo: &mut TextMemo) -> Result<u64, String> {
        let key = {
            use std::hash::{Hash, Hasher};
            let mut h = std::collections::hash_map::DefaultHasher::new();
            r.text.hash(&mut h);
            h.finish()
        };
        let (len, pads) = match memo.seen.get(&key) {
            Some(&hit) => hit,
            None => {
                let e = self.encode_text(&r.text, false)?;
                let pads = e.get_ids().iter().filter(|&&i| i == self.image_pad).count() as u64;
                if memo.seen.len() < TextMemo::MAX {
                    memo.seen.insert(key, (e.len() as u64, pads));
                }
                (e.len() as u64, pads)
            }
        };
        if pads != r.image_tokens.len() as u64 {
            return Err(format!(
                "{pads} {IMAGE_PAD} tokens for {} images",
                r.image_tokens.len()
            ));
        }
        let images: u64 = r.image_tokens.iter().sum();
        Ok(len - pads + images)
    }

    /// Ids with every pad run expanded, and the loss mask (a token trains
    /// when it starts inside a train span or, with `newline`, is the `\n`
    /// right after one).
    pub fn encode(&self, r: &Rendered, newline: bool) -> Result<Encoded, String> {
        let e = self.encode_text(&r.text, true)?;
        let mut ids = Vec::with_capacity(e.len());
        let mut train = Vec::with_capacity(e.len());
        let mut images = r.image_tokens.iter();
        for (&id, &(start, _)) in e.get_ids().iter().zip(e.get_offsets()) {
            let t = r
                .train
                .iter()
                .any(|s| s.contains(&start) || (newline && start == s.end));
            let run = if id == self.image_pad {
                *images
                    .next()
                    .ok_or_else(|| format!("more {IMAGE_PAD} tokens than images"))?
            } else {
                1
            };
            for _ in 0..run {
                ids.push(id);
                train.push(t);
            }
        }
        if images.next().is_some() {
            return Err(format!("fewer {IMAGE_PAD} tokens than images"));
        }
        Ok(Encoded { ids, train })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_matches_hand_computed_qwen_values() {
        let r = VisionRule::default();
        // 480 / 28 = 17.14 -> 17, 640 / 28 = 22.86 -> 23: 17 * 23 tokens.
        assert_eq!(r.resize(480, 640).unwrap(), (476, 644));
        assert_eq!(r.image_tokens(480, 640).unwrap(), 391);
        // 42 / 28 = 1.5 rounds to even (2), 70 / 28 = 2.5 rounds to 2.
        assert_eq!(r.resize(42, 70).unwrap(), (56, 56));
        // Tiny: scaled up to min_pixels = 3136, ceil to 28s.
        assert_eq!(r.resize(10, 10).unwrap(), (56, 56));
        // Huge: scaled down under max_pixels.
        let (h, w) = r.resize(10_000, 10_000).unwrap();
        assert!(h * w <= r.max_pixels && h % 28 == 0 && w % 28 == 0);
        assert!(r.image_tokens(1, 300).is_err());
    }

    #[test]
    fn presets_are_the_models_preprocessor_configs() {
        let q2 = VisionPreset::Qwen2Vl.rule();
        assert_eq!(q2, VisionPreset::Qwen25Vl.rule());
        assert_eq!(
            (q2.patch_size, q2.min_pixels, q2.max_pixels),
            (14, 3136, 12_845_056)
        );
        // 448x336 = 16 x 12 multiples of 28: 32 x 24 patches / 4.
        assert_eq!(q2.image_tokens(336, 448).unwrap(), 192);
        let q3 = VisionPreset::Qwen3Vl.rule();
        // Multiples of 32: 640x480 = 40 x 30 patches / 4; 448x336 ->
        // 448x320 (336 / 32 = 10.5 rounds to even 10): 28 x 20 / 4.
        assert_eq!(q3.image_tokens(480, 640).unwrap(), 300);
        assert_eq!(q3.resize(336, 448).unwrap(), (320, 448));
        assert_eq!(q3.image_tokens(336, 448).unwrap(), 140);
        // Below 65,536 pixels Qwen3-VL scales up: 160x120 -> 320x224.
        assert_eq!(q3.resize(120, 160).unwrap(), (224, 320));
        let spec: VisionSpec = serde_json::from_str("\"qwen3-vl\"").unwrap();
        assert_eq!(
            (spec.rule(), spec.preset()),
            (q3, Some(VisionPreset::Qwen3Vl))
        );
        let table: VisionSpec = serde_json::from_str(
            r#"{"patch_size": 16, "merge_size": 2, "min_pixels": 1, "max_pixels": 9}"#,
        )
        .unwrap();
        assert_eq!(table.preset(), None);
        let e = serde_json::from_str::<VisionSpec>("\"qwen9-vl\"").unwrap_err();
        assert!(
            e.to_string()
                .contains("presets: qwen2-vl, qwen2.5-vl, qwen3-vl"),
            "{e}"
        );
        let e = serde_json::from_str::<VisionSpec>(r#"{"patch": 14}"#).unwrap_err();
        assert!(e.to_string().contains("patch"), "{e}");
    }

    #[test]
    fn render_expands_tags_and_marks_assistant_spans() {
        let turns = vec![
            ("user".to_string(), "<image>\nWhat?".to_string()),
            ("assistant".to_string(), "Yes".to_string()),
        ];
        let r = render("Sys", &turns, &[4]).unwrap();
        assert_eq!(
            r.text,
            "<|im_start|>system\nSys<|im_end|>\n<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>\nWhat?<|im_end|>\n<|im_start|>assistant\nYes<|im_end|>\n"
        );
        assert_eq!(&r.text[r.train[0].clone()], "Yes<|im_end|>");
        let lead = render("", &turns[1..], &[]).unwrap();
        assert!(lead.text.starts_with("<|im_start|>assistant"));
        assert!(render("", &turns, &[]).is_err());
        let untagged = vec![("user".to_string(), "Q".to_string())];
        let u = render("", &untagged, &[3, 5]).unwrap();
        assert_eq!(
            u.text,
            "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|><|vision_start|><|image_pad|><|vision_end|>Q<|im_end|>\n"
        );
    }
}
