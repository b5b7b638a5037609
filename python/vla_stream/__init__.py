"""Trainer-side reader of `mixed_samples` streams written by `pipeline mix`,
its packed sequences (`PackedStream`, from `pipeline pack`), the decoded
frames observations point at (`ImageStore`, from `pipeline frames`, or
attached to each observation with `MixedStream(..., images=...)`), and
the action-code decoders for the policy side: `vla_stream.fact` (FACT and
VQ checkpoints) and `vla_stream.pq` (the PCA+PQ classical code).

Only pyarrow is needed. `MixedStream` is shaped like a torch
`IterableDataset` (it has `__iter__` and `__len__`), so a trainer can wrap it
directly; torch is never imported here.
"""

from .images import ImageStore, frame_key
from .packed import PackedStream, load_packed_manifest
from .reader import MixedStream, StreamError, load_manifest

__all__ = [
    "ImageStore",
    "MixedStream",
    "PackedStream",
    "StreamError",
    "frame_key",
    "load_manifest",
    "load_packed_manifest",
]
