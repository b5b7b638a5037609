#!/usr/bin/env bash
# The mixer at corpus size: peak RSS and wall time of `pipeline mix --stage 2`
# (a 102,400-sample stream: 1,600 steps of 64) and of `--plan-only`, with
# token counts counted by the mix and then stored by `count-tokens`, over an
# action-code source of 1M, 10M and 100M rows (bench/mix_scale_data.py: the
# demo's real codes listed again and again) beside the demo's general and
# embodied VQA, estimated token counts, weights by tokens.
#   bench/mix_scale.sh [SIZES...] > results/mix-scale/scale.txt
#   (default: 1000000 10000000 100000000; needs out/codes-demo, out/vqa-demo,
#    out/embodied-g1 from scripts/demo.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
bin="${PIPELINE_BIN:-$CARGO_TARGET_DIR/release/pipeline}"
sizes=("${@:-1000000 10000000 100000000}")
work=out/mix-scale
mkdir -p "$work"
echo "machine: $(nproc) cores, $(uname -m); stream 1,600 steps x 64 samples"
printf '%-10s %-18s %12s %10s\n' rows run peak_rss_mib wall_s
for n in ${sizes[@]}; do
  src="$work/codes-$n"
  [ -f "$src/manifest.json" ] || python3 bench/mix_scale_data.py out/codes-demo "$src" "$n" > /dev/null
  cfg="$work/mix-$n.toml"
  cat > "$cfg" <<TOML
seed = 0
global_batch = 64
steps_per_unit = 200
[tokens]
action_offset = 151669
action_count = 4096
render_text = true
[[sources]]
id = "general_vqa"
path = "$(realpath out/vqa-demo)"
[[sources]]
id = "embodied_vqa"
path = "$(realpath out/embodied-g1)"
[[sources]]
id = "actions"
path = "$(realpath "$src")"
[[stage]]
id = 2
name = "pretrain"
steps = 1600
weight_by = "tokens"
[[stage.sources]]
source = "general_vqa"
weight = 0.3
[[stage.sources]]
source = "embodied_vqa"
weight = 0.2
[[stage.sources]]
source = "actions"
weight = 0.5
TOML
  rm -rf "$src/_tokens" "$work"/codes-demo-tokens
  measure() { # RUN-NAME ARGS...
    local name=$1; shift
    /usr/bin/time -f "%M %e" -o "$work/time.txt" "$bin" "$@" > /dev/null 2> "$work/log-$n-$name.txt" || {
      echo "$name failed: $(tail -3 "$work/log-$n-$name.txt")"; return; }
    read -r kb secs < "$work/time.txt"
    printf '%-10s %-18s %12.1f %10.2f\n' "$n" "$name" "$(echo "$kb / 1024" | bc -l)" "$secs"
  }
  for run in plan-only mix; do
    extra=()
    [ "$run" = plan-only ] && extra=(--plan-only)
    rm -rf "$work/out"
    measure "$run" mix --stage 2 --config "$cfg" --out "$work/out" "${extra[@]}"
  done
  # Counted once and stored (`pipeline count-tokens`, where the binary has
  # it), then read by the same two runs.
  if "$bin" count-tokens --help > /dev/null 2>&1; then
    measure count-tokens count-tokens --config "$cfg"
    for run in plan-only mix; do
      extra=()
      [ "$run" = plan-only ] && extra=(--plan-only)
      rm -rf "$work/out"
      measure "$run (stored)" mix --stage 2 --config "$cfg" --out "$work/out" "${extra[@]}"
    done
    rm -rf "$src/_tokens"
  fi
  rm -rf "$work/out"
done
# The stored counts of the demo sources are left out of the repository's
# out/: the VQA datasets' _tokens/ are removed too.
rm -rf out/vqa-demo/_tokens out/embodied-g1/_tokens
