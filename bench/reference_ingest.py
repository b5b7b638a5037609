"""Plain Python reference for `pipeline ingest` on a LeRobot v2.x dataset.

Does the same work with pyarrow + numpy: read every episode parquet, check
values and timestamps, compute per-dimension statistics (numpy quantiles),
normalize with q01/q99 into the 49-slot unified layout, cut horizon-H chunks
with tail padding and validity masks, and write zstd parquet shards.

Usage: reference_ingest.py LEROBOT_ROOT OUT_DIR SLOT_INDEX_LIST [H]
"""
import json
import os
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

root, out, slot_list = sys.argv[1], sys.argv[2], sys.argv[3]
H = int(sys.argv[4]) if len(sys.argv) > 4 else 30
S = 49
slots = [int(x) for x in slot_list.split(",")]
os.makedirs(out, exist_ok=True)
t0 = time.perf_counter()
info = json.load(open(f"{root}/meta/info.json"))
eps = [json.loads(l) for l in open(f"{root}/meta/episodes.jsonl") if l.strip()]
tasks = {json.loads(l)["task_index"]: json.loads(l)["task"] for l in open(f"{root}/meta/tasks.jsonl") if l.strip()}

episodes = []
for e in eps:
    i = e["episode_index"]
    t = pq.read_table(f"{root}/data/chunk-{i // info['chunks_size']:03d}/episode_{i:06d}.parquet")
    a = t.column("action").combine_chunks().flatten().to_numpy().reshape(t.num_rows, -1)
    s = t.column("observation.state").combine_chunks().flatten().to_numpy().reshape(t.num_rows, -1)
    ts = t.column("timestamp").to_numpy().astype(np.float64)
    task = t.column("task_index").to_numpy()
    assert np.isfinite(a).all() and np.isfinite(s).all(), i
    assert (np.diff(ts) > 0).all(), i
    episodes.append((i, a, s, ts, task))

def stats(x):
    return dict(mean=x.mean(0), std=x.std(0), min=x.min(0), max=x.max(0),
                q01=np.quantile(x, 0.01, axis=0), q99=np.quantile(x, 0.99, axis=0))

A = stats(np.concatenate([e[1] for e in episodes]).astype(np.float64))
St = stats(np.concatenate([e[2] for e in episodes]).astype(np.float64))

def normalize(x, st):
    rng = st["q99"] - st["q01"]
    safe = np.where(rng > 0, rng, 1.0)
    y = np.where(rng > 0, (x - st["q01"]) / safe * 2 - 1, 0.0)
    u = np.zeros((x.shape[0], S), dtype=np.float32)
    u[:, slots] = y
    return u

mask = np.zeros(S, dtype=bool)
mask[slots] = True
part, buf, frames = 0, [], 0
def flush():
    global part, buf
    if not buf:
        return
    cols = {k: np.concatenate([b[k] for b in buf]) for k in buf[0]}
    n = len(cols["episode_index"])
    fsl = lambda v, w, typ: pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1), type=typ), w)
    table = pa.table({
        "dataset": pa.array(["g1"] * n),
        "episode_index": cols["episode_index"],
        "start_frame": cols["start_frame"],
        "timestamp": cols["timestamp"],
        "actions": fsl(cols["actions"], H * S, pa.float32()),
        "action_valid": fsl(cols["valid"], H, pa.bool_()),
        "action_mask": fsl(np.tile(mask, n), S, pa.bool_()),
        "state": fsl(cols["state"], S, pa.float32()),
        "instruction": pa.array(cols["instruction"]),
    })
    pq.write_table(table, f"{out}/part-{part:04d}.parquet", compression="zstd", row_group_size=1024)
    part += 1
    buf = []

for i, a, s, ts, task in episodes:
    T = a.shape[0]
    na, ns = normalize(a, A), normalize(s, St)
    starts = np.arange(T)
    idx = np.minimum(starts[:, None] + np.arange(H)[None, :], T - 1)
    buf.append(dict(
        episode_index=np.full(T, i), start_frame=starts, timestamp=ts,
        actions=na[idx], valid=(starts[:, None] + np.arange(H)[None, :]) < T,
        state=ns, instruction=np.array([tasks[k] for k in task], dtype=object)))
    frames += T
    if sum(len(b["start_frame"]) for b in buf) >= 4096:
        flush()
flush()
dt = time.perf_counter() - t0
print(json.dumps({"frames": frames, "seconds": dt}))
