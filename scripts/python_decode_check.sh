#!/usr/bin/env bash
# The numpy FACT decoder (python/vla_stream/fact.py) against `pipeline
# decode` on a shipped checkpoint: two real G1 episodes ingested, tokenized
# with the model, decoded with noise (seed 3) and from the mean, each
# checked by tests/python/check_decode.py. Prints one JSON line per decode.
#   scripts/python_decode_check.sh [MODEL]   (default models/fact-g1-L16)
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release --locked -q --bin pipeline
bin="$CARGO_TARGET_DIR/release/pipeline"
model="${1:-models/fact-g1-L16}"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
sed -e "s|\"../data/|\"$PWD/data/|" \
    -e 's|embodiment = "unitree_g1_inspire"|embodiment = "unitree_g1_inspire"\nmax_episodes = 2|' \
    configs/demo-g1.toml > "$work/g1.toml"
"$bin" ingest --config "$work/g1.toml" --out "$work/chunks" --no-progress >/dev/null 2>&1
"$bin" tokenize --model "$model" --data "$work/chunks" --out "$work/codes" --no-progress >/dev/null 2>&1
for decode in "noise:--noise noise --seed 3" "mean:"; do
  name=${decode%%:*} args=${decode#*:}
  # shellcheck disable=SC2086
  "$bin" decode --model "$model" --codes "$work/codes" --out "$work/dec-$name" $args --no-progress >/dev/null 2>&1
  echo "$name: $("$PIPELINE_PYTHON" tests/python/check_decode.py "$model" "$work/codes" "$work/dec-$name")"
done
