#!/usr/bin/env bash
# FAST and uniform-binning throughput: the Rust tokenizers versus the Python
# FAST reference (numpy/scipy/tokenizers) and numpy binning on the same real
# G1 chunks (all 100 episodes, ~36k chunks), side by side in one run.
# Usage: bench/fast_bench.sh [CHUNKS_DIR]
#   CHUNKS_DIR: an existing G1 action_chunks dataset; by default the bundled
#   G1 LeRobot dataset is ingested into a temporary folder first.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
chunks="${1:-}"
if [ -z "$chunks" ]; then
  cargo build --release --locked -q
  cat > "$work/ingest.toml" <<TOML
[[sources]]
name = "g1"
type = "lerobot"
path = "$PWD/data/lerobot-v21-unitree-g1"
embodiment = "unitree_g1_inspire"
slots.action = ["left_arm.0-6", "right_arm.0-6", "left_hand.0-5", "right_hand.0-5"]
TOML
  "$CARGO_TARGET_DIR/release/pipeline" ingest --config "$work/ingest.toml" \
    --out "$work/chunks" --no-progress
  chunks="$work/chunks"
fi
cargo build --release --locked -q --workspace --example fast_bench
"$CARGO_TARGET_DIR/release/examples/fast_bench" "$chunks" "$work" > "$work/rust.json"
"$PIPELINE_PYTHON" bench/fast_bench.py "$work"
