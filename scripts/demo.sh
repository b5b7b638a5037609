#!/usr/bin/env bash
# The main job end to end on the bundled real Unitree G1 dataset, with the
# embedded defaults (local executor, local files):
#   ingest -> verify -> train the FACT tokenizer (short CPU run) -> tokenize -> verify.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release -q
bin="$CARGO_TARGET_DIR/release/pipeline"
"$bin" ingest --config configs/demo-g1.toml --out out/demo-g1 "$@"
"$bin" shards verify out/demo-g1
"$bin" train-tokenizer --config configs/fact-demo.toml --data out/demo-g1 --out out/fact-demo
"$bin" tokenize --model out/fact-demo --data out/demo-g1 --out out/codes-demo
"$bin" shards verify out/codes-demo
echo
echo "Chunks:        out/demo-g1   ($bin shards inspect out/demo-g1)"
echo "Statistics:    out/demo-g1/stats.json"
echo "Tokenizer:     out/fact-demo (train_report.json: validation MSE)"
echo "Action codes:  out/codes-demo ($bin shards inspect out/codes-demo)"
echo "Job progress:  $bin jobs status out/demo-g1"
