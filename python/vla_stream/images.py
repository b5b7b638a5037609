"""JPEG bytes of referenced frames from an `images` dataset (`pipeline frames`).

A mixed stream's observations and a vqa record's images point at video
frames (`<video>#frame=<N>`); `ImageStore` hands back the decoded JPEG for
such a reference, or None when the dataset has none for it (an image file,
which the trainer opens itself, or a frame that failed to decode, listed in
the manifest's `bad_records`). Only pyarrow is needed.
"""

import os

import pyarrow.parquet as pq

from .reader import read_manifest


def frame_key(observation):
    """The key of a mixed-stream observation (`kind` video_frame or image)."""
    if observation.get("kind") == "video_frame":
        return f"{observation['path']}#frame={observation['frame_index']}"
    return observation["path"]


class ImageStore:
    """`store[key]` -> JPEG bytes; `store.get(key)` -> bytes or None.

    The keys are read up front (one column); a shard's images are read when
    a key in it is first asked for, and one shard is kept at a time.
    """

    def __init__(self, path):
        self.path = path
        self.manifest = read_manifest(path, "images", "images_format", 1)
        self._where = {}
        for s in self.manifest["shards"]:
            keys = pq.read_table(os.path.join(path, s["file"]), columns=["key"]).column(0)
            for row, key in enumerate(keys.to_pylist()):
                self._where[key] = (s["file"], row)
        self._shard = (None, None)

    def __len__(self):
        return len(self._where)

    def __contains__(self, key):
        return key in self._where

    def get(self, key):
        at = self._where.get(key)
        if at is None:
            return None
        file, row = at
        if self._shard[0] != file:
            table = pq.read_table(os.path.join(self.path, file), columns=["jpeg"])
            self._shard = (file, table.column(0))
        return self._shard[1][row].as_py()

    def __getitem__(self, key):
        data = self.get(key)
        if data is None:
            raise KeyError(key)
        return data
