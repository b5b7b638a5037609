#!/usr/bin/env bash
# The main job end to end on the bundled real Unitree G1 dataset, with the
# embedded defaults (local executor, local files): ingest -> verify.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release -q
bin="$CARGO_TARGET_DIR/release/pipeline"
out="${1:-out/demo-g1}"
"$bin" ingest --config configs/demo-g1.toml --out "$out" "${@:2}"
"$bin" shards verify "$out"
echo
echo "Look inside:   $bin shards inspect $out"
echo "Job progress:  $bin jobs status $out"
echo "Statistics:    $out/stats.json"
