"""Recounts every sample of a mixed stream with the Hugging Face
`tokenizers` package and Pillow, from the layout FORMAT.md documents
(`mixed_samples`, exact token counts), and compares with the stream's
`tokens` column.

    python check_vlm_tokens.py STREAM_DIR SPEC.json

SPEC: {"tokenizer": base tokenizer.json, "offset": N, "count": N,
       "system": str, "render_text": bool,
       "vision": {"patch_size", "merge_size", "min_pixels", "max_pixels"},
       "sources": {id: {"image_root": dir | null, "frame_size": [h, w] | null,
                        "images": images dataset | absent}},
       "processor": "hf" | absent}

A source with `images` sizes its video frames by decoding each frame's
JPEG from that dataset (`pipeline frames`) with Pillow. With `processor:
"hf"` every image is counted by Hugging Face's own Qwen2-VL image
processor (`transformers`, Qwen2VLImageProcessorPil with the spec's
patch, merge and pixel limits, run on the real pixels: its
image_grid_thw / merge^2), instead of the resize rule written out below.

Prints `checked N samples, max |diff| 0`, per-source totals and a `means`
JSON line (mean tokens over the distinct source rows seen, and their
number); exits 1 on any mismatch.
"""

import glob
import io
import json
import math
import os
import sys

import pyarrow.parquet as pq
from PIL import Image
from tokenizers import AddedToken, Tokenizer


def smart_resize(h, w, factor, min_pixels, max_pixels):
    """transformers' Qwen2-VL image processor rule (Python round)."""
    h_bar = round(h / factor) * factor
    w_bar = round(w / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt((h * w) / max_pixels)
        h_bar = math.floor(h / beta / factor) * factor
        w_bar = math.floor(w / beta / factor) * factor
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (h * w))
        h_bar = math.ceil(h * beta / factor) * factor
        w_bar = math.ceil(w * beta / factor) * factor
    return h_bar, w_bar


def image_tokens(h, w, v):
    h_bar, w_bar = smart_resize(h, w, v["patch_size"] * v["merge_size"], v["min_pixels"], v["max_pixels"])
    return (h_bar // v["patch_size"]) * (w_bar // v["patch_size"]) // (v["merge_size"] ** 2)


_FRAMES = {}


def stored_frame(images_dir, key):
    """The decoded JPEG an `images` dataset holds under `key`."""
    if images_dir not in _FRAMES:
        frames = {}
        for f in sorted(glob.glob(os.path.join(images_dir, "*.parquet"))):
            for r in pq.read_table(f, columns=["key", "jpeg"]).to_pylist():
                frames[r["key"]] = r["jpeg"]
        _FRAMES[images_dir] = frames
    return Image.open(io.BytesIO(_FRAMES[images_dir][key])).convert("RGB")


_PROCESSORS = {}


def hf_tokens(im, v):
    from transformers.models.qwen2_vl import Qwen2VLImageProcessorPil

    key = tuple(sorted(v.items()))
    if key not in _PROCESSORS:
        _PROCESSORS[key] = Qwen2VLImageProcessorPil(
            patch_size=v["patch_size"],
            merge_size=v["merge_size"],
            size={"shortest_edge": v["min_pixels"], "longest_edge": v["max_pixels"]},
        )
    p = _PROCESSORS[key]
    t, h, w = p(images=[im], return_tensors="np")["image_grid_thw"][0]
    return int(t * h * w) // v["merge_size"] ** 2


def observation_tokens(obs, src, v, processor=None):
    if obs["kind"] == "video_frame" and src.get("images"):
        im = stored_frame(src["images"], f"{obs['path']}#frame={obs['frame_index']}")
    elif obs["kind"] == "video_frame":
        h, w = src["frame_size"]
        im = Image.new("RGB", (w, h))
    else:
        im = Image.open(os.path.join(src["image_root"], obs["path"])).convert("RGB")
    if processor == "hf":
        return hf_tokens(im, v)
    w, h = im.size
    return image_tokens(h, w, v)


def vision(n):
    return "<|vision_start|>" + "<|image_pad|>" * n + "<|vision_end|>"


def render(row, spec, src):
    pads = [observation_tokens(o, src, spec["vision"], spec.get("processor")) for o in row["observations"]]
    tags = sum(t["text"].count("<image>") for t in row["conversation"])
    lead = len(pads) - tags
    out = ""
    if spec["system"]:
        out += f"<|im_start|>system\n{spec['system']}<|im_end|>\n"
    k = 0
    for turn in row["conversation"]:
        out += f"<|im_start|>{turn['role']}\n"
        if turn["role"] == "user" and lead > 0:
            out += "".join(vision(n) for n in pads[:lead])
            k, lead = lead, 0
        parts = turn["text"].split("<image>")
        out += parts[0]
        for p in parts[1:]:
            out += vision(pads[k]) + p
            k += 1
        out += "<|im_end|>\n"
    return out


def main():
    stream, spec_path = sys.argv[1], sys.argv[2]
    spec = json.load(open(spec_path))
    tok = Tokenizer.from_file(spec["tokenizer"])
    base = tok.get_vocab_size(with_added_tokens=True)
    assert base == spec["offset"], f"base has {base} ids, offset is {spec['offset']}"
    tok.add_tokens([AddedToken(f"<act_{c}>", normalized=False) for c in range(spec["count"])])
    assert tok.token_to_id("<act_0>") == spec["offset"]
    n, worst, totals, rows = 0, 0, {}, {}
    for f in sorted(glob.glob(os.path.join(stream, "*.parquet"))):
        for row in pq.read_table(f).to_pylist():
            src = spec["sources"][row["source"]]
            ids = tok.encode(render(row, spec, src), add_special_tokens=False).ids
            acts = [i for i in ids if i >= spec["offset"]]
            if spec["render_text"]:
                assert acts == row["action_ids"], (row["index"], acts, row["action_ids"])
            want = len(ids) + (0 if spec["render_text"] else len(row["action_ids"]))
            diff = abs(want - row["tokens"])
            if diff and worst == 0 or diff > worst:
                print(f"row {row['index']} ({row['sample_id']}): stream {row['tokens']}, tokenizers {want}")
            worst = max(worst, diff)
            totals[row["source"]] = totals.get(row["source"], 0) + want
            rows[(row["source"], row["source_row"])] = want
            n += 1
    print(f"checked {n} samples, max |diff| {worst}")
    for s, t in sorted(totals.items()):
        print(f"  {s}: {t} tokens")
    means = {}
    for (s, _), t in rows.items():
        means.setdefault(s, []).append(t)
    # Mean over the distinct source rows seen, and how many were seen.
    print("means " + json.dumps({s: [sum(v) / len(v), len(v)] for s, v in sorted(means.items())}))
    sys.exit(1 if worst or n == 0 else 0)


if __name__ == "__main__":
    main()
