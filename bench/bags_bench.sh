#!/usr/bin/env bash
# Recording ingest benchmark: JointState messages/s read + decoded +
# resampled (+ statistics), and end to end into chunk shards, the native
# pipeline versus rosbags + numpy (+ pyarrow for the shards), plus rosbags
# decoding through pyo3, on one ROS 2 MCAP bag written by rosbags' writer.
# Usage: bench/bags_bench.sh [MESSAGES]   (default 120000)
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release -q
exec "$PIPELINE_PYTHON" bench/bags_bench.py "$CARGO_TARGET_DIR/release/pipeline" "${1:-120000}"
