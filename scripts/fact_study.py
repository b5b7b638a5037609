#!/usr/bin/env python3
"""The FACT study: one change at a time against a base recipe, equal budgets.

    scripts/fact_study.py list                 # every run and what it changes
    scripts/fact_study.py run NAME [NAME ...]  # train them one after another
    scripts/fact_study.py table                # results/fact-study/runs.md from the reports

Each run NAME writes results/fact-study/NAME/config.toml (the exact config
trained) and, when it finishes, results/fact-study/NAME/train_report.json;
checkpoints live in out/fact-study/NAME (resumable: rerun the same command).
Runs use one thread (RAYON_NUM_THREADS=1), so two can run side by side on a
2-core machine. The data is a frozen copy of the G1 chunk dataset
(configs/demo-g1.toml ingested, then copied to out/study-g1, so that a
re-ingest during the study cannot change it; its manifest xxh3 is in every
train_report.json), and the binary a fixed copy ($PIPELINE_BIN).
"""
import copy
import hashlib
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results" / "fact-study"
OUT = ROOT / "out" / "fact-study"

# Stage-1 base: the recipe the study started from (configs/fact-g1-L16.toml
# as shipped before the study) with a three-way split, at 1,500 steps.
BASE = {
    "data": str(ROOT / "out" / "study-g1"),
    "val_fraction": 0.1,
    "test_fraction": 0.1,
    "validate_every": 500,
    "val_max_chunks": 1024,
    "checkpoint_every": 500,
    "keep_checkpoints": 1,
    "log_every": 100,
    "model": {
        "code_len": 16, "code_bits": 12, "d_model": 128, "heads": 4,
        "enc_layers": 2, "dec_layers": 2, "mlp_ratio": 4, "time_freq_dim": 128,
        "decode_steps": 10, "decode_from_mean": True,
    },
    "train": {
        "steps": 1500, "batch_size": 64, "lr": 1e-3, "warmup_steps": 50,
        "min_lr_ratio": 0.1, "weight_decay": 0.01, "grad_clip": 1.0, "seed": 0,
        "time_sampling": {"kind": "logit_normal", "mean": 0.0, "std": 1.0},
        "loss": {"entropy_weight": 0.1, "commitment_weight": 0.25,
                 "inv_temperature": 100.0, "diversity_gamma": 1.0},
    },
}

# name -> (what it changes, overrides as dotted keys). One change each.
RUNS = {
    "s1-base": ("the starting recipe", {}),
    "s1-vq": ("VQ-MSE decoder (same everything else)", {"model.kind": "vq"}),
    "s1-query-sin": ("sinusoidal query init", {"model.query_init": "sinusoidal"}),
    "s1-t-uniform": ("time sampling uniform", {"train.time_sampling": {"kind": "uniform"}}),
    "s1-t-pi0": ("time sampling pi0 Beta", {"train.time_sampling": {"kind": "pi0_beta"}}),
    "s1-t-shift0.33": ("time sampling shifted toward noise (s = 1/3)",
                       {"train.time_sampling": {"kind": "shifted", "shift": 0.333}}),
    "s1-t-shift3": ("time sampling shifted toward data (s = 3)",
                    {"train.time_sampling": {"kind": "shifted", "shift": 3.0}}),
    "s1-tau1": ("inverse temperature 1", {"train.loss.inv_temperature": 1.0}),
    "s1-tau10": ("inverse temperature 10", {"train.loss.inv_temperature": 10.0}),
    "s1-ent0.01": ("entropy weight 0.01", {"train.loss.entropy_weight": 0.01}),
    "s1-ent-anneal": ("entropy weight 0.1 -> 0.01 over 1,000 steps",
                      {"train.loss.entropy_anneal_steps": 1000,
                       "train.loss.entropy_weight_final": 0.01}),
    "s1-commit0.05": ("commitment weight 0.05", {"train.loss.commitment_weight": 0.05}),
    "s1-commit0": ("commitment weight 0", {"train.loss.commitment_weight": 0.0}),
    "s1-lr3e-3": ("peak lr 3e-3", {"train.lr": 3e-3}),
    "s1-lr3e-4": ("peak lr 3e-4", {"train.lr": 3e-4}),
    "s1-ema": ("EMA of weights, decay 0.999", {"train.ema_decay": 0.999}),
    "s1-unfilled-zero": ("unfilled slots: zero noise, zero-velocity target",
                         {"train.unfilled_slots": "zero"}),
    "s1-d256": ("width 256 (heads 8)", {"model.d_model": 256, "model.heads": 8}),
    "s1-layers4": ("4 encoder + 4 decoder blocks", {"model.enc_layers": 4, "model.dec_layers": 4}),
    "s1-batch128": ("batch 128", {"train.batch_size": 128}),
    "s1-L12x16": ("L x D = 12 x 16 bits (same 192 bits)",
                  {"model.code_len": 12, "model.code_bits": 16}),
    "s1-noquant": ("diagnostic: no quantizer (continuous latents), no quantizer losses",
                   {"model.bottleneck": "none", "train.loss.entropy_weight": 0.0,
                    "train.loss.commitment_weight": 0.0}),
    "s1-vq-noquant": ("diagnostic: VQ decoder, no quantizer, no quantizer losses",
                      {"model.kind": "vq", "model.bottleneck": "none",
                       "train.loss.entropy_weight": 0.0, "train.loss.commitment_weight": 0.0}),
}

