#!/usr/bin/env bash
# Peak RSS of `pipeline ingest` and `pipeline tokenize` on the bundled G1
# data and on ten times as much; see bench/rss_bench.py.
#   bench/rss_bench.sh [WORK_DIR]     (release build)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --bin pipeline
work="${1:-$(mktemp -d)}"
"$PIPELINE_PYTHON" bench/rss_bench.py "$CARGO_TARGET_DIR/release/pipeline" "$work"
