"""Independent check of an `images` dataset (`pipeline frames`) against PyAV.

Usage: check_frames.py IMAGES_DIR VIDEO_ROOT MAX_SIDE

For every row: Pillow decodes the stored JPEG; PyAV (its own FFmpeg
libraries) decodes frame `frame_index` of `file` by counting decoded frames
from the start, or, for an HDF5 image dataset (`file#/dataset`), h5py reads
row `frame_index` (raw RGB, or an encoded image Pillow decodes), for an
RLDS reference (`file#record#feature`) the TFRecord reader of
tests/fixtures/make_hdf5_fixtures.py (framing and tf.train.Example in
Python) takes entry `frame_index` of the feature; they must
agree in presentation time (1e-6 s; NaN for HDF5 rows and TFRecord images), size (the
frame scaled to fit MAX_SIDE, aspect kept, 0 = unscaled) and pixels (PSNR
above 30 dB against the frame scaled the same way by Pillow), and the row's
key and xxh3 must be those of its reference and bytes. Prints the count and
the lowest PSNR. Nothing here imports the pipeline's code.
"""
import io
import json
import math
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
def fit(img):
    if max_side and max(img.size) > max_side:
        s = max_side / max(img.size)
        img = img.resize((round(img.width * s), round(img.height * s)), Image.BILINEAR)
    return img


def compare(r, ref, where):
    """PSNR of the stored JPEG against `ref` scaled to fit; size and bytes checks."""
    ref = fit(ref)
    img = Image.open(io.BytesIO(r["jpeg"]))
    assert img.format == "JPEG" and img.size == (r["width"], r["height"]), (where, img.size)
    assert abs(img.width - ref.width) <= 1 and abs(img.height - ref.height) <= 1, (img.size, ref.size)
    a = np.asarray(img.convert("RGB").resize(ref.size), dtype=np.float64)
    b = np.asarray(ref.convert("RGB"), dtype=np.float64)
    psnr = 10 * np.log10(255**2 / max(np.mean((a - b) ** 2), 1e-9))
    assert psnr > 30, (where, psnr)
    assert r["xxh3"] == xxhash.xxh3_64_hexdigest(r["jpeg"]), r["key"]
    return psnr


by_file = {}
for r in rows:
    by_file.setdefault(r["key"].rsplit("#frame=", 1)[0], []).append(r)
worst, n = 99.0, 0
for loc, want in sorted(by_file.items()):
    parts = loc.split("#")
    if len(parts) == 3 and parts[1].isdigit():
        # An image feature of one TFRecord record (RLDS).
        sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "fixtures"))
        from make_hdf5_fixtures import parse_example, tfrecords
        file, record, feature = parts[0], int(parts[1]), parts[2]
        data = next(d for k, d in enumerate(tfrecords(root / file)) if k == record)
        images = parse_example(bytes(data), {feature})[feature]
        for r in want:
            ref = Image.open(io.BytesIO(bytes(images[r["frame_index"]])))
            assert r["file"] == file and math.isnan(r["timestamp"]), r["key"]
            worst, n = min(worst, compare(r, ref, r["key"])), n + 1
        continue
    if "#" in loc and not loc.split("#", 1)[0].endswith((".hdf5", ".h5")):
        # An image topic of a recording: message k on the topic is frame k.
        from rosbags.highlevel import AnyReader
        file, topic = loc.split("#", 1)
        need = {r["frame_index"]: r for r in want}
        with AnyReader([root / file]) as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            for k, (c, t, raw) in enumerate(reader.messages(connections=conns)):
                r = need.pop(k, None)
                if r is None:
                    continue
                msg = reader.deserialize(raw, c.msgtype)
                ref = Image.open(io.BytesIO(bytes(msg.data)))
                assert abs(r["timestamp"] - t * 1e-9) < 1e-6, (r["key"], r["timestamp"], t)
                worst, n = min(worst, compare(r, ref, r["key"])), n + 1
        assert not need, (loc, sorted(need)[:5])
        continue
    if "#" in loc:
        # An HDF5 image dataset: row = frame, raw (H, W, 3) or an encoded image.
        import h5py
        file, dataset = loc.split("#", 1)
        with h5py.File(root / file, "r") as f:
            ds = f[dataset]
            for r in want:
                row = ds[r["frame_index"]]
                ref = Image.fromarray(row) if row.ndim == 3 else Image.open(io.BytesIO(row.tobytes()))
                assert r["file"] == file and math.isnan(r["timestamp"]), r["key"]
                worst, n = min(worst, compare(r, ref, r["key"])), n + 1
        continue
    need = {r["frame_index"]: r for r in want}
    with av.open(str(root / loc)) as c:
        for k, frame in enumerate(c.decode(video=0)):
            if k > max(need):
                break
            r = need.pop(k, None)
            if r is None:
                continue
            assert abs(r["timestamp"] - frame.time) < 1e-6, (loc, k, r["timestamp"], frame.time)
            assert r["key"] == f"{loc}#frame={k}" and r["file"] == loc, r["key"]
            worst, n = min(worst, compare(r, frame.to_image(), r["key"])), n + 1
    assert not need, (loc, sorted(need)[:5])
assert n == len(rows), (n, len(rows))
# The trainer-side store hands back the same bytes for each reference, as a
# mixed stream's video-frame observation names it, and nothing for others.
store = ImageStore(str(out))
assert len(store) == len(rows)
for r in rows:
    obs = {"kind": "video_frame", "path": r["key"].rsplit("#frame=", 1)[0], "frame_index": r["frame_index"]}
    assert store[frame_key(obs)] == r["jpeg"], r["key"]
assert store.get("videos/none.mp4#frame=0") is None
print(f"{n} frames equal to the reference decoders' (lowest PSNR {worst:.1f} dB); "
      f"ImageStore returns all {len(rows)}")
