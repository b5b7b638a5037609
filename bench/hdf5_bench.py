"""HDF5 (AgiBot World, ALOHA) and RLDS ingest throughput: pipeline vs a plain
Python reference doing the same read + validate + statistics + normalize +
chunk (H=30, stride 1) + zstd parquet write, side by side in one run, with
the raw read throughput of the same files (`cat > /dev/null`) as the ceiling.

Usage: hdf5_bench.py PIPELINE_BIN [EPISODES] [REPEATS]

Data (built in a temporary folder, not timed):
  agibot  EPISODES episodes, AgiBot World raw layout, G1 trajectories cycled
          (tests/fixtures/make_hdf5_fixtures.py --bench), joint commands on
          every 2nd frame through action/joint/index, a short effector index.
  aloha   EPISODES episode_N.hdf5 files, float32, 4 cameras of real padded
          JPEG rows (BridgeData frames) + /compress_len.
  rlds    the bundled BridgeData V2 TFRecord sample, its file repeated 20x as
          20 shards of one split (500 episodes), read without TensorFlow.
Reference: h5py + numpy (hold-last-command via searchsorted) for HDF5; a
plain-Python TFRecord + tf.train.Example parse for RLDS; pyarrow parquet.
The pipeline also verifies TFRecord CRCs and hashes every input file (xxh3)
for provenance; the reference does neither. Times: best of REPEATS; the
pipeline's include process start and both job passes; the reference's
exclude interpreter start and imports. ratio = python time / this time.
"""
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

here = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(here)
sys.path.insert(0, os.path.join(repo, "tests/fixtures"))
import make_hdf5_fixtures as fx  # noqa: E402

bin_ = sys.argv[1]
n_eps = int(sys.argv[2]) if len(sys.argv) > 2 else 100
reps = int(sys.argv[3]) if len(sys.argv) > 3 else 3
H, S = 30, 49
RLDS_COPIES = 20


def slot(name):
    groups = [("left_arm", 7), ("right_arm", 7), ("left_gripper", 1), ("right_gripper", 1),
              ("left_hand", 6), ("right_hand", 6), ("left_ee_pos", 3), ("left_ee_quat", 4),
              ("right_ee_pos", 3), ("right_ee_quat", 4), ("head", 2), ("waist", 2), ("base", 3)]
    g, i = name.rsplit(".", 1)
    at = 0
    for gg, n in groups:
        if gg == g:
            return at + int(i)
        at += n
    raise KeyError(name)


def slots(*ranges):
    out = []
    for r in ranges:
        g, ab = r.rsplit(".", 1)
        a, _, b = ab.partition("-")
        out += [slot(f"{g}.{k}") for k in range(int(a), int(b or a) + 1)]
    return out


# ---------------------------------------------------------------- shared reference back end

def stats(x):
    return dict(q01=np.quantile(x, 0.01, axis=0), q99=np.quantile(x, 0.99, axis=0),
                mean=x.mean(0), std=x.std(0), min=x.min(0), max=x.max(0))


def normalize(x, st, sl):
    rng = st["q99"] - st["q01"]
    safe = np.where(rng > 0, rng, 1.0)
    y = np.where(rng > 0, (x - st["q01"]) / safe * 2 - 1, 0.0)
    u = np.zeros((x.shape[0], S), dtype=np.float32)
    u[:, sl] = y
    return u


def chunk_and_write(episodes, aslots, sslots, out, name):
    """episodes: (index, action (T,A), state (T,B), ts (T,), instruction, subtask list or None)."""
    A = stats(np.concatenate([e[1] for e in episodes]).astype(np.float64))
    St = stats(np.concatenate([e[2] for e in episodes]).astype(np.float64))
    amask = np.zeros(S, dtype=bool)
    amask[aslots] = True
    os.makedirs(out, exist_ok=True)
    part, buf = [0], []

    def flush():
        if not buf:
            return
        cols = {k: np.concatenate([b[k] for b in buf]) for k in buf[0]}
        n = len(cols["episode_index"])
        fsl = lambda v, w, typ: pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1), type=typ), w)
        table = pa.table({
            "dataset": pa.array([name] * n),
            "episode_index": cols["episode_index"], "start_frame": cols["start_frame"],
            "timestamp": cols["timestamp"],
            "actions": fsl(cols["actions"], H * S, pa.float32()),
            "action_valid": fsl(cols["valid"], H, pa.bool_()),
            "action_mask": fsl(np.tile(amask, n), S, pa.bool_()),
            "state": fsl(cols["state"], S, pa.float32()),
            "instruction": pa.array(cols["instruction"]), "subtask": pa.array(cols["subtask"]),
        })
        pq.write_table(table, f"{out}/part-{part[0]:04d}.parquet", compression="zstd", row_group_size=1024)
        part[0] += 1
        buf.clear()

    for i, a, s, ts, ins, sub in episodes:
        T = a.shape[0]
        na, ns = normalize(a, A, aslots), normalize(s, St, sslots)
        starts = np.arange(T)
        steps = starts[:, None] + np.arange(H)[None, :]
        buf.append(dict(episode_index=np.full(T, i), start_frame=starts, timestamp=ts,
                        actions=na[np.minimum(steps, T - 1)], valid=steps < T, state=ns,
                        instruction=np.array([ins] * T, dtype=object),
                        subtask=np.array(sub if sub is not None else [None] * T, dtype=object)))
        if sum(len(b["start_frame"]) for b in buf) >= 4096:
            flush()
    flush()


