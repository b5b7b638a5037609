# Sourced by the other scripts (from the repository root): where builds and
# the Python venv live. Both sit outside the clone so a machine that already
# built the project reuses them; on a new machine they are created from
# scratch. The build folder is one per clone path: cargo fingerprints the
# workspace crates by the source paths it compiled, so two clones sharing
# one target folder would each run the other's stale build.
cache="${XDG_CACHE_HOME:-$HOME/.cache}/vla-pipeline"
clone_key=$(pwd -P | sha256sum | cut -c1-8)
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$cache/target-$clone_key}"
req_hash=$(sha256sum requirements.txt | cut -c1-12)
export PIPELINE_VENV="${PIPELINE_VENV:-$cache/venv-$req_hash}"
export PIPELINE_PYTHON="$PIPELINE_VENV/bin/python"
# `pipeline frames` runs ffmpeg; without one given, the venv's static build.
if [ -z "${PIPELINE_FFMPEG:-}" ]; then
  for ff in "$PIPELINE_VENV"/lib/python3*/site-packages/imageio_ffmpeg/binaries/ffmpeg-*; do
    [ -x "$ff" ] && export PIPELINE_FFMPEG="$ff" && break
  done
fi
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
