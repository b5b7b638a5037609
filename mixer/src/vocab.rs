//! Action codes as real vocabulary of the VLM. The stream renders a code
//! `c` as the text `<act_c>` and the id `action_offset + c`; a trainer can
//! only use both if its tokenizer holds exactly those tokens at exactly
//! those ids. This writes that tokenizer: the base `tokenizer.json` with
//! `<act_0>..<act_{count-1}>` appended, refusing an offset that would put
//! an action token on an id the base already uses, or leave ids unassigned
//! (a Hugging Face tokenizer appends added tokens at its end, so a gap
//! cannot be expressed).

use std::path::Path;

use tokenizers::{AddedToken, Tokenizer};

use crate::error::MixError;

/// The action token of code `c`, as the stream renders it.
pub fn action_token(c: u64) -> String {
    format!("<act_{c}>")
}

/// What [`export_action_vocab`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActionVocab {
    /// Ids the base tokenizer uses (its largest id + 1).
    pub base_ids: u64,
    pub offset: u64,
    pub count: u64,
}

fn load(base: &Path) -> Result<Tokenizer, MixError> {
    Tokenizer::from_file(base).map_err(|e| MixError::ConfigFile {
        path: base.to_path_buf(),
        reason: format!("not a Hugging Face tokenizer.json: {e}"),
    })
}

/// The first id the tokenizer does not use.
fn first_free_id(t: &Tokenizer) -> u64 {
    t.get_vocab(true)
        .values()
        .map(|&id| id as u64 + 1)
        .max()
        .unwrap_or(0)
}

/// `base` with the action tokens at `offset..offset + count`: refuses an
/// offset on a used id, a gap before it, or a base that already has them.
pub fn with_action_tokens(base: &Path, offset: u64, count: u64) -> Result<Tokenizer, MixError> {
    let mut t = load(base)?;
    add_action_tokens(&mut t, base, offset, count)?;
    Ok(t)
}

/// Adds the action tokens to `t` (loaded from `base`); returns the ids the
/// base used.
fn add_action_tokens(
    t: &mut Tokenizer,
    base: &Path,
    offset: u64,
    count: u64,
) -> Result<u64, MixError> {
    let free = first_free_id(t);
    let refuse = |reason: String| MixError::Config {
        field: "tokens.action_offset".into(),
        reason: format!("{reason} (base {})", base.display()),
    };
    if offset < free {
        let taken = t.id_to_token(offset as u32).unwrap_or_default();
        return Err(refuse(format!(
            "{offset} collides with the base vocabulary (id {offset} is {taken:?}); \
             the first free id is {free}"
        )));
    }
    if offset > free {
        return Err(refuse(format!(
            "{offset} leaves ids {free}..{offset} unassigned; the first free id is {free}"
        )));
    }
    if count == 0 || offset + count > u32::MAX as u64 {
        return Err(refuse(format!(
            "action_count {count} is not a usable id range"
        )));
    }
    if let Some(c) = (0..count).find(|&c| t.token_to_id(&action_token(c)).is_some()) {
        return Err(refuse(format!(
            "the base already has a token {}",
            action_token(c)
        )));
    }
    let tokens = (0..count).map(|c| AddedToken::from(action_token(c), false).normalized(false));
    t.add_tokens(tokens).map_err(|e| refuse(e.to_string()))?;
    for c in [0, count - 1] {
        let id = t.token_to_id(&action_token(c)).map(u64::from);
        if id != Some(offset + c) {
            return Err(refuse(format!("{} landed on id {id:?}", action_token(c))));
        }
    }
    Ok(free)
}

/// Writes `base` plus the action tokens at `offset..offset + count` to `out`.
pub fn export_action_vocab(
    base: &Path,
    offset: u64,
    count: u64,
    out: &Path,
) -> Result<ActionVocab, MixError> {
    let mut t = load(base)?;
    let base_ids = add_action_tokens(&mut t, base, offset, count)?;
    let text = t.to_string(false).map_err(|e| MixError::ConfigFile {
        path: out.to_path_buf(),
        reason: e.to_string(),
    })?;
    shards::fsio::write_atomic(out, text.as_bytes())?;
    Ok(ActionVocab {
        base_ids,
        offset,
        count,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn qwen3() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/tokenizers/qwen3/tokenizer.json")
    }

    #[test]
    fn action_tokens_go_right_after_the_base_vocabulary() {
        // assets/tokenizers/qwen3/README.md: added tokens end at 151668.
        let t = with_action_tokens(&qwen3(), 151_669, 4096).unwrap();
        assert_eq!(t.token_to_id("<act_0>"), Some(151_669));
        assert_eq!(t.token_to_id("<act_4095>"), Some(151_669 + 4095));
        assert_eq!(first_free_id(&t), 151_669 + 4096);
        let e = with_action_tokens(&qwen3(), 151_665, 16)
            .unwrap_err()
            .to_string();
        assert!(e.contains("<tool_response>") && e.contains("151669"), "{e}");
        let e = with_action_tokens(&qwen3(), 151_670, 16)
            .unwrap_err()
            .to_string();
        assert!(e.contains("151669..151670 unassigned"), "{e}");
    }
}
