"""Independent checks of `pipeline fit-tokenizer` (PCA+PQ) and its scores.

    check_pq.py MODEL CHUNKS EVAL_JSON [CODES DECODED]

MODEL was fitted on every episode of CHUNKS (val and test fractions 0), and
EVAL_JSON is `eval-tokenizer --split all` of it. With numpy alone:
* the mean is the chunks' mean, and the kept axes' variances are the top
  eigenvalues of numpy's covariance of the active values (1e-5 relative);
  each kept axis with a clear eigen-gap is numpy's eigenvector (|cos| > 0.9999);
* at least 99% of the codebook entries that the numpy encoder uses are the
  mean of the training coefficients it assigns to them (Lloyd's fixed
  point: the test fits with enough iterations to converge on its small set;
  an entry whose cluster holds a near-tie point may move);
* the per-chunk MSE of the numpy encoder and decoder
  (python/vla_stream/pq.py, exact float64 distances; valid steps, filled
  slots), averaged over chunks, equals eval-tokenizer's `mse_norm_mean` to
  1e-4 relative;
* with CODES (`pipeline tokenize`) and DECODED (`pipeline decode` of them):
  at least 99.9% of the pipeline's token ids equal the numpy encoder's (a
  near-tie may round the other way in float32), and every decoded value
  equals the numpy decode of the pipeline's codes within 1e-5.
Prints one JSON line with the measured differences.
"""
import json
import os
import sys

import numpy as np
import pyarrow.parquet as pq

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "python"))
from vla_stream.pq import PqTokenizer  # noqa: E402


def read(ds, columns):
    m = json.load(open(os.path.join(ds, "manifest.json")))
    tables = [pq.read_table(os.path.join(ds, s["file"]), columns=columns) for s in m["shards"]]
    return {c: np.concatenate([np.asarray(t[c].to_pylist()) for t in tables]) for c in columns}


def main():
    model, chunks_dir, eval_json = sys.argv[1:4]
    tok = PqTokenizer.load(model)
    meta = json.load(open(os.path.join(model, "pq.json")))
    ch = read(chunks_dir, ["actions", "action_mask", "action_valid"])
    h, s = tok.horizon, tok.slots
    a = ch["actions"].reshape(-1, h, s).astype(np.float64)
    x = tok._values(a)
    res = {"chunks": len(x)}
    mean_err = float(np.abs(x.mean(0) - tok.mean).max())
    assert mean_err < 1e-5, f"mean differs from numpy by {mean_err}"
    vals, vecs = np.linalg.eigh(np.cov(x, rowvar=False))
    vals, vecs = vals[::-1], vecs[:, ::-1]
    p = len(meta["variances"])
    rel = np.abs(np.asarray(meta["variances"]) - vals[:p]) / vals[0]
    assert rel.max() < 1e-5, f"variances differ from numpy eigh by {rel.max()} (of the largest)"
    res["max_rel_variance_diff"] = float(rel.max())
    cos = []
    for i in range(p):
        gap = min(abs(vals[i] - vals[i + 1]), abs(vals[i] - vals[i - 1]) if i else np.inf)
        if gap > 1e-3 * vals[0]:
            cos.append(abs(float(vecs[:, i] @ tok.basis[i])))
    assert cos and min(cos) > 0.9999, f"axes differ from numpy's eigenvectors: min |cos| {min(cos)}"
    res["axes_checked"], res["min_abs_cos"] = len(cos), min(cos)
    coefs = (x - tok.mean) @ tok.basis.T
    ours = tok.encode(a)
    fixed, used = 0, 0
    for g, (ax, cb) in enumerate(zip(tok.groups, tok.codebooks)):
        pts = coefs[:, ax]
        for e in np.unique(ours[:, g]):
            used += 1
            fixed += float(np.abs(pts[ours[:, g] == e].mean(0) - cb[e]).max()) < 1e-4
    res["entries_at_cluster_mean"] = fixed / used
    assert fixed >= 0.99 * used, f"only {fixed} of {used} codebook entries are their cluster's mean"
    ev = json.load(open(eval_json))
    y = tok.decode(ours)
    per = []
    for i in range(len(a)):
        msk = ch["action_valid"][i][:, None] & ch["action_mask"][i][None, :]
        per.append(((y[i] - a[i]) ** 2)[msk].mean())
    mse = float(np.mean(per))
    got = ev["result"]["error"]["mse_norm_mean"]
    res["mse_norm_mean_numpy"], res["mse_norm_mean_pipeline"] = mse, got
    assert abs(mse - got) <= 1e-4 * mse, f"eval-tokenizer MSE {got} vs numpy {mse}"
    if len(sys.argv) > 5:
        codes = read(sys.argv[4], ["chunk_row", "codes"])
        dec = read(sys.argv[5], ["chunk_row", "actions"])
        assert list(codes["chunk_row"]) == list(range(len(a))), "code rows are not the chunk rows"
        same = float((codes["codes"] == ours).mean())
        assert same >= 0.999, f"only {same:.4%} of the token ids match the numpy encoder"
        want = tok.decode(codes["codes"]).reshape(len(a), -1)
        worst = float(np.abs(dec["actions"] - want).max())
        assert worst <= 1e-5, f"pipeline decode differs from numpy by {worst}"
        res["token_ids_equal"], res["max_decode_diff"] = same, worst
    print(json.dumps(res))


if __name__ == "__main__":
    main()
