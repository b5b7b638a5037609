#!/usr/bin/env bash
# `pipeline query` on the demo's G1 chunks repeated REPEAT times (each shard
# listed under REPEAT names, 36k x REPEAT rows), two builds side by side,
# best of 3 per query: the cost of building the SQL engine at opt-level 1
# (Cargo.toml) against opt-level 3.
#   bench/query_bench.sh BIN_A BIN_B [REPEAT]   (default 10)
set -euo pipefail
cd "$(dirname "$0")/.."
a=$1 b=$2 rep=${3:-10}
src=out/demo-g1
[ -f $src/manifest.json ] || "$a" ingest --config configs/demo-g1.toml --out $src --no-progress
big=out/query-bench-x$rep
rm -rf "$big" && mkdir -p "$big"
python3 - "$src" "$big" "$rep" <<'PY'
import json, os, sys
src, big, rep = sys.argv[1], sys.argv[2], int(sys.argv[3])
m = json.load(open(os.path.join(src, "manifest.json")))
shards, off = [], 0
for r in range(rep):
    for s in m["shards"]:
        name = f"r{r:03d}-{s['file']}"
        os.symlink(os.path.abspath(os.path.join(src, s["file"])), os.path.join(big, name))
        shards.append(dict(s, file=name, row_offset=off))
        off += s["rows"]
m["shards"], m["total_rows"] = shards, off
json.dump(m, open(os.path.join(big, "manifest.json"), "w"))
PY
queries=(
  "SELECT embodiment, instruction, COUNT(*) AS chunks, COUNT(DISTINCT episode_index) AS episodes FROM data GROUP BY embodiment, instruction"
  "SELECT episode_index, COUNT(*) AS chunks, MAX(timestamp) AS last_t FROM data GROUP BY episode_index ORDER BY chunks DESC LIMIT 5"
  "SELECT episode_index, AVG(a) AS mean_action FROM (SELECT episode_index, UNNEST(actions) AS a FROM data) GROUP BY episode_index ORDER BY episode_index LIMIT 3"
)
best() {
  local bin=$1 q=$2 t best=999999
  for _ in 1 2 3; do
    t=$( { /usr/bin/time -f %e "$bin" query "$big" "$q" > /dev/null; } 2>&1 | tail -1)
    best=$(python3 -c "print(min($best, $t))")
  done
  echo "$best"
}
echo "rows: $(python3 -c "import json;print(json.load(open('$big/manifest.json'))['total_rows'])")"
printf '%-10s %-10s %-8s %s\n' A_s B_s B/A query
for q in "${queries[@]}"; do
  ta=$(best "$a" "$q"); tb=$(best "$b" "$q")
  printf '%-10s %-10s %-8s %s\n' "$ta" "$tb" "$(python3 -c "print(f'{$tb/$ta:.2f}')")" "${q:0:70}"
done
