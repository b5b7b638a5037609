"""How much a learned decoder over the PCA+PQ code can take off its error.

The question behind the FACT-over-PQ direction of the tokenizer study: the
tokens stay the classical code's (same encoder, 16 x 4096), and a learned
decoder maps them to a chunk, starting from the code's own reconstruction
and predicting the rest (the residual). Whatever a flow decoder's mean
decode can reach, the conditional mean E[x | tokens] bounds from below; a
regression from the tokens to the residual, trained on the training
episodes and scored on the held-out ones, measures how much of it is
learnable from this data.

Decoders, each trained on the training split, chosen on validation, scored
on test (MSE per chunk over valid steps and active slots, then the mean,
normalized units, as `pipeline eval-tokenizer`):
* `pq`: the code's reconstruction (the classical decoder);
* `ridge`: reconstruction + a linear map of the token coefficients;
* `mlp-W`: reconstruction + an MLP (2 hidden layers of W, GELU) of the
  token coefficients, Adam, early-stopped on validation.

The shipped code was fitted on the training chunks and is far closer to
them than to held-out ones (its 4096 entries per token sit on about 7
training chunks each), so the residuals it leaves on its own training set
say little about the held-out ones. With `--crossfit K` the regressions
learn from out-of-fold residuals instead: the training episodes are dealt
into K folds, a code with the shipped axes and groups is refitted (numpy
k-means, `--iterations` Lloyd steps from random entries) on the other
folds, and each fold's chunks are coded by it; the features are the
reconstructed coefficients, not token ids, so the decoder applies to the
shipped code at test time.

    pq_residual_probe.py MODEL CHUNKS [--widths 256,1024] [--epochs N] [--seed S]
                         [--crossfit K] [--iterations N]

Prints a Markdown table and one JSON line per decoder.
"""
import argparse
import json
import os
import sys

import numpy as np
import pyarrow.parquet as pq
import xxhash

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "python"))
from vla_stream.pq import PqTokenizer  # noqa: E402


def read(ds, columns):
    m = json.load(open(os.path.join(ds, "manifest.json")))
    tables = [pq.read_table(os.path.join(ds, s["file"]), columns=columns) for s in m["shards"]]
    out = {}
    for c in columns:
        col = [t[c] for t in tables]
        if c in ("dataset",):
            out[c] = np.concatenate([np.asarray(x.to_pylist()) for x in col])
        elif c == "episode_index":
            out[c] = np.concatenate([x.to_numpy() for x in col])
        else:
            out[c] = np.concatenate(
                [np.asarray(x.combine_chunks().flatten()).reshape(len(x), -1) for x in col]
            )
    return out


def split_parts(datasets, episodes, val, test):
    """FORMAT/`chunk_data` split: xxh3_64("dataset/episode") >> 11 over 2^53."""
    keys = sorted(set(zip(datasets.tolist(), episodes.tolist())))
    point = {k: (xxhash.xxh3_64_intdigest(f"{k[0]}/{k[1]}".encode()) >> 11) / 2.0**53 for k in keys}
    part = {k: "val" if p < val else "test" if p < val + test else "train" for k, p in point.items()}
    assert {"val", "test", "train"} <= set(part.values()), "edge-case split rules not reproduced"
    return np.asarray([part[k] for k in zip(datasets.tolist(), episodes.tolist())])


def chunk_mse(y, a, valid, mask):
    m = valid[:, :, None] & mask[:, None, :]
    return (((y - a) ** 2) * m).sum((1, 2)) / m.sum((1, 2))


def kmeans(pts, k, iters, rng):
    """Lloyd's k-means from k distinct random points; an empty entry keeps its place."""
    cb = pts[rng.choice(len(pts), k, replace=False)].copy()
    for _ in range(iters):
        lab = nearest(pts, cb)
        sums = np.zeros_like(cb)
        np.add.at(sums, lab, pts)
        cnt = np.bincount(lab, minlength=k)
        cb[cnt > 0] = sums[cnt > 0] / cnt[cnt > 0, None]
    return cb


def nearest(pts, cb):
    c2 = (cb**2).sum(1)
    return np.concatenate(
        [(c2[None, :] - 2 * pts[i : i + 4096] @ cb.T).argmin(1) for i in range(0, len(pts), 4096)]
    )


