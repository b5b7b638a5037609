"""Synthetic mix sources of any size, from the demo's real action codes.

Usage: mix_scale_data.py CODES OUT ROWS

Writes OUT, an `action_codes` dataset of at least ROWS rows whose manifest
lists CODES's shards again and again (each listing a symbolic link to the
original shard, renamed `r<k>-<file>`, with its own row offset; sizes and
xxh3 as the original's, so the dataset verifies like any other). Every
row is a real code row; the rows repeat, which the mixer does not care
about: it sees ROWS distinct rows to index, permute and read.
"""
import json
import math
import os
import sys


def main():
    codes, out, rows = sys.argv[1], sys.argv[2], int(sys.argv[3])
    m = json.load(open(os.path.join(codes, "manifest.json")))
    k = math.ceil(rows / m["total_rows"])
    os.makedirs(out, exist_ok=True)
    shards, offset = [], 0
    for r in range(k):
        for s in m["shards"]:
            name = f"r{r:05d}-{s['file']}"
            link = os.path.join(out, name)
            if not os.path.lexists(link):
                os.symlink(os.path.abspath(os.path.join(codes, s["file"])), link)
            shards.append(dict(s, file=name, row_offset=offset))
            offset += s["rows"]
    m["shards"], m["total_rows"] = shards, offset
    for f in ("stats.json",):
        src = os.path.join(codes, f)
        if os.path.exists(src) and not os.path.lexists(os.path.join(out, f)):
            os.symlink(os.path.abspath(src), os.path.join(out, f))
    with open(os.path.join(out, "manifest.json"), "w") as f:
        json.dump(m, f)
    print(f"{out}: {offset} rows in {len(shards)} shard listings ({k} x {codes})")


if __name__ == "__main__":
    main()
