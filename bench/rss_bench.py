#!/usr/bin/env python3
"""Peak resident memory of `pipeline ingest` and `pipeline tokenize` on the
bundled G1 data (1x) and on ten times as much (10x).

The 10x job is the same LeRobot v2.1 dataset listed as ten sources (g1_0 ..
g1_9) over one read-only copy: every episode is read, resampled, chunked and
written ten times, which is what ten times the data costs the pipeline (the
OS page cache is not part of a process's RSS). Tokenize then runs over
each ingest output with one tiny FACT checkpoint trained on the 1x output.

Each child's peak RSS comes from os.wait4 (its own getrusage), so the
numbers are per command, not the maximum over everything this script ran.

Usage: rss_bench.py PIPELINE_BIN WORK_DIR  (prints a table and JSON)
"""
import json
import os
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
G1 = os.path.join(REPO, "data/lerobot-v21-unitree-g1")
SLOTS = '["left_arm.0-6", "right_arm.0-6", "left_hand.0-5", "right_hand.0-5"]'

TINY_FACT = """
validate_every = 0
checkpoint_every = 1000
val_max_chunks = 64
log_every = 10

[model]
code_len = 4
code_bits = 8
d_model = 32
heads = 2
enc_layers = 1
dec_layers = 1
mlp_ratio = 2
time_freq_dim = 16
decode_steps = 4

[train]
steps = 20
batch_size = 32
lr = 3e-3
warmup_steps = 5
seed = 7
"""


def measured(args):
    """Run args, return (peak RSS MiB, seconds). Uses wait4 on the child."""
    t0 = time.time()
    pid = os.fork()
    if pid == 0:
        os.environ["RUST_LOG"] = "warn"
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.execv(args[0], args)
    _, status, ru = os.wait4(pid, 0)
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        sys.exit(f"{' '.join(args)} exited {code}")
    return ru.ru_maxrss / 1024.0, time.time() - t0


def ingest_config(path, copies):
    srcs = []
    for i in range(copies):
        srcs.append(f"""[[sources]]
name = "g1_{i}"
type = "lerobot"
path = "{G1}"
embodiment = "unitree_g1_inspire"
slots.action = {SLOTS}
""")
    with open(path, "w") as f:
        f.write("\n".join(srcs) + "\n[shards]\nrow_group_rows = 1024\n")


def main():
    exe, work = sys.argv[1], sys.argv[2]
    os.makedirs(work, exist_ok=True)
    rows = []
    outs = {}
    for scale in (1, 10):
        cfg = os.path.join(work, f"ingest-{scale}x.toml")
        ingest_config(cfg, scale)
        out = os.path.join(work, f"chunks-{scale}x")
        rss, secs = measured([exe, "ingest", "--config", cfg, "--out", out, "--no-progress"])
        m = json.load(open(os.path.join(out, "manifest.json")))
        rows.append(("ingest", f"{scale}x", m["total_rows"], rss, secs))
        outs[scale] = out
    fact_cfg = os.path.join(work, "fact-tiny.toml")
    open(fact_cfg, "w").write(TINY_FACT)
    model = os.path.join(work, "fact")
    subprocess.run([exe, "train-tokenizer", "--config", fact_cfg, "--data", outs[1], "--out", model, "--no-progress"],
                   check=True, stdout=subprocess.DEVNULL)
    for scale in (1, 10):
        out = os.path.join(work, f"codes-{scale}x")
        rss, secs = measured([exe, "tokenize", "--model", model, "--data", outs[scale], "--out", out, "--no-progress"])
        m = json.load(open(os.path.join(out, "manifest.json")))
        rows.append(("tokenize", f"{scale}x", m["total_rows"], rss, secs))
    print(f"{'command':<10} {'data':<5} {'rows':>9} {'peak RSS MiB':>13} {'seconds':>8}")
    for c, s, n, r, t in rows:
        print(f"{c:<10} {s:<5} {n:>9} {r:>13.1f} {t:>8.1f}")
    print(json.dumps([dict(command=c, data=s, rows=n, peak_rss_mib=round(r, 1), seconds=round(t, 1)) for c, s, n, r, t in rows]))


if __name__ == "__main__":
    main()
