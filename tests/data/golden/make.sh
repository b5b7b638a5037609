#!/usr/bin/env bash
# Makes a frozen golden dataset or file. Run once per format version, into a
# new folder; never overwrite an existing version's files: tests/golden.rs
# reads them to prove old outputs stay readable.
#   make.sh SHARDS            -> action_chunks_v$SHARDS (stats.json of that build)
#   make.sh SHARDS STATS      -> action_chunks_v${SHARDS}_stats_v$STATS
#   make.sh KIND VERSION      -> one folder per kind (README.md lists them):
#     chunks-h30 1   action_chunks_v1_h30   golden-h30.toml (H=30, the model's statistics)
#     codes 1        action_codes_v1        tokenize action_chunks_v1_h30 with models/fact-multi-L16
#     decoded 1      decoded_actions_v1     decode action_codes_v1 with the same model
#     vqa 1          vqa_v1                 ingest-vqa golden-vqa.toml
#     embodied 1     vqa_v1_embodied        make-embodied-vqa from action_chunks_v1_h30
#     mixed 1        mixed_samples_v1       mix --stage 2 golden-mix.toml (mix_format 1)
#     cursor 1       mix_cursor_v1          mix-cursor --stage 2 --step 4 golden-mix.toml
#     checkpoint 1   fact_checkpoint_v1     config.json of models/fact-multi-L16 (fact-checkpoint v1)
#     fast 1         fast_tokenizer_v1      FAST (defaults) fitted on action_chunks_v1_stats_v2
#     images 1       images_v1              frames of frames_input_v1 (G1 episode 1, golden-g1-frames.toml), max side 160
#     pq 1           pq_tokenizer_v1        PCA+PQ (4 tokens x 16 entries) fitted on every chunk of action_chunks_v1_stats_v2
# The pipeline runs inside this folder with relative paths, so the paths it
# records (attrs.chunks.path, ...) do not name the machine that made them.
# Each folder's expectation NAME.expected.json is written by dump_expected.py
# (pyarrow / json only).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../../.."
source scripts/env.sh
kind="${1:?usage: make.sh SHARD_VERSION [STATS_VERSION] | make.sh KIND VERSION}"
py="$PIPELINE_PYTHON"
model="../../../models/fact-multi-L16"

frozen() {
  [ -e "$here/$1" ] && { echo "$here/$1 exists: golden files are frozen" >&2; exit 1; }
  return 0
}
# want FOLDER WHAT GOT WANT: the build must write the version asked for.
want() {
  [ "$3" = "$4" ] || { rm -rf "${here:?}/$1"; echo "this build writes $2 $3, not $4" >&2; exit 1; }
}
field() { "$py" -c 'import json, sys
v = json.load(open(sys.argv[1]))
for k in sys.argv[2:]:
    v = v[k]
print(v)' "$@"; }
expect() { "$py" "$here/dump_expected.py" "$1" "$here/$2" > "$here/$2.expected.json"; }
# sealed NAME KIND: the shard dataset just written must be shard format v$v;
# its job state goes and its expectation (dump_expected.py KIND) is written.
sealed() {
  want "$1" "shard format v" "$(field "$1/manifest.json" version)" "$v"
  rm -rf "$1/_jobs"
  expect "$2" "$1"
}

case "$kind" in
  [0-9]*)
    v="$kind"
    name="action_chunks_v$v${2:+_stats_v$2}"
    dst="$here/$name"
    frozen "$name"
    cargo run --release --locked -q -- ingest --config "$here/golden.toml" --out "$dst" --no-progress
    want "$name" "shard format v" "$(field "$dst/manifest.json" version)" "$v"
    if [ -n "${2:-}" ]; then
      want "$name" "stats v" "$(field "$dst/stats.json" version)" "$2"
    fi
    rm -rf "$dst/_jobs"
    "$py" "$here/dump_expected.py" "$dst" > "$dst.expected.json"
    exit 0
    ;;
esac

