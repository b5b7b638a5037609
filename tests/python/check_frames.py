"""Independent check of an `images` dataset (`pipeline frames`) against PyAV.

Usage: check_frames.py IMAGES_DIR VIDEO_ROOT MAX_SIDE

For every row: Pillow decodes the stored JPEG; PyAV (its own FFmpeg
libraries) decodes frame `frame_index` of `file` by counting decoded frames
from the start; the two must agree in presence time (1e-6 s), size (the
frame scaled to fit MAX_SIDE, aspect kept, 0 = unscaled) and pixels (PSNR
above 30 dB against the frame scaled the same way by Pillow), and the row's
key and xxh3 must be those of its reference and bytes. Prints the count and
the lowest PSNR. Nothing here imports the pipeline's code.
"""
import io
import json
import sys
from pathlib import Path

import os

import av
import numpy as np
import pyarrow.parquet as pq
import xxhash
from PIL import Image

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "python"))
from vla_stream import ImageStore, frame_key  # noqa: E402

out, root, max_side = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
m = json.loads((out / "manifest.json").read_text())
assert m["kind"] == "images", m["kind"]
rows = [r for s in m["shards"] for r in pq.read_table(out / s["file"]).to_pylist()]
assert rows, "no images"
by_file = {}
for r in rows:
    by_file.setdefault(r["file"], []).append(r)
worst, n = 99.0, 0
for file, want in sorted(by_file.items()):
    need = {r["frame_index"]: r for r in want}
    with av.open(str(root / file)) as c:
        for k, frame in enumerate(c.decode(video=0)):
            if k > max(need):
                break
            r = need.get(k)
            if r is None:
                continue
            assert abs(r["timestamp"] - frame.time) < 1e-6, (file, k, r["timestamp"], frame.time)
            ref = frame.to_image()
            if max_side and max(ref.size) > max_side:
                s = max_side / max(ref.size)
                ref = ref.resize((round(ref.width * s), round(ref.height * s)), Image.BILINEAR)
            img = Image.open(io.BytesIO(r["jpeg"]))
            assert img.format == "JPEG" and img.size == (r["width"], r["height"]), (file, k, img.size)
            assert abs(img.width - ref.width) <= 1 and abs(img.height - ref.height) <= 1, (img.size, ref.size)
            a = np.asarray(img.convert("RGB").resize(ref.size), dtype=np.float64)
            b = np.asarray(ref.convert("RGB"), dtype=np.float64)
            psnr = 10 * np.log10(255**2 / max(np.mean((a - b) ** 2), 1e-9))
            assert psnr > 30, (file, k, psnr)
            assert r["key"] == f"{file}#frame={k}", r["key"]
            assert r["xxh3"] == xxhash.xxh3_64_hexdigest(r["jpeg"]), r["key"]
            worst, n = min(worst, psnr), n + 1
    assert n == sum(len(v) for f, v in by_file.items() if f <= file), (file, n)
# The trainer-side store hands back the same bytes for each reference, as a
# mixed stream's video-frame observation names it, and nothing for others.
store = ImageStore(str(out))
assert len(store) == len(rows)
for r in rows:
    obs = {"kind": "video_frame", "path": r["file"], "frame_index": r["frame_index"]}
    assert store[frame_key(obs)] == r["jpeg"], r["key"]
assert store.get("videos/none.mp4#frame=0") is None
print(f"{n} frames equal to PyAV's (lowest PSNR {worst:.1f} dB); ImageStore returns all {len(rows)}")
