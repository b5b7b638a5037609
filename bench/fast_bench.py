"""Python side of bench/fast_bench.sh: the FAST reference
(tests/python/fast_reference.py) and numpy uniform binning on the same
chunks as the Rust run, printed side by side with the Rust numbers.

Usage: fast_bench.py WORK_DIR   (reads train.npy, all.npy, rust.json)
"""

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "python"))
import fast_reference as ref  # noqa: E402


def timed(f):
    t = time.perf_counter()
    v = f()
    return v, time.perf_counter() - t


def main():
    work = Path(sys.argv[1])
    rust = json.loads((work / "rust.json").read_text())
    train = np.load(work / "train.npy").astype(np.float64)
    chunks = np.load(work / "all.npy").astype(np.float64)
    n, horizon, dims = chunks.shape
    scale, vocab = 10.0, 1024

    (bpe, min_token, _), fit_s = timed(lambda: ref.fit(list(train), scale, vocab, 2))
    codes, enc_s = timed(lambda: [ref.encode(bpe, min_token, scale, c) for c in chunks])
    dec, dec_s = timed(
        lambda: [ref.decode(bpe, min_token, scale, c, horizon, dims) for c in codes]
    )
    failures = sum(f for _, f in dec)
    tokens = sum(map(len, codes))

    def bin_encode():
        return np.minimum(np.floor((np.clip(chunks, -1, 1) + 1) * 0.5 * 256), 255).astype(
            np.int64
        )

    bcodes, benc_s = timed(bin_encode)
    _, bdec_s = timed(lambda: -1.0 + (bcodes + 0.5) * 2.0 / 256)

    print(
        f"FAST / binning on {n} G1 chunks [H={horizon}, dims={dims}], fit on "
        f"{rust['train_chunks']} (scale {scale:g}, vocab {vocab} -> {rust['vocab_size']})"
    )
    same = "yes" if tokens == rust["runs"][0]["fast_tokens"] else "NO"
    print(f"total FAST tokens: python {tokens}, rust {rust['runs'][0]['fast_tokens']} (same: {same})")
    print(f"decode failures on clean codes: python {failures}, rust {rust['runs'][0]['fast_decode_failures']}")
    print(f"FAST fit: python {fit_s:.2f} s, rust {rust['fast_fit_s']:.2f} s "
          f"(x{fit_s / rust['fast_fit_s']:.1f})")
    rows = [
        ("FAST encode", enc_s, "fast_encode_s"),
        ("FAST decode", dec_s, "fast_decode_s"),
        ("binning encode", benc_s, "binning_encode_s"),
        ("binning decode", bdec_s, "binning_decode_s"),
    ]
    head = f"{'chunks/s':<16}{'python':>12}"
    for r in rust["runs"]:
        head += f"{'rust ' + str(r['threads']) + 't':>14}{'ratio':>8}"
    print(head)
    for label, py_s, key in rows:
        line = f"{label:<16}{n / py_s:>12.0f}"
        for r in rust["runs"]:
            line += f"{n / r[key]:>14.0f}{py_s / r[key]:>7.1f}x"
        print(line)
    fe = enc_s + dec_s
    line = f"{'FAST enc+dec':<16}{n / fe:>12.0f}"
    for r in rust["runs"]:
        rs = r["fast_encode_s"] + r["fast_decode_s"]
        line += f"{n / rs:>14.0f}{fe / rs:>7.1f}x"
    print(line)
    pq_section(work, rust, n)


def pq_section(work, rust, n):
    """PCA+PQ (L = 16, K = 4096): Rust against the numpy coder of
    vla_stream.pq on the same chunks, and against Rust FAST."""
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "python"))
    from vla_stream.pq import PqTokenizer

    tok = PqTokenizer.load(os.path.join(work, "pq"))
    act = np.load(os.path.join(work, "all.npy"))
    full = np.zeros((len(act), tok.horizon, tok.slots), dtype=np.float32)
    full[:, :, tok.active] = act
    codes, enc_s = timed(lambda: tok.encode(full))
    _, dec_s = timed(lambda: tok.decode(codes))
    print(f"PCA+PQ fit (rust): {rust['pq_fit_s']:.1f} s")
    head = f"{'chunks/s':<16}{'numpy':>12}"
    for r in rust["runs"]:
        head += f"{'rust ' + str(r['threads']) + 't':>14}{'ratio':>8}{'vs FAST':>9}"
    print(head)
    for label, py_s, key, fast_key in [
        ("PCA+PQ encode", enc_s, "pq_encode_s", "fast_encode_s"),
        ("PCA+PQ decode", dec_s, "pq_decode_s", "fast_decode_s"),
    ]:
        line = f"{label:<16}{n / py_s:>12.0f}"
        for r in rust["runs"]:
            line += f"{n / r[key]:>14.0f}{py_s / r[key]:>7.1f}x{r[fast_key] / r[key]:>8.1f}x"
        print(line)


if __name__ == "__main__":
    main()
