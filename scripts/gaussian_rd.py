"""The Gaussian rate-distortion reference at each shipped PCA+PQ model's bit
budget, from the training spectrum its pq.json records.

D(R) by reverse water-filling: components with variance above the water
level theta are coded to distortion theta, the rest are dropped, and
sum(max(0, log2(var / theta) / 2)) = R bits. The MSE per value is
sum(min(theta, var)) / D over the chunk's D active values. It is what an
ideal code reaches on Gaussian data with this covariance; Gaussian data is
the hardest for a given covariance, so real trajectories can be coded below
it: a reference, not a floor. pq.json holds the top P variances
(descending) and the trace; every other axis has at most the last kept
variance, so when the water level is above it those axes are all dropped
and the number is exact (the script refuses otherwise).

    gaussian_rd.py MODEL_DIR...
"""
import json
import math
import os
import sys


def water_fill(var, bits):
    lo, hi = 1e-30, max(var)
    for _ in range(200):
        theta = math.sqrt(lo * hi)
        rate = sum(max(0.0, 0.5 * math.log2(v / theta)) for v in var)
        lo, hi = (theta, hi) if rate > bits else (lo, theta)
    return theta


def main():
    print("| model | bits | D | Gaussian D(R), MSE per value | water level | last kept variance |")
    print("|---|---|---|---|---|---|")
    for d in sys.argv[1:]:
        m = json.load(open(os.path.join(d, "pq.json")))
        lay, cfg = m["layout"], m["config"]
        dims = lay["horizon"] * len(lay["active_slots"])
        var = m["variances"]
        rest = m["total_variance"] - sum(var)
        bits = cfg["tokens"] * math.log2(cfg["codebook"])
        theta = water_fill(var, bits)
        assert theta >= var[-1], f"{d}: unrecorded axes may lie above the water level {theta}"
        mse = (sum(min(theta, v) for v in var) + rest) / dims
        print(f"| {os.path.basename(d.rstrip('/'))} | {bits:.0f} | {dims} | {mse:.2e} | {theta:.2e} | {var[-1]:.2e} |")


if __name__ == "__main__":
    main()
