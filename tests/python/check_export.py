"""Checks a `pipeline export lerobot` dataset with pyarrow, numpy and h5py
only (no project code), against the files it was made from:

    check_export.py EXPORT CHUNKS SOURCE KIND

EXPORT: the exported LeRobot dataset of one source; CHUNKS: the
action_chunks dataset it was exported from; SOURCE: the source's name in
the chunk dataset; KIND: how to read the source's raw frames:

* `lerobot:ROOT`: every parquet file under ROOT/data (v2.x or v3.0), rows
  of `action`, `observation.state`, `timestamp` by episode_index/frame_index;
* `aloha:ROOT`: ROOT/episode_N.hdf5, action = /action with /base_action
  appended, state = /observations/qpos;
* `arx:ROOT:K`: ROOT/episode_N.hdf5, state = /observations/qpos,
  action_t = qpos_{min(t+K, T-1)} (actions from future states);
* `bag:RECORDING`: the one recording of a bag source, resampled by
  bag_reference.py (rosbags + numpy); compared to 1e-5, not exactly, as
  the reference interpolates in float64.

Checks, each failing with an assertion:

1. frames: the export holds exactly the (source, episode) pairs of the chunk
   shards, renumbered 0.. in source order, with frame_index 0..n-1, global
   index 0..N-1, and action / observation.state equal (float32, exactly)
   to the raw frames; timestamps equal the source's (LeRobot sources) or
   frame_index / fps;
2. stats: meta/stats.json and every episode's stats/* columns equal numpy
   over the exported frames: min/max exactly, mean/std to 1e-9 relative,
   count exactly, q01/q10/q50/q90/q99 = numpy.quantile (method "linear",
   numpy's default) of the float64 values to 1e-9 relative;
3. windows: for every chunk row of the source, the window LeRobot's
   `delta_timestamps = [0, 1/fps, .., (H-1)/fps]` gives (indices clamped
   to the episode, `_is_pad` where clamped), normalized per FORMAT.md with
   q01/q99 from meta/stats.json (and those equal to the chunk dataset's
   stats.json), equals the row's `actions` to float32 tolerance, with
   `action_valid` = not `_is_pad` and unmapped slots 0.

Prints one JSON line with what was compared and the largest differences.
"""
import glob
import json
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

QS = [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)]


def read_export(root):
    files = sorted(glob.glob(f"{root}/data/chunk-*/file-*.parquet"))
    t = pa.concat_tables([pq.read_table(f) for f in files])
    info = json.load(open(f"{root}/meta/info.json"))
    stats = json.load(open(f"{root}/meta/stats.json"))
    eps = pa.concat_tables(
        [pq.read_table(f) for f in sorted(glob.glob(f"{root}/meta/episodes/chunk-*/file-*.parquet"))]
    )
    return t, info, stats, eps


def chunk_rows(chunks, source):
    m = json.load(open(f"{chunks}/manifest.json"))
    t = pa.concat_tables([pq.read_table(f"{chunks}/{s['file']}") for s in m["shards"]])
    t = t.filter(pc.equal(t["dataset"], source))
    return m, t


def raw_lerobot(root, wanted):
    rows = {}
    for f in sorted(glob.glob(f"{root}/data/**/*.parquet", recursive=True)):
        d = pq.read_table(f).to_pydict()
        for i, e in enumerate(d["episode_index"]):
            if e in wanted:
                rows.setdefault(e, []).append(
                    (d["frame_index"][i], d["action"][i], d["observation.state"][i], d["timestamp"][i])
                )
    out = {}
    for e, r in rows.items():
        r.sort(key=lambda x: x[0])
        out[e] = dict(
            action=np.array([x[1] for x in r], np.float32),
            state=np.array([x[2] for x in r], np.float32),
            timestamp=np.array([x[3] for x in r], np.float32),
        )
    return out


def raw_hdf5(root, wanted, future=None):
    import h5py

    out = {}
    for e in wanted:
        with h5py.File(f"{root}/episode_{e}.hdf5", "r") as h:
            qpos = np.asarray(h["/observations/qpos"], np.float32)
            if future is None:
                act = np.asarray(h["/action"], np.float64)
                base = np.asarray(h["/base_action"], np.float64)
                action = np.concatenate([act, base], axis=1).astype(np.float32)
            else:
                idx = np.minimum(np.arange(len(qpos)) + future, len(qpos) - 1)
                action = qpos[idx]
        out[e] = dict(action=action, state=qpos, timestamp=None)
    return out