def crossfit_coefs(tok, coefs_true, rows, episode_ids, folds, iters, rng):
    """Out-of-fold reconstructed coefficients for `rows` (module docs)."""
    eps = np.unique(episode_ids[rows])
    fold_of = {e: i % folds for i, e in enumerate(rng.permutation(eps))}
    fold = np.asarray([fold_of[e] for e in episode_ids[rows]])
    out = np.zeros((len(rows), coefs_true.shape[1]))
    for f in range(folds):
        fit, use = rows[fold != f], rows[fold == f]
        for ax in tok.groups:
            cb = kmeans(coefs_true[fit][:, ax].astype(np.float32), tok.codebook, iters, rng)
            out[np.flatnonzero(fold == f)[:, None], ax[None, :]] = cb[nearest(coefs_true[use][:, ax].astype(np.float32), cb)]
        print(f"# crossfit fold {f + 1}/{folds}: fitted on {len(fit)} chunks, coded {len(use)}", file=sys.stderr)
    return out


def wmask_rows(valid, mask, tok, rows):
    return (valid[rows][:, :, None] & mask[rows][:, None, tok.active]).reshape(len(rows), -1)


def chunk_mse_values(resid, m):
    return float(((resid**2 * m).sum(1) / m.sum(1)).mean())


def gelu(x):
    return 0.5 * x * (1 + np.tanh(0.7978845608 * (x + 0.044715 * x**3)))


def gelu_grad(x):
    t = np.tanh(0.7978845608 * (x + 0.044715 * x**3))
    return 0.5 * (1 + t) + 0.5 * x * (1 - t**2) * 0.7978845608 * (1 + 3 * 0.044715 * x**2)


