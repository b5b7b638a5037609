"""Peak memory of recording ingest against recording size (run by
bench/recording_rss.sh).

For each size, one recording written by rosbags' own writers (a ROS 2 bag
with MCAP storage; `GB:mcap-zstd` the same with zstd-compressed chunks,
`GB:sqlite3` a ROS 2 bag with SQLite storage, `GB:ros1` a ROS 1 bag; a
`+cam` suffix, as in `1:mcap+cam`, also maps the camera topic as frame
references, which the rosbags reference does not make, so it is skipped):
sensor_msgs/JointState at 500 Hz (7 arm joints) and a 30 Hz
sensor_msgs/CompressedImage camera topic whose payloads make up the size
(200 KiB frames, the size of a 720p JPEG). `pipeline ingest` maps the
joint positions onto the unified slots at 50 Hz and writes 30-step chunk
shards; its peak RSS comes from os.wait4 on the child (rss_bench.measured: its own
getrusage; the page cache is not part of it). Every binary given on the command line
runs on the same bag, side by side, then the bag is deleted.

Usage: recording_rss.py WORK_DIR SIZES_GB BIN [BIN ...]
  SIZES_GB  comma-separated, e.g. 1,4,10 or 1:ros1,1:sqlite3
  BIN       a pipeline binary, or NAME=PATH to label it, or `workers=1,2` (the
            last binary again with each --workers), or `rosbags`: the
            rosbags + numpy + pyarrow reference (bench/rosbags_reference.py)
            on the same recording, end to end into one chunk shard
Prints a table and writes WORK_DIR/recording_rss.json.
"""
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rss_bench import measured  # noqa: E402  (peak RSS from wait4 on the child)

T0_NS = 1_700_000_000 * 1_000_000_000
JOINT_HZ, CAMERA_HZ = 500, 30
FRAME_BYTES = 200 * 1024
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
FPS, H = 50.0, 30


def open_writer(path: Path, container: str):
    """(writer, typestore, serialize, recording path) for a container."""
    if container == "ros1":
        ts = get_typestore(Stores.ROS1_NOETIC)
        bag = path.with_suffix(".bag")
        return Writer1(bag), ts, ts.serialize_ros1, bag
    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = {"mcap": StoragePlugin.MCAP, "mcap-zstd": StoragePlugin.MCAP,
              "sqlite3": StoragePlugin.SQLITE3}[container]
    version = 8 if container == "sqlite3" else 9
    writer = Writer(path, version=version, storage_plugin=plugin)
    if container == "mcap-zstd":
        # zstd-compressed MCAP chunks, as rosbag2's default MCAP profile writes.
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    return writer, ts, ts.serialize_cdr, path


def write_bag(path: Path, size_bytes: int, container: str):
    """A recording of about size_bytes: (its path, joint-state message count)."""
    writer, ts, serialize, bag = open_writer(path, container)
    js_t, img_t = "sensor_msgs/msg/JointState", "sensor_msgs/msg/CompressedImage"
    JointState, Image = ts.types[js_t], ts.types[img_t]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]

    def header(t_ns, frame, seq):
        stamp = Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9)
        if container == "ros1":
            return Header(seq=seq, stamp=stamp, frame_id=frame)
        return Header(stamp=stamp, frame_id=frame)

    per_second = CAMERA_HZ * (FRAME_BYTES + 100) + JOINT_HZ * 260
    n_joint = int(size_bytes / per_second * JOINT_HZ)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, FRAME_BYTES, dtype=np.uint8) for _ in range(8)]
    w = 2 * np.pi * np.array([0.20, 0.25, 0.15, 0.30, 0.35, 0.22, 0.40])
    with writer:
        js = writer.add_connection("/franka/joint_states", js_t, typestore=ts)
        cam = writer.add_connection("/camera/color/image_raw/compressed", img_t, typestore=ts)
        k_cam = 0
        for k in range(n_joint):
            t_ns = T0_NS + k * 1_000_000_000 // JOINT_HZ
            # Camera frames due before this joint sample, in log-time order.
            while T0_NS + k_cam * 1_000_000_000 // CAMERA_HZ <= t_ns:
                c_ns = T0_NS + k_cam * 1_000_000_000 // CAMERA_HZ
                msg = Image(header=header(c_ns, "camera", k_cam), format="jpeg",
                            data=frames[k_cam % len(frames)])
                writer.write(cam, c_ns, serialize(msg, img_t))
                k_cam += 1
            t = k / JOINT_HZ
            msg = JointState(header=header(t_ns, "", k), name=JOINTS, position=0.3 * np.sin(w * t),
                             velocity=0.3 * w * np.cos(w * t), effort=np.zeros(7))
            writer.write(js, t_ns, serialize(msg, js_t))
    return bag, n_joint