def check(i, a, s, ts):
    assert np.isfinite(a).all() and np.isfinite(s).all(), i
    assert (np.diff(ts) > 0).all(), i


# ---------------------------------------------------------------- references

AGI_A = [("action/joint/position", slots("left_arm.0-6", "right_arm.0-6")),
         ("action/effector/position", slots("left_gripper.0", "right_gripper.0"))]
AGI_S = [("state/joint/position", slots("left_arm.0-6", "right_arm.0-6")),
         ("state/effector/position", slots("left_gripper.0", "right_gripper.0")),
         ("state/end/position", slots("left_ee_pos.0-2", "right_ee_pos.0-2")),
         ("state/end/orientation", slots("left_ee_quat.0-3", "right_ee_quat.0-3"))]


def ref_agibot(root, out):
    episodes = []
    for tf in sorted(os.listdir(f"{root}/task_info")):
        task = tf[len("task_"):-len(".json")]
        for e in json.load(open(f"{root}/task_info/{tf}")):
            ep = e["episode_id"]
            with h5py.File(f"{root}/proprio_stats/{task}/{ep}/proprio_stats.h5", "r") as f:
                t = f["timestamp"][...]
                n = len(t)
                ts = (t - t[0]) * 1e-9
                acts = []
                for k, _ in AGI_A:
                    x = f[k][...].reshape(f[k].shape[0], -1)
                    ik = k.rsplit("/", 1)[0] + "/index"
                    if ik in f and f[ik].shape[0] > 0:
                        idx = f[ik][...]
                        rows = np.maximum(np.searchsorted(idx, np.arange(n), side="right") - 1, 0)
                        x = x[rows]
                    acts.append(x)
                st = [f[k][...].reshape(n, -1) for k, _ in AGI_S]
            a, s = np.concatenate(acts, 1), np.concatenate(st, 1)
            check(ep, a, s, ts)
            sub = np.full(n, None, dtype=object)
            for c in e["label_info"]["action_config"]:
                sub[c["start_frame"]:min(c["end_frame"], n)] = c["action_text"]
            episodes.append((ep, a, s, ts, e["task_name"], sub))
    sl = lambda t: [x for _, s in t for x in s]
    chunk_and_write(episodes, sl(AGI_A), sl(AGI_S), out, "agibot")
    return sum(e[1].shape[0] for e in episodes)


ALOHA_SLOTS = slots("left_arm.0-5", "left_gripper.0", "right_arm.0-5", "right_gripper.0")


def ref_aloha(root, out, fps=50.0):
    episodes = []
    names = sorted((int(n[len("episode_"):-len(".hdf5")]), n) for n in os.listdir(root) if n.endswith(".hdf5"))
    for i, n in names:
        with h5py.File(f"{root}/{n}", "r") as f:
            s = f["/observations/qpos"][...]
            a = f["/action"][...]
            T = s.shape[0]
            assert a.shape[0] == T
            lens = f["/compress_len"][...] if "/compress_len" in f else None
            width = 0
            for cam in f["/observations/images"]:
                d = f[f"/observations/images/{cam}"]
                assert d.shape[0] >= T and d.dtype == np.uint8
                width = max(width, d.shape[1] if d.ndim == 2 else 0)
            if lens is not None:
                assert (lens[:, :T] >= 1).all() and (lens[:, :T] <= width).all()
        ts = np.arange(T) / fps
        check(i, a, s, ts)
        episodes.append((i, a, s, ts, "Pick up the yellow bottle on the table.", None))
    chunk_and_write(episodes, ALOHA_SLOTS, ALOHA_SLOTS, out, "aloha")
    return sum(e[1].shape[0] for e in episodes)


RLDS_SLOTS = slots("right_ee_pos.0-2", "right_ee_quat.0-2", "right_gripper.0")


def ref_rlds(root, out, fps=5.0):
    episodes = []
    want = {"steps/action", "steps/observation/state", "steps/language_instruction"}
    files = sorted(n for n in os.listdir(root) if ".tfrecord-" in n)
    i = 0
    for fn in files:
        for rec in fx.tfrecords(f"{root}/{fn}"):
            ex = fx.parse_example(rec, want)
            a = ex["steps/action"].reshape(-1, 7)
            T = a.shape[0]
            s = ex["steps/observation/state"].reshape(T, 7)
            ins = ex["steps/language_instruction"]
            ts = np.arange(T) / fps
            check(i, a, s, ts)
            episodes.append((i, a, s, ts, ins[0].decode(), None))
            i += 1
    chunk_and_write(episodes, RLDS_SLOTS, RLDS_SLOTS, out, "bridge")
    return sum(e[1].shape[0] for e in episodes)


# ---------------------------------------------------------------- data and configs

