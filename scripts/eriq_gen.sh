#!/usr/bin/env bash
# Multiple-choice reasoning questions (`pipeline make-eriq`) on the bundled
# chunk datasets and the AgiBot fixture: counts per generator and answer,
# and the `pipeline eval eriq` scores of oracle, constant and shuffled
# predictions on each held-out set. Writes results/eriq-gen/.
#   scripts/eriq_gen.sh
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release --locked -q --bin pipeline
bin="$CARGO_TARGET_DIR/release/pipeline"
res=results/eriq-gen
work=out/eriq-gen
mkdir -p "$res" "$work"
[ -f out/fixtures/hdf5/DONE ] || "$PIPELINE_PYTHON" tests/fixtures/make_hdf5_fixtures.py out/fixtures/hdf5
: > "$res/counts.txt"
for spec in demo-g1:demo-g1.toml so101:so101.toml rlds-bridge:rlds-bridge.toml agibot-fixture:agibot-fixture.toml; do
  name=${spec%%:*}; cfg=${spec#*:}
  rm -rf "$work/$name-chunks" "$work/$name"
  "$bin" ingest --config "configs/$cfg" --out "$work/$name-chunks" --no-progress >/dev/null
  camera=()
  # The fixture's AgiBot sources with their calibration: trajectory questions.
  [ "$name" = agibot-fixture ] && camera=(--camera head_color
    --camera-params agibot_beta=out/fixtures/hdf5/agibot-beta
    --camera-params agibot_aligned=out/fixtures/hdf5/agibot-aligned
    --camera-params agibot_sparse=out/fixtures/hdf5/agibot-sparse)
  { echo "## $name ($cfg)"; "$bin" make-eriq --chunks "$work/$name-chunks" --out "$work/$name" "${camera[@]}"; echo; } \
    | tee -a "$res/counts.txt"
  cp "$work/$name/report.json" "$res/$name-report.json"
done
"$PIPELINE_PYTHON" - "$bin" "$work" "$res" <<'PY'
import json, random, subprocess, sys
from pathlib import Path
bin, work, res = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
rows = ["| dataset | questions | oracle | constant A | constant Yes | shuffled |", "|---|---|---|---|---|---|"]
for name in ["demo-g1", "so101", "rlds-bridge", "agibot-fixture"]:
    d = work / name / "eriq"
    truth = [(q["id"], q["gt_answer"]) for f in sorted(d.glob("*.json")) for q in json.loads(f.read_text())]
    shuffled = [a for _, a in truth]
    random.Random(0).shuffle(shuffled)
    cells = []
    for label, preds in [("oracle", [a for _, a in truth]), ("A", ["A"] * len(truth)),
                         ("Yes", ["Yes"] * len(truth)), ("shuffled", shuffled)]:
        p = work / f"{name}-{label}.json"
        p.write_text(json.dumps([{"id": i, "prediction": x} for (i, _), x in zip(truth, preds)]))
        out = work / f"{name}-{label}-score.json"
        subprocess.run([bin, "eval", "eriq", "--benchmark", str(d / "subtasks.yaml"), "--predictions", str(p),
                        "--json", str(out)], check=True, stdout=subprocess.DEVNULL)
        o = json.loads(out.read_text())["overall"]
        cells.append(f"{o['correct']} / {o['total']} ({100 * o['correct'] / o['total']:.1f}%)")
    rows.append(f"| {name} | {len(truth)} | " + " | ".join(cells) + " |")
(res / "scores.md").write_text("\n".join(rows) + "\n")
print("\n".join(rows))
PY
