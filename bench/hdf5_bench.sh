#!/usr/bin/env bash
# HDF5 (AgiBot World, ALOHA) and RLDS ingest benchmark: pipeline vs the
# h5py/numpy (and plain-Python TFRecord) reference, with `cat` as the read
# ceiling, side by side in one run.
# Usage: bench/hdf5_bench.sh [EPISODES] [REPEATS]
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release -q
exec "$PIPELINE_PYTHON" bench/hdf5_bench.py "$CARGO_TARGET_DIR/release/pipeline" "${1:-100}" "${2:-3}"
