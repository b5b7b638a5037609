# Sourced by the other scripts: where builds and the Python venv live.
# Both sit outside the clone so a machine that already built the project
# (or a CI run in a fresh clone on it) reuses them; on a new machine they are
# created from scratch.
cache="${XDG_CACHE_HOME:-$HOME/.cache}/vla-pipeline"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$cache/target}"
req_hash=$(sha256sum requirements.txt | cut -c1-12)
export PIPELINE_VENV="${PIPELINE_VENV:-$cache/venv-$req_hash}"
export PIPELINE_PYTHON="$PIPELINE_VENV/bin/python"
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
