"""`pipeline validate` and lerobot-doctor on deliberately damaged copies of a
LeRobot dataset, finding by finding.

Usage: doctor_corruptions.py G1_ROOT WORK PIPELINE OUT_MD

Makes a clean 12-episode copy of the bundled Unitree G1 dataset (episodes
0-11, with the two published head-camera videos, 1 and 2; info.json's
totals and splits set to the copy), then one copy per damage, each made
with pyarrow / numpy / file operations:

  nan         action[4] of episode 3, frame 10 is NaN
  gap         episode 3's timestamps from frame 50 on are 0.5 s later
  frozen      episode 5's actions repeat frame 100 for frames 100-199
  stuck       action[5] moves in one step per episode and is static otherwise
  clipped     action[6] clipped at its median over the dataset
  duplicate   episode 7 is episode 6's data under its own indices
  no-video    episode 1's video file deleted
  bad-video   episode 2's video file cut to half its bytes
  count       info.json total_frames 100 more than the episodes hold
  schema      episode 10's timestamp column written as float64 (the others
              float32)
  length      episodes.jsonl says episode 4 has 50 frames more than its file
              (info.json's total_frames agreeing with the list)
  backwards   episode 8's timestamp at frame 20 repeats frame 18's
  spike       action[2] of episode 9, frame 120, 3 rad off for one frame
  bad-tail    64 KiB of zeros written over episode 2's video at 85% of its
              bytes (the first frame still decodes)

Both tools run on every copy. A finding is new when the clean copy does not
have it (the same tool, the same check and message shape). For each damage,
every new doctor WARN/FAIL must have a new `validate` finding of the
matching check, and `validate` must catch every damage; the corruptions
lerobot-doctor misses are listed. The comparison table is written to OUT_MD.
Exits 1 when a damage is missed by `validate` or a doctor finding has no
counterpart.
"""
import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

N = 12
CAM = "observation.images.cam_high"


