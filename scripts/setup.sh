#!/usr/bin/env bash
# Installs everything the demo, tests and benchmarks need on a fresh Debian
# machine: system packages (apt), and a Python venv with pinned packages.
# Idempotent: a second run installs nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh

missing=()
command -v cc >/dev/null 2>&1 || missing+=(build-essential)
command -v pkg-config >/dev/null 2>&1 || missing+=(pkg-config)
# libhdf5 (headers + pkg-config file) for the ingest crate's HDF5 sources.
{ pkg-config --exists hdf5 2>/dev/null || dpkg -s libhdf5-dev >/dev/null 2>&1; } || missing+=(libhdf5-dev)
python3 -c "import venv, ensurepip" >/dev/null 2>&1 || missing+=(python3-venv)
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}" >&2
  if [ "$(id -u)" -ne 0 ]; then sudo=sudo; else sudo=; fi
  $sudo apt-get update -q
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q "${missing[@]}"
fi
if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: a Rust toolchain (cargo, rustc >= 1.91) is required: https://rustup.rs" >&2
  exit 1
fi
# The suite's runner (per-test processes and time limits, .config/nextest.toml).
if ! cargo nextest --version >/dev/null 2>&1; then
  echo "setup: installing cargo-nextest" >&2
  cargo install --locked cargo-nextest
fi
if ! "$PIPELINE_PYTHON" -c "import numpy, pyarrow, polars, h5py, rosbags, scipy, tokenizers, datasets, av, imageio_ffmpeg, cv2, transformers, lerobot_doctor" >/dev/null 2>&1; then
  echo "setup: creating Python venv $PIPELINE_VENV" >&2
  rm -rf "$PIPELINE_VENV"
  python3 -m venv "$PIPELINE_VENV"
  "$PIPELINE_VENV/bin/pip" install -q --disable-pip-version-check -r requirements.txt
fi
