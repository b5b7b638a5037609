#!/usr/bin/env bash
# Crash-resume fault injection at benchmark size: per job kind (ingest,
# train-tokenizer, tokenize) N crashes at named crash points inside shard
# writes, marker/manifest publishes and checkpoint renames, plus N SIGKILLs
# at seeded random moments; every resume must give byte-identical outputs
# with no .tmp left. Prints the tally per kind.
# Usage: bench/crash_bench.sh [N]   (default 20; the CI suite runs 4 + 2)
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
PIPELINE_CRASH_CASES="${1:-20}" cargo test --locked --test crash_resume -- --nocapture --test-threads 1 2>&1 \
  | grep -E "^tally|^test |test result"
