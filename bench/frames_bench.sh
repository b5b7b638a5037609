#!/usr/bin/env bash
# `pipeline frames` vs ffmpeg alone on the same videos: every frame of the
# two published G1 head-camera videos (episodes 1 and 2), scaled to fit
# 448 px and written as JPEG (q 3), by the pipeline (1 and 2 workers, from a
# chunk dataset that references every frame) and by one ffmpeg run per
# video writing JPEG files. Prints frames/s and the ratio.
#   bench/frames_bench.sh
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release --locked -q --bin pipeline
bin="$CARGO_TARGET_DIR/release/pipeline"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
sed -e "s|\"../data/|\"$PWD/data/|" \
    -e 's|embodiment = "unitree_g1_inspire"|embodiment = "unitree_g1_inspire"\nepisodes = [1, 2]|' \
    configs/demo-g1.toml > "$work/g1.toml"
"$bin" ingest --config "$work/g1.toml" --out "$work/chunks" --no-progress >/dev/null
root=data/lerobot-v21-unitree-g1
t() { local s; s=$(date +%s.%N); "$@" >/dev/null 2>&1; echo "$(date +%s.%N) - $s" | bc -l; }
ff() {
  for ep in 1 2; do
    mkdir -p "$work/ff$ep"
    "$PIPELINE_FFMPEG" -v error -nostdin -i "$root/videos/chunk-000/observation.images.cam_high/episode_00000$ep.mp4" \
      -vf "scale='min(448,iw)':'min(448,ih)':force_original_aspect_ratio=decrease" -q:v 3 "$work/ff$ep/%06d.jpg"
  done
}
ffs=$(t ff)
n=$(ls "$work"/ff1 "$work"/ff2 | grep -c jpg)
p1=$(t "$bin" frames --from "$work/chunks" --video-root "$root" --out "$work/img1" --workers 1 --no-progress)
p2=$(t "$bin" frames --from "$work/chunks" --video-root "$root" --out "$work/img2" --workers 2 --no-progress)
rows=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['attrs']['images'])" "$work/img2/manifest.json")
printf '%-34s %7s %9s %10s\n' path frames seconds frames/s
printf '%-34s %7d %9.2f %10.0f\n' "ffmpeg alone (one run per video)" "$n" "$ffs" "$(echo "$n / $ffs" | bc -l)"
for r in "1:$p1" "2:$p2"; do
  w=${r%%:*} s=${r#*:}
  printf '%-34s %7d %9.2f %10.0f  %.2fx\n' "pipeline frames, $w worker(s)" "$rows" "$s" \
    "$(echo "$rows / $s" | bc -l)" "$(echo "($rows / $s) / ($n / $ffs)" | bc -l)"
done