def rlds_copies(dst):
    src = os.path.join(repo, "tests/data/rlds-bridge-debug/1.0.0")
    os.makedirs(dst)
    shutil.copy(f"{src}/features.json", dst)
    info = json.load(open(f"{src}/dataset_info.json"))
    for sp in info["splits"]:
        if sp["name"] == "train":
            sp["shardLengths"] = ["25"] * RLDS_COPIES
    json.dump(info, open(f"{dst}/dataset_info.json", "w"))
    name = "bridge_dataset-train.tfrecord-00000-of-00001"
    for k in range(RLDS_COPIES):
        shutil.copy(f"{src}/{name}", f"{dst}/bridge_dataset-train.tfrecord-{k:05d}-of-{RLDS_COPIES:05d}")


CONFIGS = {
    "agibot": """
[[sources]]
name = "agibot"
type = "agibot"
path = "{root}"
embodiment = "agibot_g1"
""",
    "aloha": """
[[sources]]
name = "aloha"
type = "aloha"
path = "{root}"
embodiment = "aloha"
instruction = "Pick up the yellow bottle on the table."
slots.action = ["left_arm.0-5", "left_gripper.0", "right_arm.0-5", "right_gripper.0"]
""",
    "rlds": """
[[sources]]
name = "bridge"
type = "rlds"
path = "{root}"
embodiment = "widowx_bridge"
split = "train"
fps = 5
slots.action = ["right_ee_pos.0-2", "right_ee_quat.0-2", "right_gripper.0"]
""",
}


def files_under(root):
    for d, _, fs in os.walk(root):
        for f in fs:
            p = os.path.join(d, f)
            if not os.path.islink(p):
                yield p


def main():
    cores = os.cpu_count()
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        subprocess.run([sys.executable, os.path.join(repo, "tests/fixtures/make_hdf5_fixtures.py"), tmp,
                        "--bench", str(n_eps)], check=True)
        rlds_copies(f"{tmp}/rlds")
        print(f"(data built in {time.perf_counter() - t:.1f} s)", file=sys.stderr)
        roots = {"agibot": f"{tmp}/agibot", "aloha": f"{tmp}/aloha", "rlds": f"{tmp}/rlds"}
        refs = {"agibot": ref_agibot, "aloha": ref_aloha, "rlds": ref_rlds}
        rows = []
        for name, root in roots.items():
            cfg = f"{tmp}/{name}.toml"
            with open(cfg, "w") as f:
                f.write(CONFIGS[name].format(root=root))
            files = list(files_under(root))
            nbytes = sum(os.path.getsize(p) for p in files)
            # Warm the page cache, then time cat as the ceiling.
            subprocess.run(["cat", *files], stdout=subprocess.DEVNULL, check=True)

            def cat():
                t = time.perf_counter()
                subprocess.run(["cat", *files], stdout=subprocess.DEVNULL, check=True)
                return time.perf_counter() - t

            frames = [0]

            def py():
                out = f"{tmp}/py-{name}-{time.time_ns()}"
                t = time.perf_counter()
                frames[0] = refs[name](root, out)
                dt = time.perf_counter() - t
                shutil.rmtree(out)
                return dt

            def rust(workers):
                def once():
                    out = f"{tmp}/rs-{name}-{time.time_ns()}"
                    t = time.perf_counter()
                    subprocess.run([bin_, "ingest", "--config", cfg, "--out", out, "--workers", str(workers),
                                    "--no-progress"], check=True, capture_output=True)
                    dt = time.perf_counter() - t
                    m = json.load(open(f"{out}/manifest.json"))
                    assert m["attrs"]["failed_units"] == [], m["attrs"]["failed_units"]
                    assert m["attrs"]["frames"] == frames[0], (m["attrs"]["frames"], frames[0])
                    shutil.rmtree(out)
                    return dt
                return once

            best = lambda f: min(f() for _ in range(reps))
            tp = best(py)
            t1, tn, tc = best(rust(1)), best(rust(cores)), best(cat)
            rows.append((name, frames[0], nbytes, tp, t1, tn, tc))

    print(f"{'dataset':<8} {'frames':>7} {'MB':>7} {'implementation':<24} {'workers':>7} {'wall_s':>8} "
          f"{'frames/s':>10} {'MB/s':>8} {'ratio':>6}")
    for name, fr, nb, tp, t1, tn, tc in rows:
        mb = nb / 1e6
        for impl, w, t, ratio in [("python reference", 1, tp, 1.0), ("pipeline ingest", 1, t1, tp / t1),
                                  ("pipeline ingest", cores, tn, tp / tn), ("cat > /dev/null", 1, tc, None)]:
            r = f"{ratio:>6.2f}" if ratio is not None else f"{'-':>6}"
            print(f"{name:<8} {fr:>7} {mb:>7.1f} {impl:<24} {w:>7} {t:>8.3f} {fr / t:>10.0f} {mb / t:>8.0f} {r}")
    print(f"best of {reps} runs each; {n_eps} episodes for agibot/aloha; rlds = the bundled sample x{RLDS_COPIES}; "
          "ratio = python wall time / this wall time; cat reads warm page cache")


if __name__ == "__main__":
    main()
