"""Independent check of `pipeline make-eriq` output against its chunk dataset.

Usage: check_eriq_gen.py CHUNKS OUT [CAMERA [DATASET=ROOT ...]]

Reads the chunks with pyarrow, rebuilds each episode's sub-task segments
(runs of one non-empty `subtask`), and checks every held-out ERIQ question
by what it claims to ask: its frames are the chunks' video references of
the camera, the correct option is the annotation the frames show (action
understanding: the segment's or task's text; planning: the next segment's;
progress: the quarter of the episode; success: Yes exactly at a segment's
last chunk), options are distinct real annotations. Training records
(vqa shards) and held-out episodes are disjoint, the held-out set follows
the split rule xxh3_64("dataset/episode") >> 11 / 2^53 < fraction (else
the lowest one), and the
correct letters are balanced per sub-task and option count. Trajectory
questions (datasets given as DATASET=ROOT, AgiBot World roots): the correct
option is OpenCV's projectPoints of the HDF5 file's own state/end/position
at the frames the record names, with the episode's camera parameter files
(the projection AgiBot World's tools use: rvec = Rodrigues(R^T),
tvec = -R^T t). Prints the counts as JSON. Nothing here imports the
pipeline's code.
"""
import collections
import json
import sys
from pathlib import Path

import pyarrow.parquet as pq
import xxhash

IMAGE_SIZE = (640, 480)  # make-eriq's default --image-size

LETTERS = "ABCD"


def episodes(chunks: Path):
    m = json.loads((chunks / "manifest.json").read_text())
    eps = collections.defaultdict(list)
    for s in m["shards"]:
        cols = ["dataset", "episode_index", "start_frame", "instruction", "subtask", "video"]
        for r in pq.read_table(chunks / s["file"], columns=cols).to_pylist():
            eps[(r["dataset"], r["episode_index"])].append(r)
    for rows in eps.values():
        rows.sort(key=lambda r: r["start_frame"])
    return eps


def segments(rows):
    segs = []
    for i, r in enumerate(rows):
        t = r["subtask"]
        if not t:
            continue
        if segs and segs[-1][0] == t and segs[-1][2] == i:
            segs[-1][2] = i + 1
        else:
            segs.append([t, i, i + 1])
    return segs


def parse(prompt):
    lines = prompt.split("\n")
    opts = [l[3:] for l in lines if len(l) > 3 and l[0] in LETTERS and l[1:3] == ". "]
    return len([l for l in lines if l == "<image>"]), opts


def frame_ref(row, camera):
    v = [x for x in row["video"] if camera is None or x["camera"] == camera][0]
    return f"{v['path']}#frame={v['frame_index']}"


def parse_path(option):
    pts = option.strip("[]()").split("), (")
    return [tuple(int(c) for c in p.split(", ")) for p in pts]


def camera_files(root, video):
    _, task, ep, _, file = video.split("/")
    cam = file[: -len(".mp4")].removesuffix("_color")
    for d in [root / f"parameters/{task}/{ep}/parameters/camera", root / f"parameters/{task}/{ep}/camera"]:
        if (d / f"{cam}_intrinsic_params.json").exists():
            return (d / f"{cam}_intrinsic_params.json", d / f"{cam}_extrinsic_params_aligned.json",
                    root / f"proprio_stats/{task}/{ep}/proprio_stats.h5")
    raise AssertionError(f"no parameters for {video}")


