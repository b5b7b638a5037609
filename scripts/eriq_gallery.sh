#!/usr/bin/env bash
# docs/gallery/: a few `pipeline make-eriq` questions with their frames
# decoded (run scripts/eriq_gen.sh first). PyAV decodes the mp4 frames; it
# lives in its own venv ($PIPELINE_VENV-gallery), not the suite's.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
venv="$PIPELINE_VENV-gallery"
if ! "$venv/bin/python" -c "import av, PIL, pyarrow, numpy" >/dev/null 2>&1; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q av==18.1.1 pillow==13.0.0 pyarrow==26.0.1 numpy==2.4.6
fi
exec "$venv/bin/python" scripts/eriq_gallery.py
