"""A training run that changes world size at a resume reads the same global
stream as one uninterrupted run (vla_stream.MixedStream).

    check_world_resume.py STREAM K

Steps 0..K are read by 2 ranks and steps K.. by 4 (and the reverse, 4 then
2); the union of what the ranks yield, ordered by stream index, must be
every row of the stream exactly once (pyarrow over the shards), each rank's
samples of a step the contiguous slot range r * B / W .. (r + 1) * B / W,
and every sample's content the stream's row. Prints one JSON line.
"""
import glob
import json
import os
import sys

import pyarrow.parquet as pq

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "python"))
from vla_stream import MixedStream  # noqa: E402


def read_all(path):
    rows = []
    for f in sorted(glob.glob(os.path.join(path, "*.parquet"))):
        rows.extend(pq.read_table(f).to_pylist())
    return {r["index"]: r for r in rows}


def run(path, k, worlds):
    full = read_all(path)
    b = json.load(open(os.path.join(path, "manifest.json")))["attrs"]["global_batch"]
    got = []
    for (w, start, stop) in ((worlds[0], 0, k), (worlds[1], k, None)):
        for r in range(w):
            for s in MixedStream(path, rank=r, world_size=w, start_step=start, worker_info=(0, 1)):
                if stop is not None and s["step"] >= stop:
                    break
                lo = r * b // w
                assert lo <= s["slot"] < lo + b // w, (w, r, s["step"], s["slot"])
                assert s == full[s["index"]], s["index"]
                got.append(s["index"])
    assert sorted(got) == sorted(full), (len(got), len(full))
    assert len(set(got)) == len(got), "a sample read twice"
    return len(got)


def main():
    path, k = sys.argv[1], int(sys.argv[2])
    out = {f"{a}->{b}": run(path, k, (a, b)) for a, b in ((2, 4), (4, 2))}
    print(json.dumps({"resume_step": k, "samples": out}))


if __name__ == "__main__":
    main()
