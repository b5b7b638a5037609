"""`MixedStream(..., images=...)` attaches the extracted frames' bytes.

Usage: check_stream_images.py MIXED_DIR IMAGES_DIR

Reads the images dataset with pyarrow (key -> jpeg), then iterates the
stream through vla_stream with `images=` and requires every observation's
`jpeg` to be the bytes stored under `<path>#frame=<frame_index>` (video
frames) or `<path>` (image files), None where the images dataset has no
such key. Prints the counts.
"""
import json
import os
import sys

import pyarrow.parquet as pq

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "python"))
from vla_stream import MixedStream  # noqa: E402

mixed, images = sys.argv[1], sys.argv[2]
m = json.load(open(os.path.join(images, "manifest.json")))
stored = {}
for s in m["shards"]:
    t = pq.read_table(os.path.join(images, s["file"]), columns=["key", "jpeg"])
    stored.update(zip(t.column("key").to_pylist(), t.column("jpeg").to_pylist()))
found = missing = 0
for sample in MixedStream(mixed, images=images):
    for o in sample["observations"]:
        key = f"{o['path']}#frame={o['frame_index']}" if o["kind"] == "video_frame" else o["path"]
        assert o["jpeg"] == stored.get(key), key
        found += o["jpeg"] is not None
        missing += o["jpeg"] is None
assert found > 0, "no observation resolved"
plain = next(iter(MixedStream(mixed)))
assert all("jpeg" not in o for o in plain["observations"]), "jpeg without images="
print(json.dumps({"resolved": found, "not_extracted": missing}))
