"""Ingest throughput, pipeline vs a plain pyarrow/numpy reference, in one run.

Usage: ingest_bench.py PIPELINE_BIN [REPEATS]
Both do stats + normalize + chunk (H=30, stride 1) + zstd parquet writes on
the bundled G1 dataset (LeRobot v2.1, 35,965 frames). Best of REPEATS wall
times; the ratio is python time / pipeline time.
"""
import json
import os
import subprocess
import sys
import tempfile
import time

bin_, reps = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 3
here = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(here)
g1 = os.path.join(repo, "data/lerobot-v21-unitree-g1")
frames = 35965
slots = ",".join(str(i) for i in list(range(0, 14)) + list(range(16, 28)))


def best(f):
    return min(f() for _ in range(reps))


with tempfile.TemporaryDirectory() as tmp:
    def py():
        out = subprocess.run([sys.executable, os.path.join(here, "reference_ingest.py"), g1,
                              os.path.join(tmp, f"py{time.time_ns()}"), slots],
                             check=True, capture_output=True, text=True).stdout
        return json.loads(out)["seconds"]

    def rust(workers):
        def once():
            t = time.perf_counter()
            subprocess.run([bin_, "ingest", "--config", os.path.join(repo, "configs/demo-g1.toml"),
                            "--out", os.path.join(tmp, f"rs{time.time_ns()}"), "--workers", str(workers),
                            "--no-progress"], check=True, capture_output=True)
            return time.perf_counter() - t
        return once

    tp = best(py)
    t1 = best(rust(1))
    tn = best(rust(0))

cores = os.cpu_count()
print(f"{'implementation':<26} {'workers':>7} {'wall_s':>8} {'frames/s':>10} {'ratio':>6}")
for name, w, t in [("python (pyarrow+numpy)", 1, tp), ("pipeline ingest", 1, t1), ("pipeline ingest", cores, tn)]:
    print(f"{name:<26} {w:>7} {t:>8.3f} {frames / t:>10.0f} {tp / t:>6.2f}")
print(f"best of {reps} runs each; ratio = python wall time / this wall time "
      "(the pipeline time includes process start, two job passes and fsyncs)")
