"""Checks a `packed_sequences` dataset against its `mixed_samples` stream,
re-tokenizing every sample in Python (the `tokenizers` package, the layout
of check_vlm_tokens.py) and recomputing labels from the rendered text's
character spans, independently of the packer.

    python check_packed.py STREAM_DIR PACK_DIR SPEC.json

SPEC as for check_vlm_tokens.py. Checks, for every rank of every step: the
ranks' sequences hold exactly their slots of the stream, in slot order;
each sequence is the concatenation of its samples' ids; labels are the id
on assistant content + its <|im_end|> and -100 elsewhere; position ids
restart per sample; no sequence exceeds max_len and each one's first
sample would not have fit the previous one (next-fit). Also reads every
rank through `vla_stream.PackedStream` and compares with the raw rows.
Prints `checked N sequences, M samples, padding F` and exits 1 on failure.
"""

import glob
import json
import os
import sys

import numpy as np
import pyarrow.parquet as pq
from tokenizers import AddedToken, Tokenizer

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "python"))
from check_vlm_tokens import render  # noqa: E402
from vla_stream import PackedStream  # noqa: E402

ASSISTANT = "<|im_start|>assistant\n"
END = "<|im_end|>"


def train_spans(text):
    spans, at = [], 0
    while (k := text.find(ASSISTANT, at)) >= 0:
        start = k + len(ASSISTANT)
        end = text.index(END, start) + len(END)
        spans.append((start, end))
        at = end
    return spans


def expected(row, spec, src, tok):
    text = render(row, spec, src)
    enc = tok.encode(text, add_special_tokens=False)
    spans = train_spans(text)
    labels = [i if any(a <= s < b for a, b in spans) else -100 for i, (s, _) in zip(enc.ids, enc.offsets)]
    return enc.ids, labels


def rows_of(d):
    out = []
    for f in sorted(glob.glob(os.path.join(d, "*.parquet"))):
        out.extend(pq.read_table(f).to_pylist())
    return out


def main():
    stream_dir, pack_dir, spec_path = sys.argv[1:4]
    spec = json.load(open(spec_path))
    tok = Tokenizer.from_file(spec["tokenizer"])
    tok.add_tokens([AddedToken(f"<act_{c}>", normalized=False) for c in range(spec["count"])])
    stream = {r["index"]: r for r in rows_of(stream_dir)}
    attrs = json.load(open(os.path.join(pack_dir, "manifest.json")))["attrs"]
    b, w, max_len = attrs["global_batch"], attrs["world_size"], attrs["max_len"]
    assert attrs["labels"] == "assistant", attrs["labels"]
    packs = rows_of(pack_dir)
    by = {}
    for p in packs:
        by.setdefault((p["step"], p["rank"]), []).append(p)
    seen = []
    for (step, rank), ps in sorted(by.items()):
        assert [p["pack"] for p in ps] == list(range(len(ps))), (step, rank)
        idx = [i for p in ps for i in p["sample_index"]]
        per = b // w
        want = list(range(step * b + rank * per, step * b + (rank + 1) * per))
        assert idx == want, (step, rank, idx, want)
        prev = None
        for p in ps:
            ids, labels, pos, lens = [], [], [], []
            for i in p["sample_index"]:
                r = stream[i]
                e_ids, e_labels = expected(r, spec, spec["sources"][r["source"]], tok)
                assert len(e_ids) == r["tokens"], (i, len(e_ids), r["tokens"])
                ids += e_ids
                labels += e_labels
                pos += list(range(len(e_ids)))
                lens.append(len(e_ids))
            assert p["input_ids"] == ids, (step, rank, p["pack"], "ids")
            assert p["labels"] == labels, (step, rank, p["pack"], "labels")
            assert p["position_ids"] == pos and p["seq_lens"] == lens, (step, rank, p["pack"])
            assert p["tokens"] == len(ids) <= max_len, (step, rank, p["pack"], len(ids))
            if prev is not None:
                assert prev + lens[0] > max_len, (step, rank, p["pack"], "next-fit")
            prev = len(ids)
        seen += idx
    assert sorted(seen) == sorted(stream), "every stream sample packed once"
    tokens = sum(p["tokens"] for p in packs)
    padding = 1 - tokens / (len(packs) * max_len)
    assert attrs["packs"] == len(packs) and attrs["tokens"] == tokens, attrs
    assert abs(attrs["padding_fraction"] - padding) < 1e-12, (attrs["padding_fraction"], padding)
    for rank in range(w):
        raw = [p for p in packs if p["rank"] == rank]
        got = list(PackedStream(pack_dir, rank=rank, pad_to=max_len))
        assert len(got) == len(raw), rank
        for g, r in zip(got, raw):
            n = r["tokens"]
            assert np.array_equal(g["input_ids"][:n], r["input_ids"]) and not g["input_ids"][n:].any()
            assert (g["labels"][n:] == -100).all() and g["attention_mask"].sum() == n
            assert g["cu_seqlens"].tolist() == [0, *np.cumsum(r["seq_lens"]).tolist()]
    print(f"checked {len(packs)} sequences, {len(seen)} samples, padding {padding:.4f}")


if __name__ == "__main__":
    main()
