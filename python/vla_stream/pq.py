"""PCA+PQ action-code decoding (and encoding) in numpy, where the policy runs.

The classical tokenizer `pipeline fit-tokenizer` writes (`pq.json` +
`pq.safetensors`, FORMAT.md "Baseline tokenizers"): a chunk's active values
(H x S_active, time-major) minus `mean`, projected on the rows of `basis`;
token g is the nearest entry of codebook g over the coefficients
`groups[g]`. Decoding sums the chosen entries back through the basis and
writes zeros into the inactive slots. Written from the format, not from
the Rust code; float64 throughout.

    from vla_stream.pq import PqTokenizer
    tok = PqTokenizer.load("models/pq-g1-L16")
    chunks = tok.decode(codes)          # [n, H, S] normalized units
"""

import json
import os

import numpy as np

from .fact import load_safetensors

FORMAT = "pq-tokenizer"


class PqError(ValueError):
    """A model folder or code sequence this decoder refuses, with the reason."""


class PqTokenizer:
    def __init__(self, meta, tensors):
        if meta.get("format") != FORMAT or meta.get("version") != 1:
            raise PqError(f"not a {FORMAT} v1 file: {meta.get('format')} v{meta.get('version')}")
        lay = meta["layout"]
        self.horizon, self.slots = lay["horizon"], lay["slots"]
        self.active = np.asarray(lay["active_slots"], dtype=np.int64)
        self.groups = [np.asarray(g, dtype=np.int64) for g in meta["groups"]]
        self.codebook = meta["config"]["codebook"]
        self.mean = tensors["mean"].astype(np.float64)
        self.basis = tensors["basis"].astype(np.float64)
        cb = tensors["codebooks"].astype(np.float64)
        self.codebooks = [cb[g, :, : len(ax)] for g, ax in enumerate(self.groups)]

    @classmethod
    def load(cls, folder):
        with open(os.path.join(folder, "pq.json")) as f:
            meta = json.load(f)
        return cls(meta, load_safetensors(os.path.join(folder, "pq.safetensors")))

    @property
    def code_len(self):
        return len(self.groups)

    def _values(self, chunks):
        x = np.asarray(chunks, dtype=np.float64).reshape(-1, self.horizon, self.slots)
        return x[:, :, self.active].reshape(len(x), -1)

    def encode(self, chunks):
        """[n, H, S] normalized chunks -> [n, L] token ids (exact distances)."""
        coefs = (self._values(chunks) - self.mean) @ self.basis.T
        out = np.empty((len(coefs), self.code_len), dtype=np.int64)
        for g, (ax, cb) in enumerate(zip(self.groups, self.codebooks)):
            pts = coefs[:, ax]
            d = (pts**2).sum(1)[:, None] - 2 * pts @ cb.T + (cb**2).sum(1)[None, :]
            out[:, g] = d.argmin(1)
        return out

    def decode(self, codes):
        """[n, L] token ids -> [n, H, S] normalized chunks (zeros in inactive slots)."""
        codes = np.asarray(codes, dtype=np.int64)
        if codes.ndim != 2 or codes.shape[1] != self.code_len:
            raise PqError(f"codes of shape {codes.shape}, expected [n, {self.code_len}]")
        if codes.size and (codes.min() < 0 or codes.max() >= self.codebook):
            raise PqError(f"token ids must be in 0..{self.codebook}")
        coefs = np.zeros((len(codes), len(self.basis)))
        for g, (ax, cb) in enumerate(zip(self.groups, self.codebooks)):
            coefs[:, ax] = cb[codes[:, g]]
        values = self.mean + coefs @ self.basis
        out = np.zeros((len(codes), self.horizon, self.slots))
        out[:, :, self.active] = values.reshape(len(codes), self.horizon, len(self.active))
        return out
