"""Checks the token counts `pipeline count-tokens` stored for a source,
with pyarrow and xxhash only (no project code).

Usage: check_stored_counts.py DATASET CHARS_PER_TOKEN IMAGE_TOKENS

Every `_tokens/<rule>.json` of DATASET: format `vla-token-counts` v1, its
`manifest_xxh3` the xxh3 of DATASET/manifest.json, `rows` the dataset's,
`data_xxh3` the xxh3 of the `.u32` file beside it; and every row's u32 the
estimate FORMAT.md gives, recomputed from the shards: a vqa row
ceil(chars of its turns / C) + I per image; an action_codes row
ceil(chars of its user turn / C) + I per camera + code_len, the user turn
being "<image>" per camera, a newline when there are cameras, then the
sub-task (when non-empty) or the instruction. Prints {"files": N, "rows": R}.
"""
import json
import math
import os
import struct
import sys

import pyarrow as pa
import pyarrow.parquet as pq
import xxhash


def expected(dataset, c, i):
    m = json.load(open(os.path.join(dataset, "manifest.json")))
    t = pa.concat_tables([pq.read_table(os.path.join(dataset, s["file"])) for s in m["shards"]]).to_pylist()
    out = []
    for r in t:
        if m["kind"] == "vqa":
            chars = sum(len(x["text"]) for x in r["conversation"])
            out.append(math.ceil(chars / c) + i * len(r["images"] or []))
        else:
            cams = len(r["video"])
            text = r["subtask"] if r["subtask"] else r["instruction"]
            user = "<image>" * cams + ("\n" if cams else "") + text
            out.append(math.ceil(len(user) / c) + i * cams + len(r["codes"]))
    return m, out


def main():
    dataset, c, i = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    m, want = expected(dataset, c, i)
    manifest_xxh3 = xxhash.xxh3_64(open(os.path.join(dataset, "manifest.json"), "rb").read()).hexdigest()
    d = os.path.join(dataset, "_tokens")
    files = sorted(f for f in os.listdir(d) if f.endswith(".json"))
    assert files, "no stored counts"
    for f in files:
        meta = json.load(open(os.path.join(d, f)))
        assert meta["format"] == "vla-token-counts" and meta["version"] == 1, meta
        assert meta["manifest_xxh3"] == manifest_xxh3, (meta["manifest_xxh3"], manifest_xxh3)
        assert meta["rows"] == m["total_rows"] == len(want), (meta["rows"], len(want))
        data = open(os.path.join(d, f[:-5] + ".u32"), "rb").read()
        assert xxhash.xxh3_64(data).hexdigest() == meta["data_xxh3"]
        got = list(struct.unpack(f"<{len(want)}I", data))
        bad = [(k, g, w) for k, (g, w) in enumerate(zip(got, want)) if g != w]
        assert not bad, bad[:5]
    print(json.dumps({"files": len(files), "rows": len(want)}))


if __name__ == "__main__":
    main()
