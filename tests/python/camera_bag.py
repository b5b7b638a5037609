"""A recording with a camera topic, written and checked with rosbags.

    camera_bag.py write DIR         a ROS 2 bag (MCAP) DIR/cam_bag: JointState
                                    at 100 Hz for 4 s, CompressedImage at
                                    15 Hz from 0.2 s to 3.5 s
    camera_bag.py check DATASET BAG every chunk's `video` entry against the
                                    camera messages as rosbags reads them
    camera_bag.py export LEROBOT BAG the camera video of `pipeline export
                                    lerobot`, decoded by PyAV: one frame per
                                    exported frame, each the image of the
                                    message shown then (Pillow, to a mean
                                    absolute difference under 6 of 255)

The expected frame of a chunk is the latest camera message logged at or
before the chunk's first step (the first message for steps before any);
the step's absolute time is the first joint-state log time plus the chunk's
`timestamp`, since the recording is resampled from its first sample on the
log-time clock. Nothing here imports the pipeline's code.
"""
import io
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from PIL import Image
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

T0 = 1_700_000_000 * 10**9
JOINTS = "/arm/joint_states"
CAMERA = "/camera/image_raw/compressed"


def jpeg(k):
    """A 64x48 JPEG whose content moves with k (a real image, Pillow-made)."""
    y, x = np.mgrid[0:48, 0:64]
    rgb = np.stack([(x * 4 + k * 5) % 256, (y * 5 + k * 3) % 256, np.full_like(x, (k * 17) % 256)], -1)
    buf = io.BytesIO()
    Image.fromarray(rgb.astype(np.uint8)).save(buf, format="JPEG", quality=90)
    return np.frombuffer(buf.getvalue(), dtype=np.uint8)


def write(out: Path):
    ts = get_typestore(Stores.ROS2_HUMBLE)
    js_t, img_t = "sensor_msgs/msg/JointState", "sensor_msgs/msg/CompressedImage"
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]

    def hdr(t):
        return Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="")

    msgs = []
    for k in range(400):
        t = T0 + k * 10**7
        m = ts.types[js_t](header=hdr(t), name=[f"j{i}" for i in range(3)],
                           position=np.sin(np.arange(3) + k / 50), velocity=np.zeros(3),
                           effort=np.zeros(3))
        msgs.append((t, 0, ts.serialize_cdr(m, js_t)))
    for k in range(50):
        t = T0 + 2 * 10**8 + k * 10**9 // 15 + 3_000_000  # off the joint-state grid
        if t > T0 + 35 * 10**8:
            break
        m = ts.types[img_t](header=hdr(t), format="jpeg", data=jpeg(k))
        msgs.append((t, 1, ts.serialize_cdr(m, img_t)))
    msgs.sort(key=lambda m: m[0])
    with Writer(out / "cam_bag", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = [w.add_connection(JOINTS, js_t, typestore=ts),
                 w.add_connection(CAMERA, img_t, typestore=ts)]
        for t, c, raw in msgs:
            w.write(conns[c], t, raw)


def check(dataset: Path, bag: Path):
    with AnyReader([bag]) as r:
        first = next(t for c, t, _ in r.messages() if c.topic == JOINTS)
        cam = [t for c, t, _ in r.messages() if c.topic == CAMERA]
    cam = np.asarray(cam, dtype=np.int64)
    rows, before_any, used = 0, 0, set()
    manifest = json.loads((dataset / "manifest.json").read_text())
    for s in manifest["shards"]:
        t = pq.read_table(dataset / s["file"], columns=["timestamp", "video"]).to_pylist()
        for row in t:
            at = first + round(row["timestamp"] * 1e9)
            i = max(int(np.searchsorted(cam, at, side="right")) - 1, 0)
            want = {"camera": CAMERA, "path": f"{bag.name}#{CAMERA}", "frame_index": i,
                    "timestamp": cam[i] * 1e-9}
            (got,) = row["video"]
            assert got["camera"] == want["camera"] and got["path"] == want["path"], (got, want)
            assert got["frame_index"] == i, (row["timestamp"], got, want)
            assert abs(got["timestamp"] - want["timestamp"]) < 1e-6, (got, want)
            rows += 1
            before_any += at < cam[0]
            used.add(i)
    # 4 s at 50 Hz; the first 0.2 s precede every frame; all frames used.
    assert rows == 200 and before_any == 11 and len(used) == len(cam), (rows, before_any, len(used))
    print(f"{rows} chunks checked against {len(cam)} camera frames "
          f"({before_any} before the first frame)")


def export(lerobot: Path, bag: Path):
    import av

    with AnyReader([bag]) as r:
        first = next(t for c, t, _ in r.messages() if c.topic == JOINTS)
        cam = [(t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages() if c.topic == CAMERA]
    times = np.asarray([t for t, _ in cam], dtype=np.int64)
    info = json.loads((lerobot / "meta/info.json").read_text())
    key = "observation.images." + CAMERA
    assert info["features"][key]["dtype"] == "video", list(info["features"])
    data = pq.read_table(lerobot / "data/chunk-000/file-000.parquet", columns=["timestamp"]).to_pylist()
    video = lerobot / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)
    with av.open(str(video)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]
    assert len(frames) == len(data), (len(frames), len(data))
    worst = 0.0
    for row, got in zip(data, frames):
        at = first + round(row["timestamp"] * 1e9)
        i = max(int(np.searchsorted(times, at, side="right")) - 1, 0)
        want = np.asarray(Image.open(io.BytesIO(bytes(cam[i][1].data))).convert("RGB"))
        d = float(np.abs(got.astype(np.int16) - want.astype(np.int16)).mean())
        assert d < 6.0, (row["timestamp"], i, d)
        worst = max(worst, d)
    print(f"{len(frames)} exported frames decode to the rosbags images shown then "
          f"(worst mean |difference| {worst:.2f} of 255)")


if __name__ == "__main__":
    if sys.argv[1] == "write":
        write(Path(sys.argv[2]))
    elif sys.argv[1] == "export":
        export(Path(sys.argv[2]), Path(sys.argv[3]))
    else:
        check(Path(sys.argv[2]), Path(sys.argv[3]))
