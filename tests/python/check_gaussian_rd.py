"""Recomputes `report recon`'s Gaussian rate-distortion reference with numpy.

    check_gaussian_rd.py CHUNKS_DIR REPORT_JSON

From the report's own config: the episode split (xxh3_64 of
"dataset/episode" >> 11 over 2^53 against val_fraction and test_fraction,
with the rules that keep each part non-empty), the training rows thinned to
fit_max_chunks (row i of k: rows[i * n // k]), their active values (the
first chunk's slot mask) and numpy's covariance (ddof 1) and eigvalsh.
Then reverse water-filling by bisection on theta: each component above
theta costs 0.5 log2(var / theta) bits; the MSE per value is
sum(min(theta, var)) / D. Every point of `gaussian_rd` must agree to 1e-6
relative. Prints one JSON line.
"""
import json
import math
import os
import sys

import numpy as np
import pyarrow.parquet as pq
import xxhash


def read(ds, columns):
    m = json.load(open(os.path.join(ds, "manifest.json")))
    tables = [pq.read_table(os.path.join(ds, s["file"]), columns=columns) for s in m["shards"]]
    return {c: [v for t in tables for v in t[c].to_pylist()] for c in columns}


def parts(keys, val, test):
    pts = [(xxhash.xxh3_64_intdigest(f"{d}/{e}".encode()) >> 11) / 2.0**53 for d, e in keys]
    out = ["val" if p < val else "test" if p < val + test else "train" for p in pts]
    order = sorted(range(len(keys)), key=lambda i: (pts[i], i))
    if len(keys) >= 2:
        if "val" not in out:
            out[order[0]] = "val"
        if "train" not in out:
            out[order[-1]] = "train"
        if test > 0 and "test" not in out and out.count("train") >= 2:
            out[next(i for i in order if out[i] == "train")] = "test"
    return out


def water_fill(var, bits):
    top = max(var)
    lo, hi = top * 1e-30, top
    for _ in range(300):
        mid = math.sqrt(lo * hi)
        rate = sum(0.5 * math.log2(v / mid) for v in var if v > mid)
        lo, hi = (mid, hi) if rate > bits else (lo, mid)
    theta = math.sqrt(lo * hi)
    return sum(min(theta, v) for v in var) / len(var)


def main():
    chunks_dir, report_path = sys.argv[1:3]
    rep = json.load(open(report_path))
    cfg = rep["config"]
    ch = read(chunks_dir, ["dataset", "episode_index", "actions", "action_mask"])
    keys = list(dict.fromkeys(zip(ch["dataset"], ch["episode_index"])))
    part = dict(zip(keys, parts(keys, cfg["val_fraction"], cfg.get("test_fraction", 0.0))))
    train = [i for i, k in enumerate(zip(ch["dataset"], ch["episode_index"])) if part[k] == "train"]
    k = cfg["fit_max_chunks"]
    if len(train) > k:
        train = [train[i * len(train) // k] for i in range(k)]
    mask = np.asarray(ch["action_mask"][train[0]], dtype=bool)
    s = len(mask)
    a = np.asarray([ch["actions"][i] for i in train], dtype=np.float64).reshape(len(train), -1, s)
    x = a[:, :, mask].reshape(len(train), -1)
    var = np.clip(np.linalg.eigvalsh(np.cov(x, rowvar=False)), 0, None).tolist()
    rd = rep["gaussian_rd"]
    assert rd["values"] == x.shape[1], (rd["values"], x.shape)
    worst = 0.0
    for p in rd["points"]:
        want = water_fill(var, p["bits_per_chunk"])
        rel = abs(p["mse"] - want) / want
        assert rel < 1e-6, (p["name"], p["mse"], want)
        worst = max(worst, rel)
    print(json.dumps({"fit_chunks": len(train), "values": x.shape[1], "points": len(rd["points"]), "max_rel_diff": worst}))


if __name__ == "__main__":
    main()
