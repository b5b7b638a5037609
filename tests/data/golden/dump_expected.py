"""Write the expected content of a golden dataset or file, read with pyarrow
and json only (never the pipeline's own readers).

    dump_expected.py DIR          an action_chunks dataset (make.sh SHARDS [STATS])
    dump_expected.py KIND DIR     KIND = codes, decoded, vqa, mixed, cursor,
                                  checkpoint, fast, images or pq (make.sh KIND VERSION)
"""
import json
import math
import os
import sys

import pyarrow as pa
import pyarrow.parquet as pq


def table(ds):
    m = json.load(open(f"{ds}/manifest.json"))
    t = pa.concat_tables([pq.read_table(f"{ds}/{s['file']}") for s in m["shards"]])
    return m, t


def plain(v):
    """A pyarrow value as JSON: NaN as null, binary as its length."""
    if isinstance(v, float) and math.isnan(v):
        return None
    if isinstance(v, bytes):
        return {"len": len(v)}
    if isinstance(v, list):
        return [plain(x) for x in v]
    if isinstance(v, dict):
        return {k: plain(x) for k, x in v.items()}
    return v


def header(m, t):
    """What every shard dataset's expectation starts with."""
    return {
        "format": m["format"],
        "version": m["version"],
        "kind": m["kind"],
        "schema_fingerprint": m["schema_fingerprint"],
        "total_rows": t.num_rows,
        "shards": len(m["shards"]),
        "columns": t.schema.names,
    }


