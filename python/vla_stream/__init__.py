"""Trainer-side reader of `mixed_samples` streams written by `pipeline mix`,
its packed sequences (`PackedStream`, from `pipeline pack`), and
(`vla_stream.fact`) the FACT decoder for the policy side.

Only pyarrow is needed. `MixedStream` is shaped like a torch
`IterableDataset` (it has `__iter__` and `__len__`), so a trainer can wrap it
directly; torch is never imported here.
"""

from .packed import PackedStream, load_packed_manifest
from .reader import MixedStream, StreamError, load_manifest

__all__ = ["MixedStream", "PackedStream", "StreamError", "load_manifest", "load_packed_manifest"]