class Mlp:
    def __init__(self, dims, rng):
        self.w = [rng.normal(0, (2 / i) ** 0.5, (i, o)).astype(np.float32) for i, o in zip(dims, dims[1:])]
        self.w[-1] *= 0.0
        self.b = [np.zeros(o, np.float32) for o in dims[1:]]
        self.m = [np.zeros_like(p) for p in self.w + self.b]
        self.v = [np.zeros_like(p) for p in self.w + self.b]
        self.t = 0

    def forward(self, x):
        acts, pre = [x], []
        for i, (w, b) in enumerate(zip(self.w, self.b)):
            z = acts[-1] @ w + b
            pre.append(z)
            acts.append(gelu(z) if i < len(self.w) - 1 else z)
        return acts, pre

    def step(self, x, target, wmask, lr, wd):
        acts, pre = self.forward(x)
        err = (acts[-1] - target) * wmask
        g = 2 * err / len(x)
        grads_w, grads_b = [], []
        for i in reversed(range(len(self.w))):
            grads_w.append(acts[i].T @ g)
            grads_b.append(g.sum(0))
            if i:
                g = (g @ self.w[i].T) * gelu_grad(pre[i - 1])
        grads = grads_w[::-1] + grads_b[::-1]
        self.t += 1
        params = self.w + self.b
        for k, (p, gr) in enumerate(zip(params, grads)):
            self.m[k] = 0.9 * self.m[k] + 0.1 * gr
            self.v[k] = 0.999 * self.v[k] + 0.001 * gr * gr
            mh = self.m[k] / (1 - 0.9**self.t)
            vh = self.v[k] / (1 - 0.999**self.t)
            p -= lr * (mh / (np.sqrt(vh) + 1e-8) + (wd * p if k < len(self.w) else 0))

    def predict(self, x):
        return self.forward(x)[0][-1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("chunks")
    ap.add_argument("--widths", default="256,1024")
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--wd", type=float, default=1e-4)
    ap.add_argument("--crossfit", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=20)
    args = ap.parse_args()
    tok = PqTokenizer.load(args.model)
    run = json.load(open(os.path.join(args.model, "run.json")))["config"]
    ch = read(args.chunks, ["dataset", "episode_index", "actions", "action_valid", "action_mask"])
    h, s = tok.horizon, tok.slots
    a = ch["actions"].reshape(-1, h, s).astype(np.float64)
    valid, mask = ch["action_valid"].astype(bool), ch["action_mask"].astype(bool)
    part = split_parts(ch["dataset"], ch["episode_index"], run["val_fraction"], run["test_fraction"])
    codes = tok.encode(a)
    recon = tok.decode(codes)
    coefs = np.zeros((len(codes), len(tok.basis)))
    for g, (ax, cb) in enumerate(zip(tok.groups, tok.codebooks)):
        coefs[:, ax] = cb[codes[:, g]]
    order = np.asarray(sum((list(g) for g in tok.groups), []))
    scale = coefs[part == "train"][:, order].std(0) + 1e-12
    feat = (coefs[:, order] / scale).astype(np.float32)
    resid = (a - recon)[:, :, tok.active].reshape(len(a), -1)
    # The regressions learn from (train_feat, train_resid); scoring uses the shipped code.
    train_feat, train_resid = feat, resid
    if args.crossfit:
        tr_rows = np.flatnonzero(part == "train")
        keys = list(zip(ch["dataset"].tolist(), ch["episode_index"].tolist()))
        ids = {k: i for i, k in enumerate(sorted(set(keys)))}
        epi = np.asarray([ids[k] for k in keys])
        true = (tok._values(a) - tok.mean) @ tok.basis.T
        oof = np.zeros_like(coefs)
        oof[tr_rows] = crossfit_coefs(tok, true, tr_rows, epi, args.crossfit, args.iterations, np.random.default_rng(args.seed))
        values = tok.mean + oof @ tok.basis
        train_feat = (oof[:, order] / scale).astype(np.float32)
        train_resid = tok._values(a) - values
        err = chunk_mse_values(train_resid[tr_rows], wmask_rows(valid, mask, tok, tr_rows))
        print(f"# out-of-fold code on training chunks: MSE {err:.3e}", file=sys.stderr)
    wmask = (valid[:, :, None] & mask[:, None, tok.active]).reshape(len(a), -1).astype(np.float32)
    rows = {p: np.flatnonzero(part == p) for p in ("train", "val", "test")}

    def score(pred_resid):
        y = recon.copy()
        y[:, :, tok.active] += pred_resid.reshape(len(a), h, len(tok.active))
        return {p: float(chunk_mse(y[r], a[r], valid[r], mask[r]).mean()) for p, r in rows.items()}

    results = [("pq", "the code's reconstruction", score(np.zeros_like(resid)))]
    tr = rows["train"]
    x1 = np.hstack([feat, np.ones((len(feat), 1), np.float32)]).astype(np.float64)
    best = None
    for lam in (1e0, 1e2, 1e3, 1e4, 1e5, 1e6):
        xt = np.hstack([train_feat[tr], np.ones((len(tr), 1), np.float32)]).astype(np.float64)
        w = np.linalg.solve(xt.T @ xt + lam * np.eye(x1.shape[1]), xt.T @ train_resid[tr])
        sc = score(x1 @ w)
        if best is None or sc["val"] < best[1]["val"]:
            best = (lam, sc)
    results.append(("ridge", f"lambda {best[0]:g} (chosen on val)", best[1]))
    rng = np.random.default_rng(args.seed)
    target = train_resid.astype(np.float32)
    for width in (int(w) for w in args.widths.split(",")):
        net = Mlp([feat.shape[1], width, width, target.shape[1]], rng)
        best = None
        for ep in range(args.epochs):
            lr = args.lr * 0.5 * (1 + np.cos(np.pi * ep / args.epochs))
            perm = rng.permutation(tr)
            for i in range(0, len(perm) - 127, 128):
                b = perm[i : i + 128]
                net.step(train_feat[b], target[b], wmask[b], lr, args.wd)
            sc = score(net.predict(feat).astype(np.float64))
            print(f"# mlp-{width} epoch {ep + 1}: train {sc['train']:.3e} val {sc['val']:.3e}", file=sys.stderr)
            if best is None or sc["val"] < best[1]["val"]:
                best = (ep + 1, sc)
        results.append((f"mlp-{width}", f"best val at epoch {best[0]} of {args.epochs}", best[1]))
    base = results[0][2]["test"]
    print("| decoder | choice | train | val | test | test vs pq |")
    print("|---|---|---|---|---|---|")
    for name, note, sc in results:
        print(f"| {name} | {note} | {sc['train']:.3e} | {sc['val']:.3e} | {sc['test']:.3e} | {sc['test'] / base:.3f} |")
    for name, note, sc in results:
        print(json.dumps({"decoder": name, "choice": note, **sc, "chunks": {p: len(r) for p, r in rows.items()}}))


if __name__ == "__main__":
    main()
