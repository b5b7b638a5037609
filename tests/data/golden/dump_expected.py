"""Write the expected content of a golden dataset, read with pyarrow only."""
import json
import sys

import pyarrow as pa
import pyarrow.parquet as pq

ds = sys.argv[1]
m = json.load(open(f"{ds}/manifest.json"))
t = pa.concat_tables([pq.read_table(f"{ds}/{s['file']}") for s in m["shards"]])
rows = t.to_pylist()
full = {i: rows[i] for i in (0, len(rows) // 2, len(rows) - 1)}
print(json.dumps({
    "total_rows": t.num_rows,
    "shards": len(m["shards"]),
    "keys": [[r["episode_index"], r["start_frame"]] for r in rows],
    "rows": {str(i): {k: r[k] for k in ("start_frame", "timestamp", "actions", "action_valid", "state", "instruction", "video")}
             for i, r in full.items()},
}, indent=1))