# Stage 2: the best stage-1 recipe (time sampling shifted toward noise) as
# the base, then the quantizer's layout, one change at a time.
S2 = {"train.time_sampling": {"kind": "shifted", "shift": 0.333}}
RUNS.update({
    "s2-group6": ("grouped bits: 2 latents x 64 levels per token, level entropy tau 1",
                  {**S2, "model.group_bits": 6, "train.loss.inv_temperature": 1.0}),
    "s2-group4": ("grouped bits: 3 latents x 16 levels per token, level entropy tau 1",
                  {**S2, "model.group_bits": 4, "train.loss.inv_temperature": 1.0}),
    "s2-group6-tau10": ("as s2-group6 with level entropy tau 10 (sharper assignments)",
                        {**S2, "model.group_bits": 6, "train.loss.inv_temperature": 10.0}),
    "s2-group3": ("grouped bits: 4 latents x 8 levels per token, level entropy tau 1",
                  {**S2, "model.group_bits": 3, "train.loss.inv_temperature": 1.0}),
    "s2-group4-ent0": ("as s2-group4 without the level entropy (commitment only)",
                       {**S2, "model.group_bits": 4, "train.loss.inv_temperature": 1.0,
                        "train.loss.entropy_weight": 0.0}),
    "s2-ent0.01": ("entropy weight 0.01 (plain LFQ)", {**S2, "train.loss.entropy_weight": 0.01}),
    "s2-group4-vq": ("VQ-MSE decoder with grouped bits as s2-group4",
                     {**S2, "model.kind": "vq", "model.group_bits": 4,
                      "train.loss.inv_temperature": 1.0}),
})

# Stage 3: s2-group4 as the base, the optimizer one change at a time.
S3 = {**S2, "model.group_bits": 4, "train.loss.inv_temperature": 1.0}
RUNS.update({
    "s3-lr3e-3": ("base s2-group4; peak lr 3e-3", {**S3, "train.lr": 3e-3}),
    "s3-flat": ("base s2-group4; queries start from a linear map of the whole chunk",
                {**S3, "model.query_from_chunk": True}),
    "s3-flat-vq": ("VQ-MSE decoder, everything else as s3-flat",
                   {**S3, "model.query_from_chunk": True, "model.kind": "vq"}),
    "s3-batch128": ("base s2-group4; batch 128", {**S3, "train.batch_size": 128}),
})

# The steps curve: the chosen recipe (s3-flat) and its VQ-MSE twin out to
# 6,000 steps (4x the stage budget), validated every 1,000. The lr schedule
# spans the 6,000 steps, so the value at step N is a point on this run, not
# a run of N steps.
LONG = {"train.steps": 6000, "validate_every": 1000}
RUNS.update({
    "long-s3-flat": ("s3-flat trained for 6,000 steps",
                     {**S3, **LONG, "model.query_from_chunk": True}),
    "long-s3-flat-vq": ("s3-flat-vq trained for 6,000 steps",
                        {**S3, **LONG, "model.query_from_chunk": True, "model.kind": "vq"}),
})

# The 20k-step curve of the chosen recipe, validated every 2,000,
# its lr schedule spanning the 20,000 steps. Resumable: rerunning the same
# command continues from the last checkpoint.
XL = {"train.steps": 20000, "validate_every": 2000, "checkpoint_every": 1000}
RUNS.update({
    "xl-s3-flat": ("s3-flat trained for 20,000 steps",
                   {**S3, **XL, "model.query_from_chunk": True}),
})


# Stage 3 probes against s3-flat at the stage budget (1,500 steps): the
# optimizer knobs not yet run on the chosen encoder.
RUNS.update({
    "s3-flat-ema": ("s3-flat with an EMA of the weights for evaluation (decay 0.999)",
                    {**S3, "model.query_from_chunk": True, "train.ema_decay": 0.999}),
    "s3-flat-lr2e-3": ("s3-flat with peak lr 2e-3 (was 1e-3)",
                       {**S3, "model.query_from_chunk": True, "train.lr": 2e-3}),
})

# Regularization: the 20k curve overfits (validation rises while the training
# loss falls), so the 6,000-step schedule with stronger decoupled weight decay.
RUNS.update({
    "long-s3-flat-wd0.1": ("long-s3-flat with weight decay 0.1 (was 0.01)",
                           {**S3, **LONG, "model.query_from_chunk": True,
                            "train.weight_decay": 0.1}),
    "long-s3-flat-wd0.3": ("long-s3-flat with weight decay 0.3 (was 0.01)",
                           {**S3, **LONG, "model.query_from_chunk": True,
                            "train.weight_decay": 0.3}),
})

