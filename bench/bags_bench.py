"""Side-by-side recording benchmark (run by bench/bags_bench.sh).

One ROS 2 MCAP bag of N sensor_msgs/JointState messages (100 Hz), written
by rosbags' own writer, turned into normalized 30-step chunks of the 7 arm
joints at 50 Hz, two ways at two depths:

  read + decode + resample + statistics
    native   `pipeline stats` (release)
    rosbags  AnyReader + deserialize_cdr, numpy interpolation, q01/q99
  end to end into chunk shards (unified 49-slot layout, zstd Parquet)
    native   `pipeline ingest`: the above, then normalize, cut H x S
             windows and write the shards
    rosbags  the above, then the same windows built with numpy and
             written with pyarrow (zstd, 1024-row row groups)
  rosbags through pyo3
    `pipeline bag dump --via rosbags`: rosbags decoding called from the
    pipeline binary (decode and render only: the floor of any pyo3 route)

Prints messages/s for each and the native ratio in one table.
"""
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from rosbags_reference import FPS, H, JOINTS, phases  # noqa: E402

PIPELINE, N = sys.argv[1], int(sys.argv[2])


def config(bag: Path, tmp: Path) -> Path:
    cfg = tmp / "bench.toml"
    cfg.write_text(f"""
[[sources]]
name = "bench"
type = "bag"
path = "{bag}"
embodiment = "franka_panda"
fps = {FPS}
instruction = "benchmark"
[sources.bag]
[[sources.bag.action]]
topic = "/franka/joint_states"
field = "position"
names = {JOINTS!r}
slots = ["right_arm.0-6"]
[chunk]
horizon = {H}
""".replace("'", '"'))
    return cfg


def native(bag: Path, tmp: Path, command: str, *extra: str) -> float:
    cfg = config(bag, tmp)
    out = tmp / "out"
    shutil.rmtree(out, ignore_errors=True)  # a finished job would be skipped, not redone
    t = time.perf_counter()
    subprocess.run([PIPELINE, command, "--config", str(cfg), "--out", str(out), "--no-progress", *extra],
                   check=True, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    elapsed = time.perf_counter() - t
    if command == "ingest":
        m = json.loads((out / "manifest.json").read_text())
        # N messages at 100 Hz resampled to 50 Hz: one chunk per step.
        assert abs(m["total_rows"] - ((N - 1) // 2 + 1)) <= 1, m["total_rows"]
    return elapsed


REFERENCE_PHASES = {}


def python_reference(bag: Path, tmp: Path, write: bool) -> float:
    took = phases(bag, tmp, write)
    REFERENCE_PHASES.update(took)
    return sum(took.values())


def pyo3(bag: Path) -> float:
    t = time.perf_counter()
    out = subprocess.run([PIPELINE, "bag", "dump", str(bag), "--via", "rosbags", "--count-only"],
                         check=True, capture_output=True, text=True).stdout.strip()
    assert int(out) == N, out
    return time.perf_counter() - t


def main():
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        subprocess.run([sys.executable, str(ROOT / "tests/fixtures/make_bags.py"), str(tmp), "--bench", str(N)],
                       check=True)
        bag = tmp / f"bench_joint_states_{N}"
        size = sum(f.stat().st_size for f in bag.iterdir())
        print(f"bag: {N} JointState messages (7 joints), ROS 2 MCAP, {size / 2**20:.1f} MiB")
        native(bag, tmp, "ingest")  # warm the page cache and the binary
        rows = [
            ("read+decode+resample+stats", "native pipeline stats",
             min(native(bag, tmp, "stats") for _ in range(3)),
             "rosbags + numpy", python_reference(bag, tmp, False)),
            ("end to end into chunk shards", "native pipeline ingest",
             min(native(bag, tmp, "ingest") for _ in range(3)),
             "rosbags + numpy + pyarrow", python_reference(bag, tmp, True)),
        ]
        print(f"{'stage':<30}{'path':<28}{'seconds':>9}{'msg/s':>12}{'ratio':>9}")
        for stage, nname, ns, rname, rs in rows:
            print(f"{stage:<30}{nname:<28}{ns:>9.3f}{N / ns:>12,.0f}{'1.0x':>9}")
            print(f"{'':<30}{rname:<28}{rs:>9.3f}{N / rs:>12,.0f}{rs / ns:>8.1f}x")
        for w in (1, 2):
            s = min(native(bag, tmp, "ingest", "--workers", str(w)) for _ in range(3))
            print(f"{'end to end, ' + str(w) + ' worker(s)':<30}{'native pipeline ingest':<28}{s:>9.3f}"
                  f"{N / s:>12,.0f}{rows[1][4] / s:>8.1f}x (vs the reference)")
        total = rows[1][4]
        print("reference end to end by phase: " + ", ".join(
            f"{k} {v:.3f} s" for k, v in REFERENCE_PHASES.items()))
        write = REFERENCE_PHASES["parquet write"]
        print(f"a ratio of 20x needs the native ingest in {total / 20:.3f} s; pyarrow alone "
              f"writes the same table in {write:.3f} s")
        p = pyo3(bag)
        print(f"{'decode through pyo3':<30}{'rosbags via pipeline':<28}{p:>9.3f}{N / p:>12,.0f}"
              f"{p / rows[0][2]:>8.1f}x (vs native stats)")


main()
