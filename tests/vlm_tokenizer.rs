//! `pipeline vlm-tokenizer`: the bundled Qwen3 tokenizer with the stream's
//! action tokens added, checked by the Hugging Face `tokenizers` Python
//! package (not by the crate that wrote it).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

fn qwen3() -> PathBuf {
    repo().join("assets/tokenizers/qwen3/tokenizer.json")
}

/// configs/mix-paper.toml with its `[tokens]` ids replaced.
fn mix_config(dir: &Path, offset: u64, count: u64) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("configs/mix-paper.toml")).unwrap();
    let text = text
        .replace(
            "action_offset = 151669",
            &format!("action_offset = {offset}"),
        )
        .replace("action_count = 4096", &format!("action_count = {count}"));
    let p = dir.join("mix.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn export(dir: &Path, offset: u64, count: u64) -> (std::process::Output, PathBuf) {
    let cfg = mix_config(dir, offset, count);
    let out = dir.join("tokenizer.json");
    let o = run(&[
        "vlm-tokenizer",
        "--base",
        qwen3().to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    (o, out)
}

const CHECK: &str = r#"
import sys
from tokenizers import Tokenizer
base = Tokenizer.from_file(sys.argv[1])
t = Tokenizer.from_file(sys.argv[2])
off, n = int(sys.argv[3]), int(sys.argv[4])
assert base.get_vocab_size(with_added_tokens=True) == off, base.get_vocab_size(with_added_tokens=True)
assert t.get_vocab_size(with_added_tokens=True) == off + n
for c in (0, 1, 7, n - 1):
    assert t.token_to_id(f"<act_{c}>") == off + c, (c, t.token_to_id(f"<act_{c}>"))
    assert t.id_to_token(off + c) == f"<act_{c}>"
ids = t.encode("<act_7><act_0> <act_%d>" % (n - 1), add_special_tokens=False).ids
assert [i for i in ids if i >= off] == [off + 7, off, off + n - 1], ids
assert t.decode([off + 5, off + 6], skip_special_tokens=True) == "<act_5><act_6>", t.decode([off + 5, off + 6])
text = "<|im_start|>user\nPick up the red cup and put it in the drawer.<|im_end|>\n<|im_start|>assistant\n"
assert t.encode(text).ids == base.encode(text).ids
for i in (0, 151643, 151655, off - 1):
    assert t.id_to_token(i) == base.id_to_token(i), i
print("ok")
"#;

#[test]
fn action_tokens_land_on_the_configured_ids_and_the_base_is_unchanged() {
    let t = tempfile::tempdir().unwrap();
    let (o, out) = export(t.path(), 151_669, 1024);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains(
            "151669 base ids + 1024 action tokens <act_0>..<act_1023> at ids 151669..152692"
        ),
        "{}",
        text(&o)
    );
    let py = Command::new(python())
        .args(["-c", CHECK])
        .arg(qwen3())
        .arg(&out)
        .args(["151669", "1024"])
        .output()
        .unwrap();
    assert!(py.status.success(), "{}", text(&py));
}

#[test]
fn an_offset_on_the_base_vocabulary_is_refused_with_the_token_it_hits() {
    // Qwen2.5-VL ends at id 151664; Qwen3 adds <tool_response> .. </think>
    // at 151665-151668, so the Qwen2.5-VL offset collides.
    let t = tempfile::tempdir().unwrap();
    let (o, out) = export(t.path(), 151_665, 4096);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("tokens.action_offset: 151665 collides with the base vocabulary (id 151665 is \"<tool_response>\"); the first free id is 151669"),
        "{err}"
    );
    assert!(!out.exists());
}

#[test]
fn an_offset_past_the_end_is_refused_as_a_gap() {
    let t = tempfile::tempdir().unwrap();
    let (o, _) = export(t.path(), 151_700, 16);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stderr)
            .contains("151700 leaves ids 151669..151700 unassigned; the first free id is 151669"),
        "{}",
        text(&o)
    );
}
