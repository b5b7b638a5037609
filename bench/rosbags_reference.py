"""The reference a recording ingest is measured against: rosbags + numpy
(+ pyarrow), the way a Python user would turn one joint-state topic into
normalized chunk shards.

    rosbags_reference.py BAG OUT_DIR [--stats-only]

Reads /franka/joint_states (sensor_msgs/JointState, the 7 panda joints by
name) with rosbags' AnyReader (only that connection), resamples to 50 Hz
with numpy interpolation, takes q01/q99, and (unless --stats-only) builds
the same 30 x 49 normalized windows (the joints in slots right_arm.0-6) and
writes them with pyarrow (zstd level 3, 1024-row row groups). Used by
bench/bags_bench.py (in process) and bench/recording_rss.py (as a child,
for its peak RSS).
"""
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from rosbags.highlevel import AnyReader

H, FPS, S = 30, 50.0, 49
TOPIC = "/franka/joint_states"
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]


def reference(bag: Path, out: Path, write: bool) -> float:
    """Seconds for the whole reference; the shard lands in out/reference.parquet."""
    return sum(phases(bag, out, write).values())


def phases(bag: Path, out: Path, write: bool) -> dict:
    """Seconds per phase of the reference: read + decode, resample +
    quantiles, and (when writing) windows + table, Parquet write."""
    took = {}
    t = time.perf_counter()

    def lap(name):
        nonlocal t
        now = time.perf_counter()
        took[name] = now - t
        t = now

    times, rows = [], []
    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == TOPIC]
        for c, log_time, raw in r.messages(connections=conns):
            msg = r.deserialize(raw, c.msgtype)
            idx = [list(msg.name).index(j) for j in JOINTS]
            times.append(log_time * 1e-9)
            rows.append(np.asarray(msg.position)[idx])
    lap("read + decode")
    ts, vals = np.asarray(times), np.asarray(rows)
    grid = ts[0] + np.arange(int(np.floor((ts[-1] - ts[0]) * FPS + 1e-9)) + 1) / FPS
    res = np.stack([np.interp(grid, ts, vals[:, d]) for d in range(vals.shape[1])], axis=1)
    q01, q99 = np.quantile(res, 0.01, axis=0), np.quantile(res, 0.99, axis=0)
    lap("resample + quantiles")
    if not write:
        return took
    norm = np.zeros((len(grid), S), dtype=np.float32)
    norm[:, 7:14] = (res - q01) / np.where(q99 > q01, q99 - q01, 1) * 2 - 1  # right_arm.0-6
    idx = np.minimum(np.arange(len(grid))[:, None] + np.arange(H)[None, :], len(grid) - 1)
    chunks = norm[idx].reshape(len(grid), H * S)
    table = pa.table({
        "episode_index": pa.array(np.zeros(len(grid), dtype=np.int64)),
        "start_frame": pa.array(np.arange(len(grid), dtype=np.int64)),
        "actions": pa.FixedSizeListArray.from_arrays(pa.array(chunks.reshape(-1)), H * S),
    })
    lap("windows + table")
    out.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, out / "reference.parquet", compression="zstd", compression_level=3,
                   row_group_size=1024)
    lap("parquet write")
    return took


if __name__ == "__main__":
    secs = reference(Path(sys.argv[1]), Path(sys.argv[2]), "--stats-only" not in sys.argv[3:])
    print(f"{secs:.3f}")
