#!/usr/bin/env bash
# Packing efficiency of the demo stages: `pipeline pack` of configs/mix-paper.toml
# stages 2 and 3 at several sequence lengths and world sizes, and the share
# of a padded batch that is padding. Needs the demo's inputs (scripts/demo.sh).
#   scripts/pack_efficiency.sh > results/trainer-streams/packing.md
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
bin="${PIPELINE_BIN:-$CARGO_TARGET_DIR/release/pipeline}"
out="${OUT:-out/pack-efficiency}"
row() {
  python3 - "$1" <<'PY'
import json, sys
a = json.load(open(sys.argv[1] + "/manifest.json"))["attrs"]
b = a["batching"]
step = {"samples": lambda: f"{b['samples_per_step']} samples", "tokens": lambda: f"<= {b['tokens_per_step']} tokens",
        "best_fit": lambda: f"best fit, window {b['lookahead']}"}[b["mode"]]()
print(f"| {a['stage']} | {a['world_size']} | {step} | {a['max_len']} | {a['samples']} | {a['steps']} | {a['packs']} | {a['tokens']} | {100 * a['padding_fraction']:.2f}% |")
PY
}
echo "| stage | world size | step | max_len | samples | steps | sequences | tokens | padding |"
echo "|---|---|---|---|---|---|---|---|---|"
for stage in 2 3; do
  for world in 1 8; do
    for len in 2048 4096 8192; do
      d="$out/s$stage-w$world-l$len"
      rm -rf "$d"
      "$bin" pack --stage "$stage" --config configs/mix-paper.toml --out "$d" \
        --max-len "$len" --world-size "$world" --no-progress > /dev/null
      row "$d"
    done
  done
  # Token-budget steps: one max_len sequence's worth of tokens per rank.
  for world in 1 8; do
    d="$out/s$stage-w$world-l4096-budget"
    rm -rf "$d"
    "$bin" pack --stage "$stage" --config configs/mix-paper.toml --out "$d" --max-len 4096 \
      --world-size "$world" --tokens-per-step $((world * 4096)) --no-progress > /dev/null
    row "$d"
  done
  # Best-fit steps: one max_len sequence per rank from a 64-sample window.
  for world in 1 8; do
    for len in 4096 8192; do
      d="$out/s$stage-w$world-l$len-best"
      rm -rf "$d"
      "$bin" pack --stage "$stage" --config configs/mix-paper.toml --out "$d" --max-len "$len" \
        --world-size "$world" --best-fit 64 --no-progress > /dev/null
      row "$d"
    done
  done
done
