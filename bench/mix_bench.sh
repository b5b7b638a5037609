#!/usr/bin/env bash
# Mixed-stream throughput: `pipeline mix --stage 2` (write) + the pyarrow
# trainer reader (read back), versus HF datasets.interleave_datasets over the
# same parquet sources with the same probabilities, as a ratio in one run.
# Inputs are the demo datasets (scripts/demo.sh builds out/demo-g1 and
# out/codes-demo; this script adds out/vqa-demo and out/embodied-g1).
# Usage: bench/mix_bench.sh [STEPS] [REPEATS]
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release -q
bin="$CARGO_TARGET_DIR/release/pipeline"
bench_venv="$PIPELINE_VENV-bench"
req_hash=$(sha256sum bench/requirements-bench.txt requirements.txt | sha256sum | cut -c1-12)
if [[ ! -f "$bench_venv/.req-$req_hash" ]]; then
    python3 -m venv "$bench_venv"
    "$bench_venv/bin/pip" install -q -r bench/requirements-bench.txt
    touch "$bench_venv/.req-$req_hash"
fi
[[ -f out/codes-demo/manifest.json ]] || { echo "out/codes-demo missing: run scripts/demo.sh first" >&2; exit 1; }
[[ -f out/vqa-demo/manifest.json ]] || "$bin" ingest-vqa --config configs/vqa-demo.toml --no-progress
[[ -f out/embodied-g1/manifest.json ]] || "$bin" make-embodied-vqa --chunks out/demo-g1 --out out/embodied-g1 --video-root data/lerobot-v21-unitree-g1
exec "$bench_venv/bin/python" bench/mix_bench.py "$bin" "${1:-800}" "${2:-3}"
