"""Checks a `packed_sequences` dataset against its `mixed_samples` stream,
re-tokenizing every sample in Python (the `tokenizers` package, the layout
of check_vlm_tokens.py) and recomputing labels from the rendered text's
character spans, independently of the packer.

    python check_packed.py STREAM_DIR PACK_DIR SPEC.json

SPEC as for check_vlm_tokens.py. Checks, for every rank of every step: the
steps are the stream's (or, with a token budget, greedy runs of consecutive
samples within it, or best-fit steps of one max_len sequence per rank from
a window of the next `lookahead` samples), each rank holds exactly its
samples (the stream's slot ranges, least-loaded assignment, or best fit),
in that order;
each sequence is the concatenation of its samples' ids; labels are the id
on assistant content + its <|im_end|> (+ the "\n" after it when attrs
`label_newline` is set: Qwen's fine-tuning targets) and -100 elsewhere;
every id is below attrs `vocab_size` = offset + count; position ids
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


def train_spans(text, newline):
    spans, at = [], 0
    while (k := text.find(ASSISTANT, at)) >= 0:
        start = k + len(ASSISTANT)
        end = text.index(END, start) + len(END)
        if newline:
            assert text[end] == "\n"
            end += 1
        spans.append((start, end))
        at = end
    return spans


def expected(row, spec, src, tok, newline):
    text = render(row, spec, src)
    enc = tok.encode(text, add_special_tokens=False)
    spans = train_spans(text, newline)
    labels = [i if any(a <= s < b for a, b in spans) else -100 for i, (s, _) in zip(enc.ids, enc.offsets)]
    return enc.ids, labels


def expected_steps(stream, attrs):
    """Stream positions of each output step: the stream's steps, or greedy
    groups of consecutive samples within the token budget."""
    order = sorted(stream)
    mode = attrs["batching"]["mode"]
    if mode == "samples":
        b = attrs["global_batch"]
        return [order[k:k + b] for k in range(0, len(order), b)]
    assert mode == "tokens", mode
    budget, steps, used = attrs["batching"]["tokens_per_step"], [[]], 0
    for i in order:
        t = stream[i]["tokens"]
        assert t <= budget
        if used + t > budget:
            steps.append([])
            used = 0
        steps[-1].append(i)
        used += t
    return steps


def best_fit_plan(stream, attrs):
    """FORMAT.md `best_fit`: per step, per rank, the positions of its one
    sequence, from a window of the next `lookahead` samples in stream order,
    each to the open sequence with the least room that holds it."""
    order = sorted(stream)
    w, cap, look = attrs["world_size"], attrs["max_len"], attrs["batching"]["lookahead"]
    nxt, waiting, steps = 0, [], []
    while True:
        while len(waiting) < look and nxt < len(order):
            waiting.append(order[nxt])
            nxt += 1
        if not waiting:
            return steps
        room, ranks, kept = [cap] * w, [[] for _ in range(w)], []
        while waiting:
            i = waiting.pop(0)
            t = stream[i]["tokens"]
            fits = [r for r in range(w) if room[r] >= t]
            if not fits:
                kept.append(i)
                continue
            r = min(fits, key=lambda r: (room[r], r))
            room[r] -= t
            ranks[r].append(i)
            if len(waiting) + len(kept) < look and nxt < len(order):
                waiting.append(order[nxt])
                nxt += 1
        waiting = kept
        steps.append(ranks)


def expected_ranks(positions, stream, attrs):
    """Each rank's stream positions of one step: the stream's slot ranges, or
    each sample to the least-loaded rank (ties to the lower rank)."""
    w = attrs["world_size"]
    ranks = [[] for _ in range(w)]
    if attrs["batching"]["mode"] == "samples":
        per = attrs["global_batch"] // w
        for i in positions:
            ranks[(i % attrs["global_batch"]) // per].append(i)
        return ranks
    load = [0] * w
    for i in positions:
        r = min(range(w), key=lambda k: (load[k], k))
        load[r] += stream[i]["tokens"]
        ranks[r].append(i)
    return ranks


def check_packs(ps, stream, spec, tok, max_len, newline):
    """One rank's sequences at one step: ids, labels, positions, next-fit."""
    prev = None
    for p in ps:
        ids, labels, pos, lens = [], [], [], []
        for i in p["sample_index"]:
            r = stream[i]
            e_ids, e_labels = expected(r, spec, spec["sources"][r["source"]], tok, newline)
            assert len(e_ids) == r["tokens"], (i, len(e_ids), r["tokens"])
            ids += e_ids
            labels += e_labels
            pos += list(range(len(e_ids)))
            lens.append(len(e_ids))
        where = (p["step"], p["rank"], p["pack"])
        assert p["input_ids"] == ids, (where, "ids")
        assert max(ids) < spec["offset"] + spec["count"], (where, max(ids))
        assert p["labels"] == labels, (where, "labels")
        assert p["position_ids"] == pos and p["seq_lens"] == lens, where
        assert p["tokens"] == len(ids) <= max_len, (where, len(ids))
        if prev is not None:
            assert prev + lens[0] > max_len, (where, "next-fit")
        prev = len(ids)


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
    max_len = attrs["max_len"]
    assert attrs["labels"] == "assistant", attrs["labels"]
    assert attrs["vocab_size"] == spec["offset"] + spec["count"], attrs["vocab_size"]
    newline = attrs.get("label_newline", False)
    packs = rows_of(pack_dir)
    by = {}
    for p in packs:
        by.setdefault((p["step"], p["rank"]), []).append(p)
    if attrs["batching"]["mode"] == "best_fit":
        plan = best_fit_plan(stream, attrs)
    else:
        plan = [expected_ranks(p, stream, attrs) for p in expected_steps(stream, attrs)]
    assert attrs["steps"] == len(plan), (attrs["steps"], len(plan))
    for step, per_rank in enumerate(plan):
        for rank, want in enumerate(per_rank):
            ps = by.pop((step, rank), [])
            assert [p["pack"] for p in ps] == list(range(len(ps))), (step, rank)
            idx = [i for p in ps for i in p["sample_index"]]
            assert idx == want, (step, rank, idx, want)
            check_packs(ps, stream, spec, tok, max_len, newline)
    assert not by, f"sequences of no expected (step, rank): {sorted(by)[:5]}"
    seen = [i for p in packs for i in p["sample_index"]]
    assert sorted(seen) == sorted(stream), "every stream sample packed once"
    tokens = sum(p["tokens"] for p in packs)
    padding = 1 - tokens / (len(packs) * max_len)
    assert attrs["packs"] == len(packs) and attrs["tokens"] == tokens, attrs
    assert abs(attrs["padding_fraction"] - padding) < 1e-12, (attrs["padding_fraction"], padding)
    for rank in range(attrs["world_size"]):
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
