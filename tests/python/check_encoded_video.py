"""Checks the videos `pipeline export lerobot` encoded from HDF5 image rows,
with PyAV, Pillow, h5py and pyarrow (no project code).

Usage: check_encoded_video.py EXPORT HDF5_ROOT CAMERA_KEY DATASET

For each exported episode (meta/episodes: `videos/<key>/chunk_index`,
`file_index`, `from_timestamp`, `to_timestamp`): the file decodes with
PyAV to exactly the episode's number of frames at the dataset's fps, and
each decoded frame is the HDF5 row of that frame (`episode_<source
index>.hdf5`, the source episodes in export order, DATASET = the image
dataset; raw RGB rows or encoded ones, decoded by Pillow; resized by
Pillow when the episode's images are stored at another size than the
video's), to within a mean absolute difference of 6 (of 255) per pixel: lossy H.264, but the same
picture, in the same order.
Prints {"episodes": N, "frames": F, "worst_mean_abs_diff": D}.
"""
import io
import json
import os
import sys

import av
import h5py
import numpy as np
import pyarrow.parquet as pq
from PIL import Image


def main():
    export, root, key, dataset = sys.argv[1:5]
    info = json.load(open(os.path.join(export, "meta/info.json")))
    assert info["features"][key]["dtype"] == "video", info["features"].get(key)
    eps = pq.read_table(os.path.join(export, "meta/episodes/chunk-000/file-000.parquet")).to_pylist()
    sources = sorted(
        int(f[len("episode_"):-len(".hdf5")]) for f in os.listdir(root) if f.startswith("episode_") and f.endswith(".hdf5")
    )
    worst, frames = 0.0, 0
    for e, src in zip(eps, sources):
        path = os.path.join(export, info["video_path"].format(
            video_key=key, chunk_index=e[f"videos/{key}/chunk_index"], file_index=e[f"videos/{key}/file_index"]))
        with av.open(path) as c:
            s = c.streams.video[0]
            assert abs(float(s.average_rate) - info["fps"]) < 1e-6, (path, s.average_rate)
            got = [f.to_ndarray(format="rgb24") for f in c.decode(s)]
        assert len(got) == e["length"], (path, len(got), e["length"])
        assert e[f"videos/{key}/from_timestamp"] == 0.0
        with h5py.File(os.path.join(root, f"episode_{src}.hdf5"), "r") as h:
            rows = h[dataset]
            for i, frame in enumerate(got):
                if rows.ndim == 4:  # raw (frames, H, W, 3) rows
                    img = Image.fromarray(np.asarray(rows[i]))
                else:  # an encoded image per row, zero-padded
                    img = Image.open(io.BytesIO(bytes(rows[i]))).convert("RGB")
                if img.size != (frame.shape[1], frame.shape[0]):
                    # Episodes stored at another size are scaled to the first's.
                    img = img.resize((frame.shape[1], frame.shape[0]), Image.BICUBIC)
                want = np.asarray(img)
                d = float(np.abs(frame.astype(np.int16) - want.astype(np.int16)).mean())
                assert d < 6.0, (path, i, d)
                worst = max(worst, d)
        frames += len(got)
    print(json.dumps({"episodes": len(eps), "frames": frames, "worst_mean_abs_diff": round(worst, 3)}))


if __name__ == "__main__":
    main()
