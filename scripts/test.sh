#!/usr/bin/env bash
# The whole test suite: Rust unit and integration tests (which include the
# pyarrow/polars/numpy cross-checks through the venv), plus formatting.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo fmt --all -- --check
cargo test --workspace --locked
