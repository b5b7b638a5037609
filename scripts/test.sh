#!/usr/bin/env bash
# The whole test suite: Rust unit and integration tests (which include the
# pyarrow/polars/numpy cross-checks through the venv), doc tests, and
# formatting. Each test runs in its own process under a time limit
# (.config/nextest.toml; scripts/test-watchdog.sh prints the backtraces of
# a test that hangs), so a deadlock fails in minutes, not at CI's limit.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo fmt --all -- --check
host=$(rustc -vV | sed -n 's/^host: //p' | tr 'a-z-' 'A-Z_')
export "CARGO_TARGET_${host}_RUNNER=$PWD/scripts/test-watchdog.sh"
# The release profile, the one scripts/demo.sh builds: a machine that ran
# the demo starts the tests warm, and the reverse (Cargo.toml, [profile]).
cargo nextest run --workspace --locked --release --no-tests=warn
cargo test --workspace --locked --release --doc
