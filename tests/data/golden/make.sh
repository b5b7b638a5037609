#!/usr/bin/env bash
# Makes a frozen golden dataset. Run once per shard-format version, into a new
# folder (action_chunks_vN); never overwrite an existing version's files: the
# test golden_v1 reads them to prove old datasets stay readable.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here/../../.."
source scripts/env.sh
v="${1:?usage: make.sh VERSION}"
dst="$here/action_chunks_v$v"
[ -e "$dst" ] && { echo "$dst exists: golden files are frozen" >&2; exit 1; }
cargo run -q -- ingest --config "$here/golden.toml" --out "$dst" --no-progress
rm -rf "$dst/_jobs"
"$PIPELINE_PYTHON" "$here/dump_expected.py" "$dst" > "$dst.expected.json"
