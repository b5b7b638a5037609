"""Episode quality and `[filter]` decisions computed from raw LeRobot files.

Usage:
  quality_reference.py make G1_ROOT OUT_ROOT EPISODES
      Copies the metadata and the first EPISODES episodes of the bundled
      Unitree G1 dataset and damages some with pyarrow:
        2: action dimension 4 of frame 10 is NaN
        3: timestamps from frame 50 on are 0.5 s later (one gap)
        4: every action row is row 0 (idle in every step)
        5: the action and state of episode 1 (a duplicate; its length in
           episodes.jsonl set to episode 1's)
  quality_reference.py check ROOT QUALITY_JSON TOL GAP_FACTOR MAX_IDLE
      Recomputes each episode's quality from ROOT's parquet files with numpy
      (and xxhash for the content hash), applies the filter rules
      (drop_non_finite, drop_gaps, max_idle_fraction, drop_duplicates, in
      that order; the first copy of a content kept), and compares every
      field with the pipeline's quality.json. Prints the expected dropped
      episodes as JSON: [[episode, rule], ...].
"""
import json
import os
import shutil
import struct
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import xxhash


def rel(info, ep):
    return info["data_path"].format(episode_chunk=ep // info["chunks_size"], episode_index=ep)


def fixed(values, dim):
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float32()), dim)


def replace(t, name, arr):
    i = t.schema.get_field_index(name)
    return t.set_column(i, t.schema.field(i), arr)


def matrix(t, name):
    col = t.column(name).combine_chunks()
    dim = col.type.list_size
    return np.array(col.values.to_numpy(zero_copy_only=False), np.float32).reshape(-1, dim)


def make(g1, out, n):
    shutil.copytree(os.path.join(g1, "meta"), os.path.join(out, "meta"))
    info = json.load(open(os.path.join(g1, "meta/info.json")))
    lines = open(os.path.join(g1, "meta/episodes.jsonl")).read().splitlines()[:n]
    tables = [pq.read_table(os.path.join(g1, rel(info, ep))) for ep in range(n)]
    a = matrix(tables[2], "action")
    a[10, 4] = np.nan
    tables[2] = replace(tables[2], "action", fixed(a, a.shape[1]))
    ts = np.asarray(tables[3].column("timestamp").to_numpy(), np.float32).copy()
    ts[50:] += np.float32(0.5)
    tables[3] = replace(tables[3], "timestamp", pa.array(ts, pa.float32()))
    a = matrix(tables[4], "action")
    a[:] = a[0]
    tables[4] = replace(tables[4], "action", fixed(a, a.shape[1]))
    # Episode 5 becomes episode 1's data under its own indices.
    dup = tables[1]
    m = dup.num_rows
    start = tables[5].column("index")[0].as_py()
    dup = replace(dup, "episode_index", pa.array([5] * m, pa.int64()))
    dup = replace(dup, "index", pa.array(range(start, start + m), pa.int64()))
    tables[5] = dup
    meta5 = json.loads(lines[5])
    meta5["length"] = m
    lines[5] = json.dumps(meta5)
    with open(os.path.join(out, "meta/episodes.jsonl"), "w") as f:
        f.write("\n".join(lines) + "\n")
    for ep, t in enumerate(tables):
        path = os.path.join(out, rel(info, ep))
        os.makedirs(os.path.dirname(path), exist_ok=True)
        pq.write_table(t, path)


def measure(t, fps, tol, gap_factor):
    a = matrix(t, "action")
    s = matrix(t, "observation.state")
    ts = np.asarray(t.column("timestamp").to_numpy(), np.float32).astype(np.float64)
    steps = np.diff(ts)
    a64 = a.astype(np.float64)
    idle = float((np.abs(np.diff(a64, axis=0)) <= tol).all(axis=1).mean()) if len(a) > 1 else 0.0
    spike = 0.0
    for d in range(a.shape[1]):
        col = a64[:, d]
        fin = col[np.isfinite(col)]
        rng = fin.max() - fin.min() if len(fin) else 0.0
        if rng > 0 and len(col) > 2:
            sd = np.abs(col[2:] - 2 * col[1:-1] + col[:-2]) / rng
            sd = sd[np.isfinite(sd)]
            if len(sd):
                spike = max(spike, float(sd.max()))
    non_finite = None
    for what, x in (("action", a), ("state", s)):
        bad = np.flatnonzero(~np.isfinite(x.reshape(-1)))
        if len(bad):
            f, d = divmod(int(bad[0]), x.shape[1])
            non_finite = (what, f, d)
            break
    h = xxhash.xxh3_64()
    h.update(struct.pack("<QQ", a.shape[1], s.shape[1]))
    h.update(a.astype("<f4").tobytes())
    h.update(s.astype("<f4").tobytes())
    return {
        "frames": len(a),
        "duration_s": float(ts[-1] - ts[0]),
        "idle_fraction": idle,
        "gaps": int((steps > gap_factor / fps).sum()),
        "max_step_s": float(steps.max()) if len(steps) else 0.0,
        "spike": spike,
        "non_finite": non_finite,
        "content_xxh3": h.hexdigest(),
    }


def check(root, quality_json, tol, gap_factor, max_idle):
    info = json.load(open(os.path.join(root, "meta/info.json")))
    got = json.load(open(quality_json))
    assert got["format"] == "vla-episode-quality" and got["version"] == 1, got["format"]
    assert got["idle_tolerance"] == tol and got["gap_factor"] == gap_factor
    expected_drops, seen = [], {}
    for e in got["episodes"]:
        ep = e["episode"]
        q = measure(pq.read_table(os.path.join(root, rel(info, ep))), info["fps"], tol, gap_factor)
        for k in ("frames", "gaps", "content_xxh3"):
            assert e[k] == q[k], (ep, k, e[k], q[k])
        for k in ("duration_s", "idle_fraction", "max_step_s", "spike"):
            assert abs(e[k] - q[k]) <= 1e-9 * max(1.0, abs(q[k])), (ep, k, e[k], q[k])
        nf = q["non_finite"]
        if nf is None:
            assert "non_finite" not in e, (ep, e)
        else:
            want = f"{nf[0]} dimension {nf[2]} is NaN at frame {nf[1]}"
            assert e["non_finite"] == want, (ep, e["non_finite"], want)
        rule = None
        if nf is not None:
            rule = "non-finite"
        elif q["gaps"] > 0:
            rule = "gaps"
        elif q["idle_fraction"] > max_idle:
            rule = "idle"
        elif q["content_xxh3"] in seen:
            rule = "duplicate of g1/%d" % seen[q["content_xxh3"]]
        else:
            seen[q["content_xxh3"]] = ep
        if rule:
            expected_drops.append([ep, rule])
        assert (e.get("dropped") is not None) == (rule is not None), (ep, e.get("dropped"), rule)
        if rule:
            assert e["dropped"].startswith(rule), (ep, e["dropped"], rule)
    print(json.dumps(expected_drops))


if __name__ == "__main__":
    if sys.argv[1] == "make":
        make(sys.argv[2], sys.argv[3], int(sys.argv[4]))
    else:
        check(sys.argv[2], sys.argv[3], float(sys.argv[4]), float(sys.argv[5]), float(sys.argv[6]))
