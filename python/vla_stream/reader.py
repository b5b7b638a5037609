"""Reads one rank's part of a mixed training stream.

The stream layout (FORMAT.md, record kind `mixed_samples`): rows are in
stream order, `index = step * global_batch + slot`; rank r of world size W
owns slots [r * B / W, (r + 1) * B / W) of every step. Resuming at step k is
starting the read at row (k - start_step) * B: no replay.
"""

import json
import os
import sys

import pyarrow.compute as pc
import pyarrow.parquet as pq

CURSOR_FORMAT = "vla-mix-cursor"
MIX_FORMAT = 1


class StreamError(ValueError):
    """A stream or argument this reader refuses, with the reason."""


def read_manifest(path, kind, version_attr, version):
    """The manifest of a `kind` dataset whose attrs[version_attr] is `version`."""
    mpath = os.path.join(path, "manifest.json")
    try:
        with open(mpath, "rb") as f:
            m = json.load(f)
    except OSError as e:
        raise StreamError(f"{mpath}: {e}") from e
    if m.get("format") != "vla-shards" or m.get("version") != 1:
        raise StreamError(f"{mpath}: not a vla-shards v1 manifest")
    if m.get("kind") != kind:
        raise StreamError(f"{mpath}: holds {m.get('kind')}, expected {kind}")
    if m["attrs"].get(version_attr) != version:
        raise StreamError(
            f"{mpath}: {version_attr} {m['attrs'].get(version_attr)} is not {version}"
        )
    return m


def load_manifest(path):
    return read_manifest(path, "mixed_samples", "mix_format", MIX_FORMAT)


def _torch_worker_info():
    """torch's worker info when torch is already loaded; never imports it."""
    torch = sys.modules.get("torch")
    if torch is None:
        return None
    try:
        return torch.utils.data.get_worker_info()
    except AttributeError:
        return None


class MixedStream:
    """Samples of rank `rank` of `world_size`, from `start_step` (or a cursor).

    `worker_info`: None (use torch's when torch is loaded, else one worker),
    a `(worker_id, num_workers)` tuple, an object with `.id` and
    `.num_workers` (torch's WorkerInfo), or a callable returning either.
    Workers of one rank split its steps round-robin (step % num_workers).
    Samples are dicts of the shard columns; `columns` limits them.
    `images`: an `ImageStore`, an `images` dataset path, or a list of them
    (one per source root): each observation then carries `jpeg`, the
    extracted frame's bytes (None where no store has it, e.g. an image file
    the trainer opens itself).
    """

    def __init__(self, path, rank=0, world_size=1, start_step=0, cursor=None,
                 worker_info=None, columns=None, images=None):
        self.path = path
        self.images = _stores(images)
        self.manifest = load_manifest(path)
        a = self.manifest["attrs"]
        self.global_batch = int(a["global_batch"])
        self.steps = int(a["steps"])
        self.stage = int(a["stage"])
        self.stream_hash = a["stream_hash"]
        self.first_step = int(a.get("start_step", 0))
        if cursor is not None:
            if isinstance(cursor, (str, os.PathLike)):
                with open(cursor, "rb") as f:
                    cursor = json.load(f)
            if cursor.get("format") != CURSOR_FORMAT:
                raise StreamError(f"cursor format {cursor.get('format')!r} is not {CURSOR_FORMAT}")
            if cursor.get("stage") != self.stage:
                raise StreamError(f"cursor of stage {cursor.get('stage')}, stream is stage {self.stage}")
            if cursor.get("config_hash") != self.stream_hash:
                raise StreamError(
                    f"cursor was made for a different mix (config hash {cursor.get('config_hash')}, "
                    f"this stream has {self.stream_hash})"
                )
            start_step = int(cursor["step"])
        if world_size < 1 or not 0 <= rank < world_size:
            raise StreamError(f"rank {rank} of world size {world_size}")
        if self.global_batch % world_size:
            raise StreamError(
                f"global batch {self.global_batch} is not divisible by world size {world_size}"
            )
        if not self.first_step <= start_step <= self.steps:
            raise StreamError(
                f"start step {start_step} is outside this stream's steps "
                f"{self.first_step}..{self.steps}"
            )
        self.rank = rank
        self.world_size = world_size
        self.start_step = start_step
        self.per_rank = self.global_batch // world_size
        self.columns = columns
        self.worker_info = worker_info

    def __len__(self):
        """Samples this rank yields (all its workers together)."""
        return (self.steps - self.start_step) * self.per_rank

    def _worker(self):
        w = self.worker_info
        if callable(w):
            w = w()
        if w is None:
            w = _torch_worker_info()
        if w is None:
            return 0, 1
        if isinstance(w, tuple):
            return int(w[0]), int(w[1])
        return int(w.id), int(w.num_workers)

    def cursor(self, step):
        """The resume point of a trainer about to run `step` (for checkpoints)."""
        return {"format": CURSOR_FORMAT, "stage": self.stage, "step": int(step),
                "config_hash": self.stream_hash}

    def __iter__(self):
        wid, nw = self._worker()
        b = self.global_batch
        lo = self.rank * self.per_rank
        hi = lo + self.per_rank
        first_row = (self.start_step - self.first_step) * b
        for shard in self.manifest["shards"]:
            if shard["row_offset"] + shard["rows"] <= first_row:
                continue
            pf = pq.ParquetFile(os.path.join(self.path, shard["file"]))
            row = shard["row_offset"]
            for g in range(pf.num_row_groups):
                n = pf.metadata.row_group(g).num_rows
                if row + n <= first_row:
                    row += n
                    continue
                t = pf.read_row_group(g, columns=self.columns and sorted(
                    set(self.columns) | {"step", "slot"}))
                step = t.column("step")
                slot = t.column("slot")
                keep = pc.and_(
                    pc.and_(pc.greater_equal(slot, lo), pc.less(slot, hi)),
                    pc.greater_equal(step, self.start_step),
                )
                if nw > 1:
                    # step % nw == wid (integer division truncates on uint64)
                    rem = pc.subtract(step, pc.multiply(pc.divide(step, nw), nw))
                    keep = pc.and_(keep, pc.equal(rem, wid))
                t = t.filter(keep)
                if self.columns:
                    t = t.select(self.columns)
                for sample in t.to_pylist():
                    if self.images and sample.get("observations"):
                        for o in sample["observations"]:
                            o["jpeg"] = _lookup(self.images, o)
                    yield sample
                row += n


def _stores(images):
    from .images import ImageStore
    if images is None:
        return []
    if isinstance(images, (str, os.PathLike, ImageStore)):
        images = [images]
    return [i if isinstance(i, ImageStore) else ImageStore(i) for i in images]


def _lookup(stores, observation):
    from .images import frame_key
    key = frame_key(observation)
    for s in stores:
        data = s.get(key)
        if data is not None:
            return data
    return None
