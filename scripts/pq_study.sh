#!/usr/bin/env bash
# The PCA+PQ study on the bundled G1 chunks (configs/demo-g1.toml), with the
# FACT checkpoints' episode split (val 0.1, test 0.1): one change at a time
# from the base (L = 16, K = 4096, 128 axes dealt balanced, 40 Lloyd
# iterations), scored on the validation episodes; then the shipped models
# (L = 4, 8, 16) fitted with the chosen settings, scored on the test
# episodes. Every run's eval JSON lands in results/pq-study/, and
# scripts/pq_table.py writes results/pq-study/STUDY-TABLE.md from them.
#
#   scripts/pq_study.sh [choices|ship|all]   (default all)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
if [ -z "${PIPELINE_BIN:-}" ]; then
  cargo build --release --locked -q --bin pipeline
fi
bin="${PIPELINE_BIN:-$CARGO_TARGET_DIR/release/pipeline}"
res=results/pq-study
mkdir -p "$res" out
[ -f out/demo-g1/manifest.json ] || "$bin" ingest --config configs/demo-g1.toml --out out/demo-g1 --no-progress
what=${1:-all}

# fit NAME SPLIT ARGS...: fit into out/pq-study/NAME, score SPLIT.
fit() {
  local name=$1 split=$2; shift 2
  local dir=out/pq-study/$name
  "$bin" fit-tokenizer --data out/demo-g1 --out "$dir" "$@" | tee "$res/$name.fit.txt"
  "$bin" eval-tokenizer --model "$dir" --data out/demo-g1 --split "$split" \
    --json "$res/$name.$split.json" > "$res/$name.$split.txt"
  tail -n +1 "$res/$name.$split.txt" | sed -n 1,5p
}

if [ "$what" = choices ] || [ "$what" = all ]; then
  fit base val --tokens 16
  fit deal-round-robin val --tokens 16 --deal round_robin
  fit deal-contiguous val --tokens 16 --deal contiguous
  fit axes-96 val --tokens 16 --coefficients 96
  fit axes-160 val --tokens 16 --coefficients 160
  fit iter-100 val --tokens 16 --iterations 100
  # Codebook size against tokens at 192 bits.
  fit L24-K256 val --tokens 24 --codebook 256 --coefficients 144
  fit L32-K64 val --tokens 32 --codebook 64 --coefficients 160
fi
if [ "$what" = ship ] || [ "$what" = all ]; then
  for l in 4 8 16; do
    dir=models/pq-g1-L$l
    "$bin" fit-tokenizer --data out/demo-g1 --out "$dir" --tokens $l | tee "$res/pq-g1-L$l.fit.txt"
    "$bin" eval-tokenizer --model "$dir" --data out/demo-g1 --split test \
      --json "$res/pq-g1-L$l.test.json" > "$res/pq-g1-L$l.test.txt"
    (cd "$dir" && sha256sum pq.json pq.safetensors run.json stats.json > SHA256SUMS)
  done
fi
"$PIPELINE_PYTHON" scripts/pq_table.py "$res" > "$res/STUDY-TABLE.md"
cat "$res/STUDY-TABLE.md"
