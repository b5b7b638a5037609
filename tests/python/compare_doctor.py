"""Compares `pipeline validate --json` with lerobot-doctor's `check --json`
on the same LeRobot dataset, finding by finding where both have a check.

    compare_doctor.py OURS.json DOCTOR.json

lerobot-doctor reports text messages; the numbers are parsed from them:
missing video files per camera, abnormally long episodes, dimensions stuck
in more than 80% of the episodes (with their episode counts), and for each
of `action` / `observation.state` the dimension with the largest shift
between the first and last quarter of the episodes. Each must be what
`pipeline validate` found: the same counts, the same episodes, the same
dimensions, shifts within 0.05 standard deviations. Prints one JSON line
with what was compared; exits 1 on a difference.
"""
import json
import re
import sys

FIELD = {"action": "action", "observation.state": "state"}


def doctor_findings(d):
    out = {"videos": {}, "long": None, "stuck": {}, "shift": {}}
    for c in d["checks"]:
        for m in c["messages"]:
            t = m["message"]
            if g := re.match(r"(\S+): (\d+) video files missing", t):
                out["videos"][g[1]] = int(g[2])
            elif g := re.match(r"\d+ abnormally long episode\(s\) \(>3 std above mean\): \[([\d, ]+)\]", t):
                out["long"] = sorted(int(x) for x in g[1].split(","))
            elif g := re.match(r"(\S+)\[(\d+)\]: stuck/static in (\d+)/(\d+) episodes", t):
                out["stuck"][f"{FIELD[g[1]]}[{g[2]}]"] = int(g[3])
            elif g := re.match(r"(\S+): distribution shift detected .*\(dim (\d+): ([\d.]+) std shift\)", t):
                out["shift"][FIELD[g[1]]] = (int(g[2]), float(g[3]))
    return out


def ours_findings(r):
    out = {"videos": {}, "long": None, "stuck": {}, "shift": {}}
    for f in r["findings"]:
        if f["check"] == "videos":
            out["videos"][f["message"].split(":")[0]] = len(f["episodes"])
        elif f["check"] == "episodes" and "longer than the mean" in f["message"]:
            out["long"] = sorted(f["episodes"])
        elif f["check"] == "stuck":
            out["stuck"][f["dimension"]] = len(f["episodes"])
        elif f["check"] == "shift":
            field, dim = re.match(r"(\w+)\[(\d+)\]", f["dimension"]).groups()
            shift = float(re.search(r"([\d.]+) standard deviations", f["message"])[1])
            best = out["shift"].get(field)
            if best is None or shift > best[1]:
                out["shift"][field] = (int(dim), shift)
    return out


def main():
    ours = ours_findings(json.load(open(sys.argv[1])))
    doc = doctor_findings(json.load(open(sys.argv[2])))
    assert doc["videos"] and ours["videos"] == doc["videos"], (ours["videos"], doc["videos"])
    assert ours["long"] == doc["long"], (ours["long"], doc["long"])
    assert doc["stuck"] and ours["stuck"] == doc["stuck"], (ours["stuck"], doc["stuck"])
    assert set(ours["shift"]) == set(doc["shift"]), (ours["shift"], doc["shift"])
    for field, (dim, shift) in doc["shift"].items():
        o = ours["shift"][field]
        assert o[0] == dim and abs(o[1] - shift) <= 0.05, (field, o, (dim, shift))
    print(json.dumps({"compared": doc}))


if __name__ == "__main__":
    main()