v="${2:?usage: make.sh KIND VERSION}"
# PIPELINE_BIN names a prebuilt binary (a release build, or an older commit's
# build when freezing the outputs of the format it wrote); by default this
# tree's release build.
bin="${PIPELINE_BIN:-}"
if [ -z "$bin" ]; then
  cargo build --release --locked -q --bin pipeline
  bin="$CARGO_TARGET_DIR/release/pipeline"
fi
cd "$here"
export RUST_LOG=warn
case "$kind" in
  chunks-h30)
    name="action_chunks_v${v}_h30"
    frozen "$name"
    "$bin" ingest --config golden-h30.toml --out "$name" --no-progress
    want "$name" "shard format v" "$(field "$name/manifest.json" version)" "$v"
    rm -rf "$name/_jobs"
    "$py" dump_expected.py "$name" > "$name.expected.json"
    ;;
  codes)
    name="action_codes_v$v"
    frozen "$name"
    "$bin" tokenize --model "$model" --data action_chunks_v1_h30 --out "$name" --no-progress --workers 1
    sealed "$name" codes
    ;;
  decoded)
    name="decoded_actions_v$v"
    frozen "$name"
    "$bin" decode --model "$model" --codes action_codes_v1 --out "$name" --no-progress --workers 1
    sealed "$name" decoded
    ;;
  vqa)
    name="vqa_v$v"
    frozen "$name"
    "$bin" ingest-vqa --config golden-vqa.toml --out "$name" --no-progress --workers 1
    sealed "$name" vqa
    ;;
  embodied)
    name="vqa_v${v}_embodied"
    frozen "$name"
    "$bin" make-embodied-vqa --chunks action_chunks_v1_h30 --out "$name"
    sealed "$name" vqa
    ;;
  mixed)
    name="mixed_samples_v$v"
    frozen "$name"
    "$bin" mix --stage 2 --config golden-mix.toml --out "$name" --no-progress --workers 1
    want "$name" "mix_format " "$(field "$name/manifest.json" attrs mix_format)" "$v"
    rm -rf "$name/_jobs"
    expect mixed "$name"
    ;;
  cursor)
    name="mix_cursor_v$v"
    frozen "$name"
    mkdir "$name"
    "$bin" mix-cursor --stage 2 --config golden-mix.toml --step 4 > "$name/cursor.json"
    want "$name" "cursor version " "$(field "$name/cursor.json" version)" "$v"
    expect cursor "$name"
    ;;
  checkpoint)
    name="fact_checkpoint_v$v"
    frozen "$name"
    want "$name" "fact-checkpoint version " "$(field "$model/config.json" version)" "$v"
    mkdir "$name"
    cp "$model/config.json" "$name/config.json"
    expect checkpoint "$name"
    ;;
  fast)
    name="fast_tokenizer_v$v"
    frozen "$name"
    (cd "$here/../../.." && cargo run --release --locked -q -p tokenize --example golden_fast -- \
      "$here/action_chunks_v1_stats_v2" "$here/$name")
    want "$name" "fast-tokenizer version " "$(field "$name/fast.json" version)" "$v"
    expect fast "$name"
    ;;
  pq)
    name="pq_tokenizer_v$v"
    frozen "$name"
    "$bin" fit-tokenizer --data action_chunks_v1_stats_v2 --out "$name" --tokens 4 --codebook 16 \
      --iterations 20 --val-fraction 0 --test-fraction 0
    rm "$name/run.json" "$name/stats.json"
    want "$name" "pq-tokenizer version " "$(field "$name/pq.json" version)" "$v"
    expect pq "$name"
    ;;
  images)
    name="images_v$v"
    frozen "$name"
    [ -e frames_input_v1 ] || {
      "$bin" ingest --config golden-g1-frames.toml --out frames_input_v1 --no-progress
      rm -rf frames_input_v1/_jobs
    }
    "$bin" frames --from frames_input_v1 --video-root ../../../data/lerobot-v21-unitree-g1 \
      --out "$name" --max-side 160 --ffmpeg "$PIPELINE_FFMPEG" --no-progress
    want "$name" "images_format " "$(field "$name/manifest.json" attrs images_format)" "$v"
    sealed "$name" images
    ;;
  *)
    echo "unknown kind $kind (see the list at the top of make.sh)" >&2
    exit 1
    ;;
esac
