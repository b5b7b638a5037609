#!/usr/bin/env bash
# Two (or more) pipeline binaries on one ingest config, side by side: best
# of three wall times, peak RSS, and the output shards' xxh3 (which must be
# the same for every binary).
#   bench/ab_ingest.sh CONFIG NAME=BIN [NAME=BIN ...]
set -euo pipefail
cfg=$1; shift
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
printf '%-10s %8s %10s  %s\n' binary seconds "peak MiB" "shards xxh3"
for nb in "$@"; do
  name=${nb%%=*} bin=${nb#*=}
  best=""
  for _ in 1 2 3; do
    rm -rf "$tmp/out"
    /usr/bin/time -f "%e %M" -o "$tmp/t" "$bin" ingest --config "$cfg" --out "$tmp/out" --no-progress >/dev/null 2>&1
    read -r s kb < "$tmp/t"
    if [ -z "$best" ] || awk "BEGIN{exit !($s < $best)}"; then best=$s; rss=$kb; fi
  done
  sums=$(python3 -c "import json,sys; print(','.join(s['xxh3'] for s in json.load(open(sys.argv[1]))['shards']))" "$tmp/out/manifest.json")
  printf '%-10s %8.2f %10.1f  %s\n' "$name" "$best" "$(echo "$rss / 1024" | bc -l)" "$sums"
done