def raw_bag(manifest, source, recording):
    """The resampled frames of a recording, by bag_reference.py (rosbags +
    numpy, the same reference tests/ingest_bags.rs checks the chunks with),
    keyed by episode index (recording ordinal 0: segment k is episode k)."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import bag_reference as br
    from rosbags.typesys import Stores, get_typestore

    src = next(x for x in manifest["attrs"]["sources"] if x["name"] == source)
    maps = src["action"] + src["state"]
    n_action = len(src["action"])
    interps = [x.get("interp", "linear") for x in maps]
    split = src["resample"]["split"]
    streams = br.read_streams(recording, maps, src["clock"], get_typestore(Stores.ROS2_HUMBLE))
    segs = [x for x in br.segments(streams, interps, src["fps"], split["max_gap_s"])
            if len(x[0]) >= split["min_frames"]]
    out = {}
    for k, (t, vals) in enumerate(segs):
        out[k] = dict(
            action=np.concatenate(vals[:n_action], axis=1),
            state=np.concatenate(vals[n_action:], axis=1),
            timestamp=(t - t[0]).astype(np.float32),
            tolerance=1e-5,
        )
    return out


def same(a, b, tol):
    if tol is None:
        return np.array_equal(a, b)
    return a.shape == b.shape and np.allclose(a, b, rtol=tol, atol=tol)


def vectors(t, name):
    return np.array(t[name].to_pylist(), np.float32)


def check_frames(t, info, raw, wanted):
    ep = np.array(t["episode_index"].to_pylist())
    fi = np.array(t["frame_index"].to_pylist())
    ts = np.array(t["timestamp"].to_pylist(), np.float32)
    assert np.array_equal(np.array(t["index"].to_pylist()), np.arange(len(ep))), "index"
    assert sorted(set(ep.tolist())) == list(range(len(wanted))), ("episodes", set(ep.tolist()))
    action, state = vectors(t, "action"), vectors(t, "observation.state")
    fps = info["fps"]
    for k, src_ep in enumerate(sorted(wanted)):
        sel = ep == k
        r = raw[src_ep]
        n = len(r["action"])
        assert sel.sum() == n, (src_ep, int(sel.sum()), n)
        assert np.array_equal(fi[sel], np.arange(n)), ("frame_index", src_ep)
        tol = r.get("tolerance")
        assert same(action[sel], r["action"], tol), ("action", src_ep)
        assert same(state[sel], r["state"], tol), ("state", src_ep)
        want_ts = r["timestamp"] if r["timestamp"] is not None else (np.arange(n) / fps).astype(np.float32)
        assert same(ts[sel], want_ts, tol), ("timestamp", src_ep)
    assert info["total_frames"] == len(ep) and info["total_episodes"] == len(wanted)
    return dict(frames=len(ep), episodes=len(wanted))


def feature_arrays(t):
    out = {}
    for name in t.column_names:
        v = np.array(t[name].to_pylist())
        out[name] = v.astype(np.float64).reshape(len(v), -1)
    return out


def close(a, b, rel):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.abs(a - b) <= rel * np.maximum(1.0, np.abs(b))


def compare_stats(stored, values, where):
    worst = 0.0
    assert stored["count"] == [len(values)], (where, "count")
    assert np.array_equal(np.array(stored["min"], np.float64), values.min(0)), (where, "min")
    assert np.array_equal(np.array(stored["max"], np.float64), values.max(0)), (where, "max")
    checks = [("mean", values.mean(0)), ("std", values.std(0))]
    checks += [(k, np.quantile(values, q, axis=0)) for k, q in QS]
    for k, want in checks:
        got = np.array(stored[k], np.float64)
        assert close(got, want, 1e-9).all(), (where, k, got, want)
        worst = max(worst, float(np.abs(got - want).max()))
    return worst


def check_stats(t, stats, eps):
    arrays = feature_arrays(t)
    assert set(stats) == set(arrays), (sorted(stats), sorted(arrays))
    worst = max(compare_stats(stats[f], v, f) for f, v in arrays.items())
    ep = arrays["episode_index"][:, 0]
    e = eps.to_pydict()
    for row, k in enumerate(e["episode_index"]):
        sel = ep == k
        assert e["dataset_from_index"][row] == np.argmax(sel) and e["length"][row] == sel.sum()
        for f, v in arrays.items():
            st = {s: e[f"stats/{f}/{s}"][row] for s in ["min", "max", "mean", "std", "count"] + [q for q, _ in QS]}
            worst = max(worst, compare_stats(st, v[sel], f"episode {k} {f}"))
    return worst


def expand(spec):
    if spec == "skip":
        return [None]
    g, r = spec.rsplit(".", 1)
    if "-" in r:
        a, b = map(int, r.split("-"))
        return [f"{g}.{i}" for i in range(a, b + 1)]
    return [spec]


def check_windows(t, info, stats, manifest, chunks, source, chunk_stats):
    src = next(s for s in manifest["attrs"]["sources"] if s["name"] == source)
    names = manifest["attrs"]["slot_names"]
    slots = [names.index(n) if n else None for s in src["action_slots"] for n in expand(s)]
    h, S = manifest["attrs"]["horizon"], manifest["attrs"]["slots"]
    q01 = np.array(stats["action"]["q01"])
    q99 = np.array(stats["action"]["q99"])
    ingest = {s["index"]: s for s in chunk_stats["embodiments"][src["embodiment"]]["action"]}
    for d, slot in enumerate(slots):
        if slot is not None:
            assert close(q01[d], ingest[slot]["q01"], 1e-9) and close(q99[d], ingest[slot]["q99"], 1e-9), (
                "export q01/q99 differ from the chunk dataset's stats.json", d
            )
    action = vectors(t, "action").astype(np.float64)
    ep = np.array(t["episode_index"].to_pylist())
    starts = {k: int(np.argmax(ep == k)) for k in set(ep.tolist())}
    lengths = {k: int((ep == k).sum()) for k in starts}
    order = {src_ep: k for k, src_ep in enumerate(sorted(set(chunks["episode_index"].to_pylist())))}
    fps = info["fps"]
    deltas = np.arange(h) / fps
    d = chunks.to_pydict()
    worst = 0.0
    for row in range(chunks.num_rows):
        k = order[d["episode_index"][row]]
        s0 = d["start_frame"][row]
        # LeRobot: query timestamps t0 + delta, frames clamped to the episode.
        want_idx = s0 + np.round(deltas * fps).astype(int)
        idx = np.clip(want_idx, 0, lengths[k] - 1)
        is_pad = want_idx > lengths[k] - 1
        x = action[starts[k] + idx]
        span = q99 - q01
        y = np.where(span > 0, (x - q01) / np.where(span > 0, span, 1) * 2 - 1, 0.0)
        full = np.zeros((h, S))
        for dim, slot in enumerate(slots):
            if slot is not None:
                full[:, slot] = y[:, dim]
        got = np.array(d["actions"][row], np.float64).reshape(h, S)
        diff = float(np.abs(got - full).max())
        assert diff <= 1e-5 * max(1.0, float(np.abs(full).max())), (row, diff)
        worst = max(worst, diff)
        assert list(~is_pad) == d["action_valid"][row], (row, "action_valid")
    return dict(windows=chunks.num_rows, horizon=h, max_abs_diff_normalized=worst)


def main():
    export, chunks_dir, source, kind = sys.argv[1:5]
    t, info, stats, eps = read_export(export)
    manifest, chunks = chunk_rows(chunks_dir, source)
    wanted = sorted(set(chunks["episode_index"].to_pylist()))
    how, root, *rest = kind.split(":")
    raw = {
        "lerobot": lambda: raw_lerobot(root, set(wanted)),
        "aloha": lambda: raw_hdf5(root, wanted),
        "arx": lambda: raw_hdf5(root, wanted, future=int(rest[0])),
        "bag": lambda: raw_bag(manifest, source, root),
    }[how]()
    out = check_frames(t, info, raw, wanted)
    out["stats_max_abs_diff"] = check_stats(t, stats, eps)
    chunk_stats = json.load(open(os.path.join(chunks_dir, "stats.json")))
    out.update(check_windows(t, info, stats, manifest, chunks, source, chunk_stats))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
