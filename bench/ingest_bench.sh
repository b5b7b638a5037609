#!/usr/bin/env bash
# Ingest benchmark on the bundled G1 data: pipeline vs the pyarrow/numpy
# reference, side by side in one run. Usage: bench/ingest_bench.sh [REPEATS]
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release -q
exec "$PIPELINE_PYTHON" bench/ingest_bench.py "$CARGO_TARGET_DIR/release/pipeline" "${1:-3}"
