#!/usr/bin/env bash
# Every image the bundled BridgeData V2 (RLDS) chunks reference, extracted by
# `pipeline frames` from the TFRecord records, checked against the
# independent TFRecord reader of tests/fixtures/make_hdf5_fixtures.py and
# Pillow (tests/python/check_frames.py). Writes results/frames/rlds-check.txt.
#   scripts/rlds_frames_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release --locked -q --bin pipeline
bin="$CARGO_TARGET_DIR/release/pipeline"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
root=tests/data/rlds-bridge-debug/1.0.0
"$bin" ingest --config configs/rlds-bridge.toml --out "$work/chunks" --no-progress >/dev/null 2>&1
{
  "$bin" frames --from "$work/chunks" --video-root "$root" --out "$work/images" --no-progress 2>/dev/null | grep "^images:"
  "$PIPELINE_PYTHON" -c "import json,sys; a=json.load(open(sys.argv[1]))['attrs']; print({k: a[k] for k in ['images','skipped','not_video']})" "$work/images/manifest.json"
  "$PIPELINE_PYTHON" -c "
import json, sys, collections, pyarrow.parquet as pq
d = sys.argv[1]; m = json.load(open(d + '/manifest.json'))
c = collections.Counter(k.split('#')[2] for s in m['shards'] for k in pq.read_table(d + '/' + s['file'], columns=['key']).column(0).to_pylist())
print('per camera:', dict(sorted(c.items())))" "$work/images"
  "$PIPELINE_PYTHON" tests/python/check_frames.py "$work/images" "$root" 448
} | tee results/frames/rlds-check.txt
