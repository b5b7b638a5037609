"""Independent reference for ingested robot recordings, with rosbags + numpy.

Usage: bag_reference.py DATASET_DIR SOURCE_NAME RECORDING [RECORDING...]

Reads the recordings with the `rosbags` library (AnyReader: ROS 1 bags,
ROS 2 bags in MCAP or SQLite storage), takes the mapped fields exactly as
the source description in the dataset manifest says (topic, field or
fields, joint names or indices, interpolation, clock, rate, gap rule),
resamples them with numpy, normalizes with the dataset's stats.json, and
compares every chunk the pipeline wrote, and compares the action and state
statistics with numpy on the resampled values (quantiles within 1e-4 of the
q01..q99 range). Exits non-zero on the first mismatch. Nothing here imports
the pipeline's code.
"""
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore


def expand(entries, names):
    out = []
    for e in entries:
        if e == "skip":
            out.append(None)
            continue
        group, r = e.rsplit(".", 1)
        if "-" in r:
            a, b = map(int, r.split("-"))
            out += [names.index(f"{group}.{i}") for i in range(a, b + 1)]
        else:
            out.append(names.index(e))
    return out


def get(msg, path):
    for part in [p for p in path.split(".") if p]:
        msg = msg[int(part)] if part.isdigit() else getattr(msg, part)
    return msg


def take(m, msg):
    if m.get("fields"):
        return [float(get(msg, f)) for f in m["fields"]]
    arr = np.asarray(get(msg, m["field"]), dtype=np.float64).reshape(-1)
    if m.get("names"):
        have = list(get(msg, m.get("names_field") or "name"))
        return [float(arr[have.index(n)]) for n in m["names"]]
    if m.get("indices"):
        return [float(arr[i]) for i in m["indices"]]
    return [float(x) for x in arr]


def stamp(msg):
    s = msg.header.stamp
    return s.sec * 1_000_000_000 + s.nanosec


def slerp(a, b, u):
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:
        wa, wb = 1 - u, u
    else:
        th = np.arccos(min(d, 1.0))
        wa, wb = np.sin((1 - u) * th) / np.sin(th), np.sin(u * th) / np.sin(th)
    q = wa * a + wb * b
    return q / np.linalg.norm(q)


def sample(times, vals, interp, t):
    if interp == "linear":
        return np.stack([np.interp(t, times, vals[:, d]) for d in range(vals.shape[1])], axis=1)
    i = np.searchsorted(times, t, side="right") - 1
    if interp == "hold":
        return vals[i]
    out = np.empty((len(t), vals.shape[1]))
    for k, (tt, ii) in enumerate(zip(t, i)):
        if ii + 1 >= len(times) or times[ii] >= tt:
            out[k] = vals[ii]
            continue
        u = (tt - times[ii]) / (times[ii + 1] - times[ii])
        for q in range(0, vals.shape[1], 4):
            out[k, q:q + 4] = slerp(vals[ii, q:q + 4], vals[ii + 1, q:q + 4], u)
    return out


def read_streams(path, maps, clock, typestore):
    streams = [([], []) for _ in maps]
    with AnyReader([Path(path)], default_typestore=typestore) as r:
        topics = {m["topic"] for m in maps}
        conns = [c for c in r.connections if c.topic in topics]
        for c, log_time, raw in r.messages(connections=conns):
            msg = r.deserialize(raw, c.msgtype)
            t = (log_time if clock == "log_time" else stamp(msg)) * 1e-9
            for j, m in enumerate(maps):
                if m["topic"] == c.topic:
                    streams[j][0].append(t)
                    streams[j][1].append(take(m, msg))
    out = []
    for times, vals in streams:
        times = np.asarray(times)
        vals = np.asarray(vals, dtype=np.float64)
        order = np.argsort(times, kind="stable")
        times, vals = times[order], vals[order]
        keep = np.ones(len(times), dtype=bool)
        keep[:-1] = times[1:] != times[:-1]  # equal times: the later wins
        out.append((times[keep], vals[keep]))
    return out


def segments(streams, interps, fps, max_gap):
    t0 = max(s[0][0] for s in streams)
    t1 = min(s[0][-1] for s in streams)
    n = int(np.floor((t1 - t0) * fps + 1e-9)) + 1
    grid = t0 + np.arange(n) / fps
    cuts = []
    for times, _ in streams:
        dt = np.diff(times)
        cuts += [(times[i], times[i + 1]) for i in np.nonzero(dt > max_gap)[0]]
    seg_id = np.zeros(n, dtype=np.int64)
    inside = np.zeros(n, dtype=bool)
    for a, b in cuts:
        inside |= (grid > a) & (grid < b)
        seg_id += grid >= b
    out = []
    for sid in np.unique(seg_id[~inside]):
        sel = (~inside) & (seg_id == sid)
        # a run of kept steps can still be split by a gap inside it
        t = grid[sel]
        vals = [sample(times, v, ip, t) for (times, v), ip in zip(streams, interps)]
        out.append((t, vals))
    return out


