#!/usr/bin/env bash
# Regenerates results/validate/: `pipeline validate` reports (Markdown with
# SVG plots, JSON, terminal text) on the bundled datasets, the comparison
# with lerobot-doctor on G1 and on damaged copies of it, and the speed
# benchmark.
#   scripts/validate_reports.sh
set -uo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
bin="${PIPELINE_BIN:-$CARGO_TARGET_DIR/release/pipeline}"
out=results/validate
mkdir -p "$out"
tmp=$(mktemp -d)
report() { # NAME ARGS... : one dataset's report, its exit code recorded
  local name=$1; shift
  "$bin" validate "$@" --json "$out/$name.json" --markdown "$out/$name.md" > "$out/$name.txt" 2> /dev/null
  echo "exit $?" >> "$out/$name.txt"
}
report g1 --config configs/demo-g1.toml
report so101 data/lerobot-v30-so101 --type lerobot
report rlds-bridge tests/data/rlds-bridge-debug/1.0.0 --type rlds --fps 5
report bag-franka --config configs/bag-franka.toml
"$PIPELINE_PYTHON" tests/fixtures/make_hdf5_fixtures.py "$tmp/fx" > /dev/null
report aloha-fixture "$tmp/fx/aloha" --type aloha
"$PIPELINE_PYTHON" -m lerobot_doctor.cli check data/lerobot-v21-unitree-g1 --json > "$out/lerobot-doctor-g1.json"
"$PIPELINE_PYTHON" tests/python/compare_doctor.py "$out/g1.json" "$out/lerobot-doctor-g1.json" > "$out/compare-doctor.txt"
mkdir "$tmp/damaged"
"$PIPELINE_PYTHON" tests/python/doctor_corruptions.py data/lerobot-v21-unitree-g1 "$tmp/damaged" "$bin" \
  "$out/doctor-damaged.md" > "$out/doctor-damaged.txt"
bench/validate_bench.sh > "$out/bench.txt"
rm -rf "$tmp"