# The 6,000-step schedule of the shipped recipe (wd 0.1) with the lr the
# stage-3 probe preferred (s3-flat-lr2e-3: 0.0129 vs 0.0135 at 1,500 steps).
RUNS.update({
    "long-s3-flat-wd0.1-lr2e-3": ("long-s3-flat-wd0.1 with peak lr 2e-3 (was 1e-3)",
                                  {**S3, **LONG, "model.query_from_chunk": True,
                                   "train.weight_decay": 0.1, "train.lr": 2e-3}),
})

# Slots the embodiment does not fill: by default they get noise and no loss,
# so under mean decode (z = 0) the decoder meets in them whatever its
# untrained velocities integrate to. "zero" keeps them at 0 in training too.
RUNS.update({
    "long-s3-flat-wd0.1-unfilled-zero": (
        "long-s3-flat-wd0.1 with unfilled slots at zero noise and a zero velocity target",
        {**S3, **LONG, "model.query_from_chunk": True, "train.weight_decay": 0.1,
         "train.unfilled_slots": "zero"}),
})

# An EMA of the weights over the long schedule: at 1,500 steps it lagged a
# model still improving fast (s3-flat-ema); the 6,000-step runs end in the
# regime where the validation episodes stop improving.
RUNS.update({
    "long-s3-flat-wd0.1-ema": ("long-s3-flat-wd0.1 evaluated with an EMA of the weights (decay 0.999)",
                               {**S3, **LONG, "model.query_from_chunk": True,
                                "train.weight_decay": 0.1, "train.ema_decay": 0.999}),
})


def set_dotted(cfg, key, value):
    *path, last = key.split(".")
    d = cfg
    for p in path:
        d = d.setdefault(p, {})
    d[last] = value


def config_of(name):
    if name not in RUNS:
        sys.exit(f"unknown run {name!r}; see `{sys.argv[0]} list`")
    cfg = copy.deepcopy(BASE)
    for k, v in RUNS[name][1].items():
        set_dotted(cfg, k, v)
    cfg["out"] = str(OUT / name)
    return cfg


def toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(v)


def to_toml(cfg):
    lines, tables = [], []

    def emit(prefix, d):
        scalars = {k: v for k, v in d.items() if not (isinstance(v, dict) and k in ("model", "train", "loss"))}
        subs = {k: v for k, v in d.items() if k not in scalars}
        if prefix:
            lines.append(f"\n[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {toml_value(v)}")
        for k, v in subs.items():
            emit(f"{prefix}.{k}" if prefix else k, v)

    emit("", cfg)
    return "\n".join(lines) + "\n"


def run(name):
    cfg = config_of(name)
    rdir = RESULTS / name
    rdir.mkdir(parents=True, exist_ok=True)
    text = f"# FACT study run {name}: {RUNS[name][0]}\n" + to_toml(cfg)
    tomllib.loads(text)
    (rdir / "config.toml").write_text(text)
    exe = os.environ.get("PIPELINE_BIN") or str(
        Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release" / "pipeline")
    env = dict(os.environ, RAYON_NUM_THREADS="1")
    digest = hashlib.sha256(Path(exe).read_bytes()).hexdigest()[:16]
    (rdir / "binary.txt").write_text(f"{exe}\nsha256 {digest}\n")
    with open(rdir / "train.log", "a") as log:
        rc = subprocess.call([exe, "train-tokenizer", "--config", str(rdir / "config.toml"), "--no-progress"],
                             env=env, stdout=log, stderr=subprocess.STDOUT)
    if rc != 0:
        print(f"{name}: failed (rc {rc}), see {rdir / 'train.log'}", file=sys.stderr)
        return rc
    report = Path(cfg["out"]) / "train_report.json"
    (rdir / "train_report.json").write_bytes(report.read_bytes())
    print(f"{name}: done")
    return 0


def table():
    rows = []
    for name, (what, _) in RUNS.items():
        rep = RESULTS / name / "train_report.json"
        if not rep.exists():
            continue
        r = json.loads(rep.read_text())
        hist = r["validation"]["history"]
        curve = " / ".join(f"{v['mse_norm']:.4f}" for v in hist)
        last = r["validation"]["last"]
        rows.append((name, what, r["steps"], last["mse_norm"], curve, last["unique_codes"],
                     last["code_perplexity"], r["wall_s_total"]))
    out = ["| run | change | steps | val MSE (norm) | val curve (every 500; long runs every 1,000) | codes | ppl | wall s |",
           "|---|---|---|---|---|---|---|---|"]
    for n, w, st, m, c, u, p, ws in rows:
        out.append(f"| {n} | {w} | {st} | {m:.4f} | {c} | {u} | {p:.0f} | {ws:.0f} |")
    (RESULTS / "runs.md").write_text("\n".join(out) + "\n")
    print("\n".join(out))


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    cmd = sys.argv[1]
    if cmd == "list":
        for n, (w, o) in RUNS.items():
            print(f"{n:20s} {w}  {o}")
    elif cmd == "run":
        sys.exit(max([run(n) for n in sys.argv[2:]] or [0]))
    elif cmd == "table":
        table()
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main()
