"""Summary of a `cargo build --timings` report: wall time, CPU seconds per
crate (the 25 largest), and the share of the polars family.

    build_timings.py target/cargo-timings/cargo-timing-*.html
"""
import json
import re
import sys


def main():
    html = open(sys.argv[1]).read()
    units = json.loads(re.search(r"const UNIT_DATA = (\[.*?\]);\n", html, re.S).group(1))
    total = sum(u["duration"] for u in units)
    wall = max(u["start"] + u["duration"] for u in units)
    by_crate = {}
    for u in units:
        by_crate[u["name"]] = by_crate.get(u["name"], 0.0) + u["duration"]
    print(f"units: {len(units)}, wall {wall / 60:.1f} min, CPU {total / 60:.1f} min")
    fam = sum(d for n, d in by_crate.items() if n.startswith("polars") or n == "sqlparser")
    print(f"polars-* + sqlparser: {fam:.0f} s CPU ({100 * fam / total:.0f}%)")
    print()
    print("| crate | CPU s | share |")
    print("|---|---|---|")
    for name, d in sorted(by_crate.items(), key=lambda x: -x[1])[:25]:
        print(f"| {name} | {d:.0f} | {100 * d / total:.1f}% |")


if __name__ == "__main__":
    main()
