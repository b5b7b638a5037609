"""A small gallery of `pipeline make-eriq` questions with their frames
decoded, for docs/gallery/ (run by scripts/eriq_gallery.sh after
scripts/eriq_gen.sh).

Frames: LeRobot mp4 (AV1) with PyAV, decoding up to the referenced frame
index and checking that frame's time against index / fps; bridge RLDS images
from the TFRecord record, camera and step the reference names (the TFRecord and
tf.train.Example readers of tests/python/rlds_reference.py). Only questions
whose every frame exists are shown (the G1 dataset publishes two videos).
"""
import io
import json
import sys
from pathlib import Path

import av
import pyarrow.parquet as pq
from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / "out/eriq-gen"
OUT = ROOT / "docs/gallery"
SOURCES = {"demo-g1": ROOT / "data/lerobot-v21-unitree-g1",
           "rlds-bridge": ROOT / "tests/data/rlds-bridge-debug/1.0.0"}
WANT = {"demo-g1": ["QA_TASK_PROGRESS", "QA_SUCCESS_DETECTION"],
        "rlds-bridge": ["QA_ACTION_UNDERSTANDING", "QA_TASK_PROGRESS"],
        "agibot-fixture": ["QA_TRAJ_UNDERSTANDING"]}
# The AgiBot fixture's sources, each under its own root (scripts/eriq_gen.sh).
AGIBOT = {"agibot_beta": "agibot-beta", "agibot_sparse": "agibot-sparse",
          "agibot_aligned": "agibot-aligned"}
COLORS = ["#e6194b", "#3cb44b", "#4363d8", "#f58231"]

reader = (ROOT / "tests/python/rlds_reference.py").read_text()
ns = {}
exec(reader.split("# ------------------------------------------------------------ the check")[0], ns)


def questions(name):
    """(sub-task, prompt, answer, images, dataset) of training and held-out records."""
    d = WORK / name
    m = json.loads((d / "train/manifest.json").read_text())
    for s in m["shards"]:
        for r in pq.read_table(d / "train" / s["file"], columns=["id", "conversation", "images"]).to_pylist():
            yield r["id"].split(":")[0], r["conversation"][0]["text"], r["conversation"][1]["text"], \
                [i["path"] for i in r["images"]], r["id"].split(":")[1]
    for f in sorted((d / "eriq").glob("*.json")):
        for q in json.loads(f.read_text()):
            yield q["id"].split(":")[0], q["conversations"][0]["value"], q["gt_answer"], q["image"], \
                q["source"]["dataset"]


def video_frame(path: Path, index: int) -> Image.Image:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        fps = float(s.average_rate)
        for k, frame in enumerate(c.decode(s)):
            if k == index:
                assert abs(frame.time - index / fps) < 0.5 / fps, (path, index, frame.time)
                return frame.to_image()
    raise IndexError(f"{path} has no frame {index}")


def rlds_frame(root: Path, ref: str, index: int) -> Image.Image:
    file, record, feature = ref.split("#")
    ex = ns["example"](ns["tfrecords"](root / file)[int(record)])
    kind, images = ex[feature]
    return Image.open(io.BytesIO(images[index])).convert("RGB")


def frame(name, image, dataset):
    ref, index = image.rsplit("#frame=", 1)
    root = ROOT / "out/fixtures/hdf5" / AGIBOT[dataset] if name == "agibot-fixture" else SOURCES[name]
    if name == "rlds-bridge":
        return rlds_frame(root, ref, int(index))
    return video_frame(root / ref, int(index))


def draw_paths(img, prompt):
    """The options' point lists drawn on the frame, each in its colour, with its letter."""
    from PIL import ImageDraw
    img = img.copy()
    d = ImageDraw.Draw(img)
    for line in prompt.split("\n"):
        if len(line) > 3 and line[0] in "ABCD" and line[1:3] == ". " and line[3] == "[":
            pts = [tuple(int(c) for c in p.split(", ")) for p in line[3:].strip("[]()").split("), (")]
            color = COLORS["ABCD".index(line[0])]
            d.line(pts, fill=color, width=3)
            for x, y in pts:
                d.ellipse([x - 3, y - 3, x + 3, y + 3], fill=color)
            d.text((pts[-1][0] + 6, pts[-1][1] - 6), line[0], fill=color)
    return img


def strip(frames, height=160):
    scaled = [f.resize((round(f.width * height / f.height), height)) for f in frames]
    out = Image.new("RGB", (sum(f.width for f in scaled) + 4 * (len(scaled) - 1), height), "white")
    x = 0
    for f in scaled:
        out.paste(f, (x, 0))
        x += f.width + 4
    return out


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    lines = ["# Generated reasoning questions with their frames", "",
             "Made by `scripts/eriq_gallery.sh` from `scripts/eriq_gen.sh`'s output: one question per",
             "dataset and sub-task whose frames are all published, frames left to right in the order",
             "the `<image>` tags stand for them, the answer the generator recorded.", ""]
    for name, subs in WANT.items():
        for sub in subs:
            for s, prompt, answer, images, dataset in questions(name):
                if s != sub:
                    continue
                try:
                    frames = [frame(name, i, dataset) for i in images]
                except (FileNotFoundError, IndexError, av.error.FileNotFoundError, av.error.InvalidDataError):
                    continue
                jpg = f"{name}-{sub.lower()}.jpg"
                note = []
                if sub == "QA_TRAJ_UNDERSTANDING":
                    frames = [draw_paths(frames[0], prompt)]
                    strip(frames, height=frames[0].height).save(OUT / jpg, quality=90)
                    note = ["The options drawn on the frame (A red, B green, C blue, D orange). The",
                            "fixture's camera calibration is invented (tests/fixtures/README.md) and its",
                            "head video is the G1 recording these trajectories come from, so the paths",
                            "show the options' geometry, not the arm in this image.", ""]
                else:
                    strip(frames).save(OUT / jpg, quality=85)
                text = prompt.replace("<image>\n", "").strip()
                lines += [f"## {name}: {sub}", "", f"![frames]({jpg})", ""] + note + [
                          "```", text, "```", "", f"Answer: **{answer}**; frames: "
                          + ", ".join(f"`{i}`" for i in images), ""]
                print(f"{name} {sub}: {len(frames)} frames -> {jpg}")
                break
            else:
                sys.exit(f"{name}: no {sub} question with published frames")
    (OUT / "README.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
