#!/usr/bin/env bash
# FACT on one GPU: build with CUDA, fit the classical code (PCA+PQ, on the
# host's cores) and train the shipped FACT recipe at L = 4, 8 and 16 for a
# fixed step count, and score them all on the G1 test episodes, in about 8
# minutes of an H100. Results land in $OUT (or results/fact-gpu) as the train
# reports and eval JSONs.
#
#   bench/fact_gpu.sh [STEPS]        # default 6000 steps per model
#
# Needs: a CUDA toolkit (nvcc) and the crates of Cargo.lock (a machine that
# reaches crates.io, or `cargo vendor` output configured in .cargo/config.toml).
set -euo pipefail
cd "$(dirname "$0")/.."
steps="${1:-6000}"
out="${OUT:-results/fact-gpu}"
mkdir -p "$out"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target}"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/gpu.txt"
time cargo build --release --locked --features cuda -p pipeline 2>&1 | tail -3
bin="$CARGO_TARGET_DIR/release/pipeline"
"$bin" ingest --config configs/demo-g1.toml --no-progress | tail -2
for l in 4 8 16; do
  "$bin" fit-tokenizer --data out/demo-g1 --out "out/gpu/pq-g1-L$l" --tokens "$l" | tee -a "$out/fit.txt"
  "$bin" eval-tokenizer --model "out/gpu/pq-g1-L$l" --data out/demo-g1 --split test \
    --json "$out/eval-test-pq-L$l.json" | head -4 | tee -a "$out/eval.txt"
done
for l in 4 8 16; do
  cfg=configs/fact-g1-L$l.toml
  [ "$l" = 8 ] && cfg=configs/fact-g1.toml
  start=$(date +%s)
  "$bin" train-tokenizer --config "$cfg" --out "out/gpu/fact-g1-L$l" --steps "$steps" \
    --device cuda --force --no-progress 2>&1 | grep -E "trained|validation MSE" | tee -a "$out/train.txt"
  echo "L=$l: $(( $(date +%s) - start )) s for $steps steps" | tee -a "$out/train.txt"
  cp "out/gpu/fact-g1-L$l/train_report.json" "$out/train_report-L$l.json"
  "$bin" eval-tokenizer --model "out/gpu/fact-g1-L$l" --data out/demo-g1 --split test \
    --json "$out/eval-test-L$l.json" | head -6 | tee -a "$out/eval.txt"
done