def config(bag: Path, tmp: Path, camera: bool = False) -> Path:
    cfg = tmp / "recording.toml"
    names = json.dumps(JOINTS)
    cfg.write_text(f"""
[[sources]]
name = "rec"
type = "bag"
path = "{bag}"
embodiment = "franka_panda"
fps = {FPS}
instruction = "benchmark"
[sources.bag]
{'cameras = ["/camera/color/image_raw/compressed"]' if camera else ''}
[[sources.bag.action]]
topic = "/franka/joint_states"
field = "position"
names = {names}
slots = ["right_arm.0-6"]
[chunk]
horizon = {H}
""")
    return cfg


def main():
    work, sizes, bins = Path(sys.argv[1]).resolve(), sys.argv[2], sys.argv[3:]
    work.mkdir(parents=True, exist_ok=True)
    labelled = [b.split("=", 1) if "=" in b else (Path(b).name, b) for b in bins]
    # `workers=N,M`: the last binary (this build) again with --workers N, M.
    workers = [w for name, w in labelled if name == "workers"]
    labelled = [(n, p, []) for n, p in labelled if n != "workers"]
    base_name, base_path, _ = labelled[-1]
    for w in ",".join(workers).split(",") if workers else []:
        labelled.append((f"{base_name} -w {w}", base_path, ["--workers", w]))
    rows = []
    for spec in sizes.split(","):
        gb, container = (spec.split(":") + ["mcap"])[:2]
        container, camera = container.removesuffix("+cam"), container.endswith("+cam")
        t = time.time()
        bag, n_joint = write_bag(work / f"rec_{gb}gb_{container}", int(float(gb) * 2**30), container)
        files = [bag] if bag.is_file() else list(bag.iterdir())
        size = sum(f.stat().st_size for f in files)
        print(f"{size / 2**30:.2f} GiB {container} recording ({n_joint} joint states) written in "
              f"{time.time() - t:.0f} s", flush=True)
        cfg = config(bag, work, camera)
        container += "+cam" if camera else ""
        for name, path, extra in labelled:
            out = work / "out"
            shutil.rmtree(out, ignore_errors=True)
            if path == "rosbags" and camera:
                continue  # the reference has no frame references to make
            if path == "rosbags":
                rss, secs = measured([sys.executable, str(Path(__file__).parent / "rosbags_reference.py"),
                                      str(bag), str(out)])
                chunks = pq.read_metadata(out / "reference.parquet").num_rows
            else:
                rss, secs = measured([path, "ingest", "--config", str(cfg), "--out", str(out),
                                      "--no-progress", *extra])
                chunks = json.loads((out / "manifest.json").read_text())["total_rows"]
            rows.append({"binary": name, "container": container, "bag_gib": round(size / 2**30, 3),
                         "joint_states": n_joint, "peak_rss_mib": round(rss, 1),
                         "seconds": round(secs, 2), "chunks": chunks})
            print(f"  {name:<12} peak RSS {rss:8.1f} MiB  {secs:7.1f} s  chunks {chunks}", flush=True)
        if bag.is_file():
            bag.unlink()
        else:
            shutil.rmtree(bag)
        shutil.rmtree(work / "out", ignore_errors=True)
    print(f"\n{'binary':<18}{'container':<15}{'GiB':>7}{'joint states':>14}{'peak RSS MiB':>14}"
          f"{'seconds':>9}")
    for r in rows:
        print(f"{r['binary']:<18}{r['container']:<15}{r['bag_gib']:>7.2f}{r['joint_states']:>14,}"
              f"{r['peak_rss_mib']:>14.1f}{r['seconds']:>9.2f}")
    (work / "recording_rss.json").write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