def check_trajectory(q, rows, at, opts, roots, horizon):
    import cv2
    import h5py
    import numpy as np
    tr = q["source"]["trajectory"]
    f0 = rows[at[0]]["start_frame"]
    assert len(at) == 1 and tr["frames"] == [f0 + j * (horizon // 4) for j in range(5)], q["id"]
    video = next(v["path"] for v in rows[at[0]]["video"] if v["camera"] == tr["camera"])
    kf, ef, h5 = camera_files(Path(roots[q["source"]["dataset"]]), video)
    k = json.loads(kf.read_text())["intrinsic"]
    K = np.array([[k["fx"], 0, k.get("ppx", k.get("cx"))], [0, k["fy"], k.get("ppy", k.get("cy"))], [0, 0, 1]])
    dist = np.array([k.get(n, 0.0) for n in ["k1", "k2", "p1", "p2", "k3"]])
    e = json.loads(ef.read_text())
    e = e[f0] if isinstance(e, list) else e
    e = e.get("extrinsic", e)
    R, t = np.array(e["rotation_matrix"]), np.array(e["translation_vector"])
    with h5py.File(h5, "r") as f:
        pos = f["state/end/position"][:][tr["frames"], ["left", "right"].index(tr["arm"])]
    rvec, _ = cv2.Rodrigues(R.T)
    want, _ = cv2.projectPoints(pos.reshape(-1, 1, 3).astype(np.float64), rvec, -R.T @ t, K, dist)
    want = want.reshape(-1, 2)
    paths = [np.array(parse_path(o), float) for o in opts]
    gt = paths[LETTERS.index(q["gt_answer"])]
    assert np.abs(gt - want).max() <= 1.0, (q["id"], gt.tolist(), want.tolist())
    assert np.hypot(*(gt - gt[0]).T).max() >= 14, q["id"]
    w, h = IMAGE_SIZE
    for i, p in enumerate(paths):
        assert p.shape == (5, 2) and np.abs(p[0] - gt[0]).max() <= 1, (q["id"], i)
        assert ((p >= 0) & (p < [w, h])).all(), (q["id"], i)
        for o in paths[:i]:
            assert np.hypot(*(p - o).T).mean() >= 9, (q["id"], i)


def check_question(q, rows, texts, camera, roots, horizon):
    sub = q["id"].split(":")[0]
    at = [next(i for i, r in enumerate(rows) if r["start_frame"] == f) for f in q["source"]["start_frames"]]
    cams = q["source"].get("cameras", [camera] * len(at))
    assert q["image"] == [frame_ref(rows[i], c) for i, c in zip(at, cams)], q["id"]
    n_img, opts = parse(q["conversations"][0]["value"])
    assert n_img == len(q["image"]), q["id"]
    assert q["conversations"][1]["value"] == q["gt_answer"], q["id"]
    segs = segments(rows)
    seg_of = lambda i: next((s for s in segs if s[1] <= i < s[2]), None)
    if sub in ("QA_ACTION_UNDERSTANDING", "QA_SUBTASK_PLANNING"):
        assert len(opts) >= 2 and len({o.lower() for o in opts}) == len(opts), q["id"]
        assert all(o in texts for o in opts), (q["id"], opts)
        gt = opts[LETTERS.index(q["gt_answer"])]
        if segs:
            s = seg_of(at[0])
            assert all(seg_of(i) is s for i in at), q["id"]
            if sub == "QA_ACTION_UNDERSTANDING":
                assert gt == s[0], (q["id"], gt, s[0])
            else:
                nxt = segs[segs.index(s) + 1]
                assert gt == nxt[0], (q["id"], gt, nxt[0])
        else:
            assert sub == "QA_ACTION_UNDERSTANDING" and gt == rows[0]["instruction"], q["id"]
    elif sub == "QA_TASK_PROGRESS":
        assert opts == ["0-25%", "25-50%", "50-75%", "75-100%"] and len(at) == 1, q["id"]
        frames = rows[-1]["start_frame"] + 1
        assert LETTERS.index(q["gt_answer"]) == min(rows[at[0]]["start_frame"] * 4 // frames, 3), q["id"]
    elif sub == "QA_SUCCESS_DETECTION":
        assert opts == [] and q["gt_answer"] in ("Yes", "No"), q["id"]
        span = seg_of(at[0]) if segs else [rows[0]["instruction"], 0, len(rows)]
        assert span[0] in q["conversations"][0]["value"], q["id"]
        assert at[0] == span[1] and all(span[1] <= i < span[2] for i in at), q["id"]
        if q["gt_answer"] == "Yes":
            assert at[-1] == span[2] - 1, q["id"]
        else:
            assert at[-1] <= span[1] + (span[2] - span[1]) // 2 - 1, q["id"]
    elif sub == "QA_DUALVIEW_MATCHING":
        # A main-camera frame, then other-camera frames at distinct moments:
        # the correct one is the same moment.
        assert camera is None or cams[0] == camera, q["id"]
        assert len(set(cams[1:])) == 1 and cams[1] != cams[0], q["id"]
        assert len(set(at[1:])) == len(at) - 1 and 2 <= len(opts) == len(at) - 1, q["id"]
        assert opts == [f"the {n} image" for n in ["2nd", "3rd", "4th", "5th"][: len(opts)]], q["id"]
        assert at[1 + LETTERS.index(q["gt_answer"])] == at[0], q["id"]
        assert all(abs(a - at[0]) >= len(rows) // 8 for a in at[1:] if a != at[0]), q["id"]
    elif sub == "QA_TRAJ_UNDERSTANDING":
        assert 2 <= len(opts) <= 4 and len(set(opts)) == len(opts), q["id"]
        check_trajectory(q, rows, at, opts, roots, horizon)
    else:
        raise AssertionError(f"unknown sub-task {sub}")
    return sub, len(opts)


def main():
    chunks, out = Path(sys.argv[1]), Path(sys.argv[2])
    camera = sys.argv[3] if len(sys.argv) > 3 else None
    roots = dict(a.split("=", 1) for a in sys.argv[4:])
    horizon = json.loads((chunks / "manifest.json").read_text())["attrs"]["horizon"]
    eps = episodes(chunks)
    texts = {r["subtask"] for rows in eps.values() for r in rows if r["subtask"]}
    texts |= {rows[0]["instruction"] for rows in eps.values()}
    report = json.loads((out / "report.json").read_text())
    fraction = report["eval_fraction"]
    point = lambda k: (xxhash.xxh3_64_intdigest(k.encode()) >> 11) / 2**53
    keys = sorted(f"{d}/{e}" for d, e in eps)
    held = {k for k in keys if point(k) < fraction}
    if not held and len(keys) >= 2:  # at least one episode held out
        held = {min(keys, key=point)}
    if held == set(keys) and len(keys) >= 2:  # and at least one kept for training
        held.remove(max(keys, key=point))
    assert held and set(report["eval_episodes"]) == held, (report["eval_episodes"], sorted(held))
    letters = collections.Counter()
    counts = collections.Counter()
    for y in (out / "eriq/subtasks.yaml").read_text().split("json_path: ")[1:]:
        for q in json.loads((out / "eriq" / y.split("\n")[0]).read_text()):
            d, e = q["source"]["dataset"], q["source"]["episode_index"]
            assert f"{d}/{e}" in held, q["id"]
            sub, n = check_question(q, eps[(d, e)], texts, camera, roots, horizon)
            letters[(sub, n, q["gt_answer"])] += 1
            counts[sub] += 1
    m = json.loads((out / "train/manifest.json").read_text())
    train = 0
    for s in m["shards"]:
        for r in pq.read_table(out / "train" / s["file"], columns=["id", "file", "conversation"]).to_pylist():
            ds, ep = r["file"].rsplit("/episode_", 1)
            assert f"{ds}/{ep}" not in held, r["file"]
            (user, answer) = [t["text"] for t in r["conversation"]]
            n = len(parse(user)[1])
            assert answer in (LETTERS[:n] if n else ("Yes", "No")), (r["id"], answer)
            letters[(r["id"].split(":")[0], n, answer)] += 1
            train += 1
    assert train == report["train_records"], (train, report["train_records"])
    # Balance over every record: per sub-task and option count the correct
    # letters within one of each other; Yes and No equal.
    answers = collections.defaultdict(dict)
    for (sub, n, a), c in letters.items():
        answers[f"{sub}/{n}"][a] = c
    for key, ans in answers.items():
        sub, n = key.rsplit("/", 1)
        if n == "0":
            assert ans.get("Yes") == ans.get("No"), (key, ans)
        else:
            got = [ans.get(l, 0) for l in LETTERS[: int(n)]]
            assert max(got) - min(got) <= 1, (key, ans)
    by = answers
    print(json.dumps({"eval": counts, "train": train, "answers": by}, sort_keys=True))


if __name__ == "__main__":
    main()
