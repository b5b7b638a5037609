"""Side-by-side recording benchmark (run by bench/bags_bench.sh).

Three ways to turn one bag of N sensor_msgs/JointState messages into
normalized 30-step chunks of the arm joints at 50 Hz:

  native          `pipeline ingest` (release): read, decode, resample,
                  statistics, chunks, zstd Parquet shards.
  rosbags         pure Python: rosbags AnyReader + deserialize_cdr, numpy
                  interpolation, the same q01/q99 normalization and chunk
                  windows built in memory (no files written).
  rosbags (pyo3)  `pipeline bag dump --via rosbags`: rosbags decoding
                  called from the pipeline binary through pyo3 (decode and
                  render only: the floor of any pyo3 route).

Prints messages/s for each and the ratios in one table.
"""
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

ROOT = Path(__file__).resolve().parent.parent
PIPELINE, N = sys.argv[1], int(sys.argv[2])
H, FPS = 30, 50.0
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]


def native(bag: Path, tmp: Path) -> float:
    cfg = tmp / "bench.toml"
    cfg.write_text(f"""
[[sources]]
name = "bench"
type = "bag"
path = "{bag}"
embodiment = "franka_panda"
fps = {FPS}
instruction = "benchmark"
[sources.bag]
[[sources.bag.action]]
topic = "/franka/joint_states"
field = "position"
names = {JOINTS!r}
slots = ["right_arm.0-6"]
[chunk]
horizon = {H}
""".replace("'", '"'))
    out = tmp / "out"
    t = time.perf_counter()
    subprocess.run([PIPELINE, "ingest", "--config", str(cfg), "--out", str(out), "--no-progress", "--force"],
                   check=True, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def python_reference(bag: Path) -> float:
    t = time.perf_counter()
    times, rows = [], []
    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == "/franka/joint_states"]
        for c, log_time, raw in r.messages(connections=conns):
            msg = r.deserialize(raw, c.msgtype)
            idx = [list(msg.name).index(j) for j in JOINTS]
            times.append(log_time * 1e-9)
            rows.append(np.asarray(msg.position)[idx])
    ts, vals = np.asarray(times), np.asarray(rows)
    grid = ts[0] + np.arange(int(np.floor((ts[-1] - ts[0]) * FPS + 1e-9)) + 1) / FPS
    res = np.stack([np.interp(grid, ts, vals[:, d]) for d in range(vals.shape[1])], axis=1)
    q01, q99 = np.quantile(res, 0.01, axis=0), np.quantile(res, 0.99, axis=0)
    norm = (res - q01) / np.where(q99 > q01, q99 - q01, 1) * 2 - 1
    idx = np.minimum(np.arange(len(grid))[:, None] + np.arange(H)[None, :], len(grid) - 1)
    chunks = norm[idx].astype(np.float32)
    assert chunks.shape == (len(grid), H, 7)
    return time.perf_counter() - t


def pyo3(bag: Path) -> float:
    t = time.perf_counter()
    out = subprocess.run([PIPELINE, "bag", "dump", str(bag), "--via", "rosbags", "--count-only"],
                         check=True, capture_output=True, text=True).stdout.strip()
    assert int(out) == N, out
    return time.perf_counter() - t


def main():
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        subprocess.run([sys.executable, str(ROOT / "tests/fixtures/make_bags.py"), str(tmp), "--bench", str(N)],
                       check=True)
        bag = tmp / f"bench_joint_states_{N}"
        size = sum(f.stat().st_size for f in bag.iterdir())
        print(f"bag: {N} JointState messages (7 joints), ROS 2 MCAP, {size / 2**20:.1f} MiB")
        native(bag, tmp)  # warm the page cache and the binary
        runs = {
            "native pipeline ingest": min(native(bag, tmp) for _ in range(3)),
            "rosbags pure Python": python_reference(bag),
            "rosbags through pyo3": pyo3(bag),
        }
        base = runs["native pipeline ingest"]
        print(f"{'path':<26}{'seconds':>10}{'msg/s':>14}{'native is':>12}")
        for name, s in runs.items():
            print(f"{name:<26}{s:>10.3f}{N / s:>14,.0f}{s / base:>11.1f}x")


main()