def main():
    ds, source, recordings = sys.argv[1], sys.argv[2], sys.argv[3:]
    m = json.load(open(f"{ds}/manifest.json"))
    H, S = m["attrs"]["horizon"], m["attrs"]["slots"]
    names = m["attrs"]["slot_names"]
    src = next(x for x in m["attrs"]["sources"] if x["name"] == source)
    maps = src["action"] + src["state"]
    n_action = len(src["action"])
    interps = [x.get("interp", "linear") for x in maps]
    fps = src["fps"]
    split = src["resample"]["split"]
    stats = json.load(open(f"{ds}/stats.json"))["embodiments"][src["embodiment"]]
    typestore = get_typestore(Stores.ROS2_HUMBLE)

    def norm_table(field):
        q01, q99 = np.full(S, np.nan), np.full(S, np.nan)
        for s in stats.get(field, []):
            q01[s["index"]], q99[s["index"]] = s["q01"], s["q99"]
        return q01, q99

    aq01, aq99 = norm_table("action")
    tables = [pq.read_table(f"{ds}/{s['file']}") for s in m["shards"]]
    table = pa.concat_tables(tables)
    a_slots = expand([e for x in src["action"] for e in x["slots"]], names)
    s_slots = expand([e for x in src["state"] for e in x["slots"]], names)
    checked = 0
    all_a, all_s = [], []
    for ordinal, rec in enumerate(recordings):
        streams = read_streams(rec, maps, src["clock"], typestore)
        segs = [s for s in segments(streams, interps, fps, split["max_gap_s"]) if len(s[0]) >= split["min_frames"]]
        for k, (t, vals) in enumerate(segs):
            ep = ordinal * 1000 + k
            a = np.concatenate(vals[:n_action], axis=1)
            all_a.append(a)
            if len(vals) > n_action:
                all_s.append(np.concatenate(vals[n_action:], axis=1))
            T = len(t)
            rows = table.filter(pa.compute.equal(table.column("episode_index"), ep)).sort_by("start_frame")
            assert rows.num_rows == T, f"{rec}: episode {ep}: {rows.num_rows} chunks, reference {T} steps"
            acts = np.array(rows.column("actions").to_pylist(), dtype=np.float32).reshape(-1, H, S)
            norm = np.zeros((T, S))
            for d, slot in enumerate(a_slots):
                if slot is None:
                    continue
                rng = aq99[slot] - aq01[slot]
                norm[:, slot] = 0.0 if rng <= 0 else (a[:, d] - aq01[slot]) / rng * 2 - 1
            starts = np.array(rows.column("start_frame").to_pylist())
            idx = np.minimum(starts[:, None] + np.arange(H)[None, :], T - 1)
            err = np.abs(acts - norm[idx]).max()
            assert err < 2e-5, f"{rec}: episode {ep}: max |chunk - reference| = {err}"
            checked += T
        n_eps = len(set(e for e in table.column("episode_index").to_pylist() if e // 1000 == ordinal))
        assert n_eps == len(segs), f"{rec}: {n_eps} episodes written, reference {len(segs)}"
    assert checked == table.num_rows, f"{checked} chunks checked of {table.num_rows}"
    worst = check_stats(stats.get("action", []), all_a, a_slots, names)
    if all_s:
        worst = max(worst, check_stats(stats.get("state", []), all_s, s_slots, names))
    print(f"ok: {checked} chunks from {len(recordings)} recordings equal the rosbags + numpy reference; "
          f"statistics match numpy, worst quantile |error| / (q99 - q01) = {worst:.3g}")


def check_stats(listed, parts, slots, names):
    """numpy statistics of the resampled values (as the float32 the chunks hold)."""
    v = np.concatenate(parts).astype(np.float32).astype(np.float64)
    worst = 0.0
    for d, slot in enumerate(slots):
        if slot is None:
            continue
        s = next(x for x in listed if x["index"] == slot)
        col = v[:, d]
        assert s["count"] == len(col), (names[slot], s["count"], len(col))
        q01, q99 = np.quantile(col, [0.01, 0.99])
        for exact, key in [(q01, "q01"), (q99, "q99")]:
            err = abs(s[key] - exact)
            assert err <= 1e-4 * (q99 - q01), (names[slot], key, s[key], exact, q99 - q01)
            worst = max(worst, err / (q99 - q01) if q99 > q01 else 0.0)
    return worst


if __name__ == "__main__":
    main()
