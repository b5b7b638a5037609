"""The PCA+PQ study table from the eval JSONs scripts/pq_study.sh wrote.

    pq_table.py RESULTS_DIR > RESULTS_DIR/STUDY-TABLE.md
"""
import glob
import json
import os
import sys


def main():
    res = sys.argv[1]
    rows = []
    for path in sorted(glob.glob(os.path.join(res, "*.json"))):
        name, split = os.path.basename(path)[:-5].rsplit(".", 1)
        r = json.load(open(path))["result"]
        model = os.path.join("models" if name.startswith("pq-g1") else "out/pq-study", name, "pq.json")
        cfg = json.load(open(model))["config"]
        e = r["error"]
        rows.append((split, name, cfg, r, e))
    print("| run | split | L x K | axes | deal | iters | bits | MSE mean | median | decoded | 1-token corruption decoded |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for split, name, cfg, r, e in sorted(rows, key=lambda x: (x[0] != "val", x[1])):
        print(
            f"| {name} | {split} | {cfg.get('tokens')} x {cfg.get('codebook')} | {cfg.get('coefficients') or 8 * cfg.get('tokens', 0)} "
            f"| {cfg.get('deal')} | {cfg.get('iterations')} | {r['bits_per_chunk']:.0f} | {e['mse_norm_mean']:.3e} | {e['mse_norm_median']:.3e} "
            f"| {100 * (1 - r['decode_failure_rate']):.1f}% | {100 * r['robustness']['decoded_fraction']:.1f}% |"
        )


if __name__ == "__main__":
    main()