def rel(info, ep):
    return info["data_path"].format(episode_chunk=ep // info["chunks_size"], episode_index=ep)


def video_rel(info, ep):
    return info["video_path"].format(episode_chunk=0, video_key=CAM, episode_index=ep)


def matrix(t, name):
    col = t.column(name).combine_chunks()
    return np.array(col.values.to_numpy(zero_copy_only=False), np.float32).reshape(-1, col.type.list_size)


def put(t, name, m):
    i = t.schema.get_field_index(name)
    arr = pa.FixedSizeListArray.from_arrays(pa.array(m.reshape(-1), pa.float32()), m.shape[1])
    return t.set_column(i, t.schema.field(i), arr)


def clean_copy(g1, dst):
    info = json.load(open(os.path.join(g1, "meta/info.json")))
    os.makedirs(os.path.join(dst, "meta"))
    for name in ("tasks.jsonl",):
        shutil.copy(os.path.join(g1, "meta", name), os.path.join(dst, "meta", name))
    for name in ("episodes.jsonl", "episodes_stats.jsonl"):
        src = os.path.join(g1, "meta", name)
        if os.path.exists(src):
            lines = open(src).read().splitlines()[:N]
            open(os.path.join(dst, "meta", name), "w").write("\n".join(lines) + "\n")
    frames = 0
    for ep in range(N):
        p = os.path.join(dst, rel(info, ep))
        os.makedirs(os.path.dirname(p), exist_ok=True)
        shutil.copy(os.path.join(g1, rel(info, ep)), p)
        frames += pq.read_metadata(p).num_rows
        v = os.path.join(g1, video_rel(info, ep))
        if os.path.exists(v):
            os.makedirs(os.path.dirname(os.path.join(dst, video_rel(info, ep))), exist_ok=True)
            shutil.copy(v, os.path.join(dst, video_rel(info, ep)))
    info.update(total_episodes=N, total_frames=frames, total_videos=N, splits={"train": f"0:{N}"})
    json.dump(info, open(os.path.join(dst, "meta/info.json"), "w"), indent=4)
    return info


def edit_episode(root, info, ep, fn):
    p = os.path.join(root, rel(info, ep))
    t = fn(pq.read_table(p))
    os.chmod(p, 0o644)
    pq.write_table(t, p)


def damage(kind, root, info):
    if kind == "nan":
        def f(t):
            a = matrix(t, "action")
            a[10, 4] = np.nan
            return put(t, "action", a)
        edit_episode(root, info, 3, f)
    elif kind == "gap":
        def f(t):
            ts = np.array(t.column("timestamp").to_numpy(), np.float32)
            ts[50:] += np.float32(0.5)
            i = t.schema.get_field_index("timestamp")
            return t.set_column(i, t.schema.field(i), pa.array(ts, pa.float32()))
        edit_episode(root, info, 3, f)
    elif kind == "frozen":
        def f(t):
            a = matrix(t, "action")
            a[100:200] = a[100]
            return put(t, "action", a)
        edit_episode(root, info, 5, f)
    elif kind == "stuck":
        for ep in range(N):
            def f(t):
                a = matrix(t, "action")
                half = len(a) // 2
                a[:half, 5] = a[0, 5]
                a[half:, 5] = a[0, 5] + np.float32(0.1)
                return put(t, "action", a)
            edit_episode(root, info, ep, f)
    elif kind == "clipped":
        alls = [matrix(pq.read_table(os.path.join(root, rel(info, ep))), "action")[:, 6] for ep in range(N)]
        med = np.float32(np.median(np.concatenate(alls)))
        for ep in range(N):
            def f(t):
                a = matrix(t, "action")
                a[:, 6] = np.minimum(a[:, 6], med)
                return put(t, "action", a)
            edit_episode(root, info, ep, f)
    elif kind == "duplicate":
        src = pq.read_table(os.path.join(root, rel(info, 6)))
        dst_t = pq.read_table(os.path.join(root, rel(info, 7)))
        m, start = src.num_rows, dst_t.column("index")[0].as_py()
        for name, vals in (("episode_index", [7] * m), ("index", list(range(start, start + m)))):
            i = src.schema.get_field_index(name)
            src = src.set_column(i, src.schema.field(i), pa.array(vals, pa.int64()))
        p = os.path.join(root, rel(info, 7))
        os.chmod(p, 0o644)
        pq.write_table(src, p)
        fix_length(root, 7, m, m - dst_t.num_rows)
        # Later episodes' global indices move with it, so `index` stays
        # sequential and only the duplicate is new.
        for ep in range(8, N):
            def f(t, d=m - dst_t.num_rows):
                i = t.schema.get_field_index("index")
                vals = np.array(t.column("index").to_numpy()) + d
                return t.set_column(i, t.schema.field(i), pa.array(vals, pa.int64()))
            edit_episode(root, info, ep, f)
    elif kind == "no-video":
        os.remove(os.path.join(root, video_rel(info, 1)))
    elif kind == "bad-video":
        p = os.path.join(root, video_rel(info, 2))
        b = open(p, "rb").read()
        os.chmod(p, 0o644)
        open(p, "wb").write(b[: len(b) // 2])
    elif kind == "length":
        t = pq.read_table(os.path.join(root, rel(info, 4)))
        fix_length(root, 4, t.num_rows + 50, 50)
    elif kind == "backwards":
        def f(t):
            ts = np.array(t.column("timestamp").to_numpy(), np.float32)
            ts[20] = ts[18]
            i = t.schema.get_field_index("timestamp")
            return t.set_column(i, t.schema.field(i), pa.array(ts, pa.float32()))
        edit_episode(root, info, 8, f)
    elif kind == "spike":
        def f(t):
            a = matrix(t, "action")
            a[120, 2] += np.float32(3.0)
            return put(t, "action", a)
        edit_episode(root, info, 9, f)
    elif kind == "bad-tail":
        p = os.path.join(root, video_rel(info, 2))
        b = bytearray(open(p, "rb").read())
        at = int(len(b) * 0.85)
        b[at : at + 65536] = bytes(65536)
        os.chmod(p, 0o644)
        open(p, "wb").write(bytes(b))
    elif kind == "schema":
        def f(t):
            i = t.schema.get_field_index("timestamp")
            return t.set_column(i, pa.field("timestamp", pa.float64()), t.column("timestamp").cast(pa.float64()))
        edit_episode(root, info, 10, f)
    elif kind == "count":
        info = dict(info, total_frames=info["total_frames"] + 100)
        json.dump(info, open(os.path.join(root, "meta/info.json"), "w"), indent=4)


def fix_length(root, ep, length, delta):
    p = os.path.join(root, "meta/episodes.jsonl")
    lines = [json.loads(x) for x in open(p).read().splitlines()]
    for x in lines:
        if x["episode_index"] == ep:
            x["length"] = length
    open(p, "w").write("\n".join(json.dumps(x) for x in lines) + "\n")
    ip = os.path.join(root, "meta/info.json")
    info = json.load(open(ip))
    info["total_frames"] += delta
    json.dump(info, open(ip, "w"), indent=4)


def run_doctor(root):
    o = subprocess.run([sys.executable, "-m", "lerobot_doctor.cli", "check", root, "--json"], capture_output=True, text=True)
    d = json.loads(o.stdout)
    out = set()
    for c in d["checks"]:
        for m in c["messages"]:
            if m["severity"] in ("WARN", "FAIL"):
                out.add((c["name"], m["severity"], m["message"]))
    return out


def run_ours(pipeline, root, work):
    j = os.path.join(work, "v.json")
    subprocess.run([pipeline, "validate", root, "--type", "lerobot", "--decode-videos", "all", "--json", j], capture_output=True, text=True)
    r = json.load(open(j))
    return {(f["check"], f["severity"], shape(f)) for f in r["findings"]}, r


def shape(f):
    where = [f.get("dimension") or "", str(f.get("episode", "")), str(f.get("frame", ""))]
    return " ".join(where) + " " + f["message"] + " " + ",".join(map(str, f.get("episodes", [])))


# Which of our checks answer each doctor check (by its check name).
DOCTOR_TO_OURS = {
    "Action Quality": {"read", "frozen", "clipped", "jumps", "constant"},
    "Data Distribution": {"read", "constant", "clipped", "outliers"},
    "Per-Episode Summary": {"read", "temporal", "frozen", "jumps", "episodes"},
    "Temporal Consistency": {"read", "temporal"},
    "Video Integrity": {"videos"},
    "Metadata & Format Compliance": {"metadata", "read"},
    "Anomaly Detection": {"stuck", "duplicates", "shift"},
    "Episode Health": {"episodes", "read"},
    "Feature Statistics": {"constant", "clipped", "read"},
    "Consistency": {"metadata", "read"},
    "Training Readiness": {"episodes", "read", "metadata"},
}
# The check that must catch each damage.
EXPECT = {
    "nan": "read", "gap": "temporal", "frozen": "frozen", "stuck": "stuck", "clipped": "clipped",
    "duplicate": "duplicates", "no-video": "videos", "bad-video": "videos", "count": "metadata",
    "length": "read", "backwards": "read", "spike": "outliers", "bad-tail": "videos", "schema": "schema",
}


def short(m, n=110):
    m = " ".join(m.split())
    return m if len(m) <= n else m[: n - 3] + "..."


def main():
    g1, work, pipeline, out_md = sys.argv[1:5]
    clean = os.path.join(work, "clean")
    info = clean_copy(g1, clean)
    base_doc = run_doctor(clean)
    base_ours, _ = run_ours(pipeline, clean, work)
    rows, failures = [], []
    for kind in EXPECT:
        root = os.path.join(work, kind)
        shutil.copytree(clean, root)
        damage(kind, root, info)
        doc = run_doctor(root) - base_doc
        ours, _ = run_ours(pipeline, root, work)
        ours -= base_ours
        our_checks = {c for c, _, _ in ours}
        if EXPECT[kind] not in our_checks:
            failures.append(f"{kind}: validate has no new {EXPECT[kind]} finding: {sorted(ours)}")
        for name, sev, msg in sorted(doc):
            want = DOCTOR_TO_OURS.get(name, set())
            if not (want & our_checks):
                failures.append(f"{kind}: doctor {name} {sev} {msg!r} has no validate counterpart ({sorted(our_checks)})")
        rows.append((kind, sorted(doc), sorted(ours)))
    with open(out_md, "w") as f:
        f.write("# validate and lerobot-doctor on damaged copies\n\n")
        f.write("`tests/python/doctor_corruptions.py` (run by `tests/validate_cli.rs`): a clean 12-episode copy of "
                "the bundled G1 dataset, one damaged copy per row; findings new against the clean copy.\n\n")
        f.write("| damage | lerobot-doctor 0.2.0 (WARN/FAIL) | pipeline validate |\n|---|---|---|\n")
        for kind, doc, ours in rows:
            d = "<br>".join(f"{s} {n}: {m}" for n, s, m in doc) or "**nothing**"
            o = "<br>".join(f"{s} {c}: {short(m)}" for c, s, m in ours) or "**nothing**"
            f.write(f"| {kind} | {d.replace('|', '/')} | {o.replace('|', '/')} |\n")
        missed = [k for k, d, _ in rows if not d]
        f.write(f"\nlerobot-doctor reports nothing new for: {', '.join(missed) or 'none'}.\n")
    print(json.dumps({"damages": len(rows), "doctor_missed": [k for k, d, _ in rows if not d], "failures": failures}))
    if failures:
        sys.exit(1)


if __name__ == "__main__":
    main()
