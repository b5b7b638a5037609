#!/usr/bin/env bash
# `pipeline validate` against lerobot-doctor (`check`, all checks) on the
# same LeRobot dataset, in one run, best of 3 wall-clock each, and the ratio.
# Both read every episode's actions and state and open the videos that
# exist: lerobot-doctor probes each and decodes its first frame;
# `pipeline validate` (default `--decode-videos sample`) counts each file's
# frames and decodes the first and last frame the episodes show. The
# `--decode-videos none` line (header and frame count only) is for scale.
#   bench/validate_bench.sh [DATASET] > results/validate/bench.txt
#   (default: data/lerobot-v21-unitree-g1, 100 episodes)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
bin="${PIPELINE_BIN:-$CARGO_TARGET_DIR/release/pipeline}"
ds=$(realpath "${1:-data/lerobot-v21-unitree-g1}")
tmp=$(mktemp -d)
cat > "$tmp/cfg.toml" <<TOML
[[sources]]
name = "bench"
type = "lerobot"
path = "$ds"
embodiment = "unitree_g1_inspire"
slots.action = ["left_arm.0-6", "right_arm.0-6", "left_hand.0-5", "right_hand.0-5"]
TOML
best() {
  local b=1e9
  for _ in 1 2 3; do
    local t0 t1
    t0=$(date +%s.%N)
    "$@" > /dev/null 2>&1 || true
    t1=$(date +%s.%N)
    b=$(python3 -c "print(f'{min($b, $t1 - $t0):.3f}')")
  done
  echo "$b"
}
ours=$(best "$bin" validate --config "$tmp/cfg.toml")
none=$(best "$bin" validate --config "$tmp/cfg.toml" --decode-videos none)
doc=$(best "$PIPELINE_PYTHON" -m lerobot_doctor.cli check "$ds" --json)
echo "dataset: $ds ($(nproc) cores; $(uname -m))"
echo "pipeline validate:        ${ours} s (best of 3)"
echo "  --decode-videos none:   ${none} s (best of 3)"
echo "lerobot-doctor check:     ${doc} s (best of 3, lerobot-doctor $("$PIPELINE_PYTHON" -c 'import lerobot_doctor; print(lerobot_doctor.__version__)'))"
python3 -c "print(f'ratio (lerobot-doctor / pipeline validate): {$doc / $ours:.1f}x')"
rm -rf "$tmp"
