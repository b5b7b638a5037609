#!/usr/bin/env bash
# The mixer over a 1M-conversation general VQA source: peak RSS and wall of
# `pipeline mix --stage 2` (102,400 samples) and `--plan-only`, counted and
# with stored counts, for this build and, with BEFORE=BIN, another one.
# The source: 1,000,000 synthetic text conversations (seeded word salad,
# 6-30 word questions, 10-60 word answers) in LLaVA JSON, through
# `pipeline ingest-vqa`; actions: bench/mix_scale_data.py's 1M-row codes.
#   bench/mix_scale_vqa.sh > results/mix-scale/vqa-1m.txt   (after bench/mix_scale.sh 1000000)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
bin="${PIPELINE_BIN:-$CARGO_TARGET_DIR/release/pipeline}"
work=out/mix-scale
mkdir -p "$work/vqa-src"
if [ ! -f "$work/vqa-1m/manifest.json" ]; then
  python3 - <<'PY'
import json, random
random.seed(0)
words = ("the robot picks up a red cup from the table and places it in the blue bin "
         "near the window while the arm moves slowly").split()
def sent(n): return " ".join(random.choice(words) for _ in range(n))
recs = [{"id": f"syn-{i}", "conversations": [
    {"from": "human", "value": sent(random.randint(6, 30)) + "?"},
    {"from": "gpt", "value": sent(random.randint(10, 60)) + "."}]} for i in range(1_000_000)]
json.dump(recs, open("out/mix-scale/vqa-src/general.json", "w"))
PY
  printf 'out = "vqa-1m"\ndata_root = "vqa-src"\n[[files]]\npath = "vqa-src/general.json"\nformat = "llava"\nsource = "synthetic"\ncategory = "general"\non_bad_record = "skip"\nembed_images = false\n' > "$work/vqa-1m.toml"
  "$bin" ingest-vqa --config "$work/vqa-1m.toml" > /dev/null
fi
[ -f "$work/codes-1000000/manifest.json" ] || python3 bench/mix_scale_data.py out/codes-demo "$work/codes-1000000" 1000000 > /dev/null
[ -f "$work/mix-1000000.toml" ] || { echo "run bench/mix_scale.sh 1000000 first (it writes $work/mix-1000000.toml)" >&2; exit 1; }
cfg="$work/mix-vqa.toml"
sed -e "s#path = \"$(realpath out/vqa-demo)\"#path = \"$(realpath "$work/vqa-1m")\"#" \
  -e "s#codes-[0-9]*\"#codes-1000000\"#" "$work/mix-1000000.toml" > "$cfg"
grep -q vqa-1m "$cfg"
echo "machine: $(nproc) cores; general VQA 1,000,000 rows, actions 1,007,020 rows; 1,600 steps x 64"
printf '%-28s %-18s %12s %10s\n' binary run peak_rss_mib wall_s
for b in "$bin" ${BEFORE:-}; do
  for run in plan-only mix; do
    extra=(); [ "$run" = plan-only ] && extra=(--plan-only)
    rm -rf "$work/out"
    /usr/bin/time -f "%M %e" -o "$work/time.txt" "$b" mix --stage 2 --config "$cfg" --out "$work/out" "${extra[@]}" > /dev/null 2>&1
    read -r kb secs < "$work/time.txt"
    printf '%-28s %-18s %12.1f %10.2f\n' "$(basename "$b")" "$run" "$(echo "$kb / 1024" | bc -l)" "$secs"
  done
done
"$bin" count-tokens --config "$cfg" > /dev/null
for run in plan-only mix; do
  extra=(); [ "$run" = plan-only ] && extra=(--plan-only)
  rm -rf "$work/out"
  /usr/bin/time -f "%M %e" -o "$work/time.txt" "$bin" mix --stage 2 --config "$cfg" --out "$work/out" "${extra[@]}" > /dev/null 2>&1
  read -r kb secs < "$work/time.txt"
  printf '%-28s %-18s %12.1f %10.2f\n' "$(basename "$bin")" "$run (stored)" "$(echo "$kb / 1024" | bc -l)" "$secs"
done
rm -rf "$work/out" "$work/vqa-1m/_tokens" "$work/codes-1000000/_tokens" out/embodied-g1/_tokens
