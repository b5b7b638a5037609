#!/usr/bin/env bash
# Peak RSS of recording ingest vs recording size (ROS 2 MCAP bags written by
# rosbags, 500 Hz joint states + a 30 Hz camera); see bench/recording_rss.py.
#   bench/recording_rss.sh [SIZES_GB] [WORK_DIR] [EXTRA_BIN ...]
# Default sizes 1,4,10 (needs about 11 GB of free disk); extra binaries
# (NAME=PATH, e.g. an older build) run side by side on the same bags.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release --locked -q --bin pipeline
sizes="${1:-1,4,10}"
work="${2:-$(mktemp -d)}"
shift $(( $# < 2 ? $# : 2 ))
exec "$PIPELINE_PYTHON" bench/recording_rss.py "$work" "$sizes" "$@" \
  "pipeline=$CARGO_TARGET_DIR/release/pipeline"
