"""Damaged copies of an ALOHA HDF5 folder, an RLDS folder and a ROS 1 bag,
for `pipeline validate` (tests/validate_cli.rs).

Usage: damage_formats.py ALOHA_DIR RLDS_DIR BAG OUT

  OUT/aloha   the episodes of ALOHA_DIR, then (h5py / numpy):
              /action[:, 5] of every episode a two-level step (stuck),
              /action[:, 6] of every episode clipped at its median over
              the dataset (clipped), episode_N (N = the count) a byte copy
              of episode_0 (duplicate), and /action[10, 4] of episode 1 NaN
  OUT/rlds    RLDS_DIR with one byte of the 6th record's data flipped (its
              CRC no longer matches)
  OUT/bag.bag BAG cut to 60% of its bytes

Prints {"aloha_episodes": N + 1, "duplicate": N, "rlds_record": 5}.
"""
import json
import os
import shutil
import struct
import sys

import h5py
import numpy as np


def aloha(src, dst):
    shutil.copytree(src, dst)
    names = sorted((f for f in os.listdir(dst) if f.startswith("episode_") and f.endswith(".hdf5")),
                   key=lambda f: int(f[len("episode_"):-len(".hdf5")]))
    for f in names:
        os.chmod(os.path.join(dst, f), 0o644)
    col6 = np.concatenate([h5py.File(os.path.join(dst, f))["action"][:, 6] for f in names])
    med = np.median(col6)
    for f in names:
        with h5py.File(os.path.join(dst, f), "r+") as h:
            a = h["action"][...]
            half = len(a) // 2
            a[:half, 5] = a[0, 5]
            a[half:, 5] = a[0, 5] + 0.1
            a[:, 6] = np.minimum(a[:, 6], med)
            h["action"][...] = a
    dup = len(names)
    shutil.copy(os.path.join(dst, names[0]), os.path.join(dst, f"episode_{dup}.hdf5"))
    with h5py.File(os.path.join(dst, names[1]), "r+") as h:
        a = h["action"][...]
        a[10, 4] = np.nan
        h["action"][...] = a
    return dup


def rlds(src, dst, record):
    shutil.copytree(src, dst)
    for f in sorted(os.listdir(dst)):
        if ".tfrecord-" not in f:
            continue
        p = os.path.join(dst, f)
        os.chmod(p, 0o644)
        b = bytearray(open(p, "rb").read())
        at = 0
        for _ in range(record):
            (length,) = struct.unpack_from("<Q", b, at)
            at += 12 + length + 4
        b[at + 12 + 40] ^= 0xFF
        open(p, "wb").write(bytes(b))
        return


def main():
    src_aloha, src_rlds, bag, out = sys.argv[1:5]
    os.makedirs(out, exist_ok=True)
    dup = aloha(src_aloha, os.path.join(out, "aloha"))
    rlds(src_rlds, os.path.join(out, "rlds"), 5)
    b = open(bag, "rb").read()
    open(os.path.join(out, "bag.bag"), "wb").write(b[: len(b) * 6 // 10])
    print(json.dumps({"aloha_episodes": dup + 1, "duplicate": dup, "rlds_record": 5}))


if __name__ == "__main__":
    main()
