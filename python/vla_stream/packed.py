"""Reads one rank's packed sequences written by `pipeline pack`.

Layout (FORMAT.md, record kind `packed_sequences`): one row per packed
sequence of one rank at one step, rows ordered by (step, rank, pack).
Each item is a dict of numpy arrays a varlen-attention trainer feeds as is:
`input_ids`, `labels` (ignore_index where no loss falls; aligned with
input_ids, the model shifts), `position_ids` (restarting at each sample),
`cu_seqlens` (sample boundaries, int32, starting at 0) and `sample_index`
(stream positions), plus `step` and `pack`. `pad_to` right-pads the id
arrays to a fixed length and adds `attention_mask`.
"""

import os

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .reader import StreamError, read_manifest

PACK_FORMAT = 1


def load_packed_manifest(path):
    return read_manifest(path, "packed_sequences", "pack_format", PACK_FORMAT)


class PackedStream:
    """Packed sequences of `rank` (of the world size they were packed for)
    from `start_step` on."""

    def __init__(self, path, rank=0, start_step=0, pad_to=None):
        self.path = path
        self.manifest = load_packed_manifest(path)
        a = self.manifest["attrs"]
        self.world_size = int(a["world_size"])
        self.steps = int(a["steps"])
        self.ignore_index = int(a["ignore_index"])
        if not 0 <= rank < self.world_size:
            raise StreamError(f"rank {rank}: the sequences were packed for {self.world_size} ranks")
        if not 0 <= start_step <= self.steps:
            raise StreamError(f"start step {start_step} is outside 0..{self.steps}")
        if pad_to is not None and pad_to < int(a["max_len"]):
            raise StreamError(f"pad_to {pad_to} is below max_len {a['max_len']}")
        self.rank, self.start_step, self.pad_to = rank, start_step, pad_to

    def _item(self, r):
        ids = np.asarray(r["input_ids"], dtype=np.int64)
        item = {
            "step": r["step"],
            "pack": r["pack"],
            "input_ids": ids,
            "labels": np.asarray(r["labels"], dtype=np.int64),
            "position_ids": np.asarray(r["position_ids"], dtype=np.int64),
            "cu_seqlens": np.concatenate([[0], np.cumsum(r["seq_lens"])]).astype(np.int32),
            "sample_index": np.asarray(r["sample_index"], dtype=np.int64),
        }
        if self.pad_to is not None:
            pad = self.pad_to - len(ids)
            item["attention_mask"] = np.concatenate([np.ones(len(ids), np.int64), np.zeros(pad, np.int64)])
            for k, fill in (("input_ids", 0), ("labels", self.ignore_index), ("position_ids", 0)):
                item[k] = np.concatenate([item[k], np.full(pad, fill, np.int64)])
        return item

    def __iter__(self):
        for shard in self.manifest["shards"]:
            t = pq.read_table(os.path.join(self.path, shard["file"]))
            keep = pc.and_(pc.equal(t.column("rank"), self.rank),
                           pc.greater_equal(t.column("step"), self.start_step))
            for r in t.filter(keep).to_pylist():
                yield self._item(r)