def full_rows(rows):
    idx = sorted({0, len(rows) // 2, len(rows) - 1})
    return {str(i): plain(rows[i]) for i in idx}


def chunks(ds):
    m, t = table(ds)
    rows = t.to_pylist()
    full = {i: rows[i] for i in (0, len(rows) // 2, len(rows) - 1)}
    return {
        "total_rows": t.num_rows,
        "shards": len(m["shards"]),
        "keys": [[r["episode_index"], r["start_frame"]] for r in rows],
        "rows": {str(i): {k: r[k] for k in ("start_frame", "timestamp", "actions", "action_valid", "state", "instruction", "video")}
                 for i, r in full.items()},
    }


def codes(ds):
    m, t = table(ds)
    rows = t.to_pylist()
    a = m["attrs"]
    out = header(m, t)
    out["attrs"] = {k: a[k] for k in ("tokenizer", "tokenizer_config", "code_len", "code_bits", "vocab",
                                       "horizon", "slots", "slot_table", "stats", "tokenizer_stats", "failed_units")}
    out["attrs"]["chunks"] = {k: a["chunks"][k] for k in ("manifest_xxh3", "rows")}
    out["keys"] = [[r["chunk_row"], r["episode_index"], r["start_frame"]] for r in rows]
    out["codes"] = [r["codes"] for r in rows]
    out["rows"] = full_rows(rows)
    return out


def decoded(ds):
    m, t = table(ds)
    rows = t.to_pylist()
    a = m["attrs"]
    out = header(m, t)
    out["attrs"] = {k: a[k] for k in ("tokenizer", "horizon", "slots", "slot_table", "stats", "decode", "failed_units")}
    out["attrs"]["codes"] = {k: a["codes"][k] for k in ("manifest_xxh3", "rows")}
    out["keys"] = [[r["chunk_row"], r["episode_index"], r["start_frame"]] for r in rows]
    out["rows"] = full_rows(rows)
    return out


def vqa(ds):
    m, t = table(ds)
    rows = t.to_pylist()
    a = m["attrs"]
    out = header(m, t)
    out["attrs"] = {k: v for k, v in a.items() if k != "chunks"}
    if "chunks" in a:
        out["attrs"]["chunks"] = {"manifest_xxh3": a["chunks"]["manifest_xxh3"]}
    out["keys"] = [[r["source"], r["file"], r["record_index"], r["id"]] for r in rows]
    # Few rows: every one in full. Embedded image bytes are compared with
    # the image files they were read from (relative to the config's data_root).
    out["rows"] = {str(i): plain(r) for i, r in enumerate(rows)}
    root = os.path.join(os.path.dirname(os.path.abspath(ds)), "..", "vqa")
    embedded = []
    for r in rows:
        for im in r["images"]:
            if im["data"] is not None:
                with open(os.path.join(root, im["path"]), "rb") as f:
                    assert f.read() == im["data"], im["path"]
                embedded.append(im["path"])
    out["embedded_equal_files"] = embedded
    return out


def mixed(ds):
    m, t = table(ds)
    rows = t.to_pylist()
    a = m["attrs"]
    out = header(m, t)
    out["attrs"] = {k: a[k] for k in ("mix_format", "stage", "seed", "global_batch", "steps", "start_step",
                                       "plan_only", "stream_hash", "weight_by", "quotas", "token_mapping",
                                       "token_rule", "cursor", "failed_units")}
    # Sources without their path (as the config named it).
    out["sources"] = [{k: v for k, v in s.items() if k != "path"} for s in a["sources"]]
    out["keys"] = [[r["index"], r["step"], r["slot"], r["source"], r["source_row"], r["epoch"]] for r in rows]
    out["sample_ids"] = [r["sample_id"] for r in rows]
    out["rows"] = full_rows(rows)
    return out


def cursor(d):
    return {"cursor": json.load(open(f"{d}/cursor.json"))}


def checkpoint(d):
    return {"config": json.load(open(f"{d}/config.json"))}


def images(ds):
    """Every row (few), the JPEG as its length, xxh3 (xxhash) and size (Pillow)."""
    import io
    import xxhash
    from PIL import Image
    m, t = table(ds)
    rows = t.to_pylist()
    out = header(m, t)
    out["attrs"] = {k: v for k, v in m["attrs"].items() if k != "source"}
    out["attrs"]["source"] = {"manifest_xxh3": m["attrs"]["source"]["manifest_xxh3"]}
    out["keys"] = [[r["key"]] for r in rows]
    out["rows"] = {str(i): plain(r) for i, r in enumerate(rows)}
    out["jpegs"] = [{"xxh3": xxhash.xxh3_64_hexdigest(r["jpeg"]),
                     "size": list(Image.open(io.BytesIO(r["jpeg"])).size)} for r in rows]
    return out


def fast(d):
    meta = json.load(open(f"{d}/fast.json"))
    tok = json.load(open(f"{d}/tokenizer.json"))
    model = tok["model"]
    return {
        "fast": meta,
        "tokenizer": {
            "model_type": model["type"],
            "vocab_size": len(model["vocab"]),
            "merges": len(model["merges"]),
            "first_merges": model["merges"][:5],
            "pre_tokenizer": tok["pre_tokenizer"]["type"],
            "decoder": tok["decoder"]["type"],
            "added_tokens": len(tok["added_tokens"]),
        },
    }


def pq_tokenizer(d):
    """pq.json, the tensor shapes, and the numpy decode (python/vla_stream/pq.py,
    float64) of two fixed code sequences: the values today's Rust decoder must
    give for the frozen files."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..", "python"))
    from vla_stream.pq import PqTokenizer

    tok = PqTokenizer.load(d)
    codes = [[0, 1, 2, 3], [15, 14, 13, 12]]
    return {
        "pq": json.load(open(f"{d}/pq.json")),
        "shapes": {"mean": list(tok.mean.shape), "basis": list(tok.basis.shape)},
        "codes": codes,
        "decoded": tok.decode(codes).reshape(len(codes), -1).tolist(),
    }


if len(sys.argv) == 2:
    print(json.dumps(chunks(sys.argv[1]), indent=1))
else:
    kinds = {"codes": codes, "decoded": decoded, "vqa": vqa, "mixed": mixed,
             "cursor": cursor, "checkpoint": checkpoint, "fast": fast, "images": images, "pq": pq_tokenizer}
    print(json.dumps(kinds[sys.argv[1]](sys.argv[2]), indent=1))
