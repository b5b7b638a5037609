"""Mixed-stream samples/s: pipeline mix + pyarrow reader vs HF interleave_datasets.

usage: mix_bench.py PIPELINE_BIN STEPS REPEATS
Both sides produce the same number of samples (STEPS x 64) from the same
parquet sources (general VQA, embodied VQA, action codes) with the same
probabilities (0.3 / 0.2 / 0.5) and materialize every sample as a Python
dict. Ours = write the stream (`pipeline mix --stage 2 --workers 0`) + read
it back; HF = load the parquet files + interleave_datasets + iterate.
The best of REPEATS runs of each side is reported.
"""

import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "python"))
from vla_stream import MixedStream  # noqa: E402

import datasets  # noqa: E402

binary, steps, repeats = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
root = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sources = {
    "general_vqa": os.path.join(root, "out/vqa-demo"),
    "embodied_vqa": os.path.join(root, "out/embodied-g1"),
    "action": os.path.join(root, "out/codes-demo"),
}
probs = {"general_vqa": 0.3, "embodied_vqa": 0.2, "action": 0.5}
batch = 64
n = steps * batch

tmp = tempfile.mkdtemp(prefix="mix-bench-")
cfg = os.path.join(tmp, "mix.toml")
with open(cfg, "w") as f:
    f.write(f"seed = 0\nglobal_batch = {batch}\nsteps_per_unit = 128\n")
    f.write("[tokens]\naction_count = 4096\n")
    for k, p in sources.items():
        f.write(f'[[sources]]\nid = "{k}"\npath = "{p}"\n')
    f.write(f"[[stage]]\nid = 2\nsteps = {steps}\n")
    for k, w in probs.items():
        f.write(f'[[stage.sources]]\nsource = "{k}"\nweight = {w}\n')


def ours(i):
    out = os.path.join(tmp, f"stream-{i}")
    t0 = time.perf_counter()
    subprocess.run([binary, "mix", "--stage", "2", "--config", cfg, "--out", out,
                    "--no-progress"], check=True, stdout=subprocess.DEVNULL,
                   env=dict(os.environ, RUST_LOG="warn"))
    t1 = time.perf_counter()
    count = sum(1 for _ in MixedStream(out))
    t2 = time.perf_counter()
    assert count == n, (count, n)
    return t2 - t0, t1 - t0, t2 - t1


def shard_files(d):
    with open(os.path.join(d, "manifest.json")) as f:
        m = json.load(f)
    return [os.path.join(d, s["file"]) for s in m["shards"]]


def hf(i):
    cache = os.path.join(tmp, f"hf-cache-{i}")
    t0 = time.perf_counter()
    ds = [datasets.Dataset.from_parquet(shard_files(sources[k]), cache_dir=cache)
          for k in probs]
    tl = time.perf_counter()
    mixed = datasets.interleave_datasets(ds, probabilities=list(probs.values()), seed=0,
                                         stopping_strategy="all_exhausted")
    count = 0
    for _ in mixed:
        count += 1
        if count == n:
            break
    t1 = time.perf_counter()
    # all_exhausted may stop before n when the largest source runs out
    scale = n / count
    return (t1 - t0) * scale, tl - t0, (t1 - tl) * scale


datasets.disable_progress_bars()
best_ours = min((ours(i) for i in range(repeats)), key=lambda x: x[0])
best_hf = min((hf(i) for i in range(repeats)), key=lambda x: x[0])
ro, rh = n / best_ours[0], n / best_hf[0]
print(f"samples: {n} ({steps} steps x {batch}), sources {', '.join(f'{k}={v}' for k, v in probs.items())}")
print(f"pipeline mix + reader: {ro:10.0f} samples/s  (write {best_ours[1]:.2f} s, read {best_ours[2]:.2f} s)")
print(f"HF interleave_datasets:{rh:10.0f} samples/s  (parquet load {best_hf[1]:.2f} s, "
      f"interleave + iterate {best_hf[2]:.2f} s)")
print(f"iteration only: pipeline reader {n / best_ours[2]:.0f} samples/s, "
      f"HF {n / best_hf[2]:.0f} samples/s")
print(f"ratio (pipeline / HF): {ro / rh:.2f}")
