#!/usr/bin/env bash
# The README's `pipeline query` examples over the demo's outputs
# (scripts/demo.sh), with their output:
#   scripts/query_examples.sh > results/query-examples.md
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
bin="${PIPELINE_BIN:-$CARGO_TARGET_DIR/release/pipeline}"
q() {
  echo '```'
  echo "\$ pipeline query $1 \"$2\""
  "$bin" query "$1" "$2"
  echo '```'
  echo
}
echo "# pipeline query examples (scripts/query_examples.sh)"
echo
echo "Chunks per embodiment and task, and episodes:"
echo
q out/demo-g1 "SELECT embodiment, instruction, COUNT(*) AS chunks, COUNT(DISTINCT episode_index) AS episodes FROM data GROUP BY embodiment, instruction ORDER BY chunks DESC"
echo "The longest episodes (chunks, last chunk start in seconds):"
echo
q out/demo-g1 "SELECT episode_index, COUNT(*) AS chunks, MAX(timestamp) AS last_t FROM action_chunks GROUP BY episode_index ORDER BY chunks DESC, episode_index LIMIT 5"
echo "FACT code usage of the shipped checkpoint on the G1 chunks (the ten most used of 4,096):"
echo
q out/codes-demo "SELECT code, COUNT(*) AS n FROM (SELECT UNNEST(codes) AS code FROM data) GROUP BY code ORDER BY n DESC, code LIMIT 10"
echo "Exact tokens per source in the stage-2 stream:"
echo
q out/mix-stage2 "SELECT source, COUNT(*) AS samples, SUM(tokens) AS tokens, AVG(tokens) AS mean_tokens FROM data GROUP BY source ORDER BY source"
