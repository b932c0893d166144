#!/usr/bin/env python3
"""SR by where a split's paths come from, and SR's standard error by house.

Usage: sr-by-origin.py SCORES.jsonl R2R_split.json [COUNTING_SHARE]

SCORES.jsonl is `vln-train eval --scores FILE`'s output, R2R_split.json the split's file. The
generator plans each split's paths in this order (vln_env::benchmark::plan_split): first the
counting paths (sampled, the COUNTING_SHARE of the split, default 0.25), then real R2R paths
(ids below 1 000 000), then sampled ones; sampled and counting ids are numbered from the
split's first generated id up. Counting paths are made the same way in every split, so
their SR compares houses at one path distribution. The house-clustered standard error treats
each scan (a re-laid house counted by its base scan) as one draw: the figure for "another set
of houses of the same kind".
"""
import collections
import json
import math
import sys


def main():
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    share = float(sys.argv[3]) if len(sys.argv) == 4 else 0.25
    paths = json.load(open(sys.argv[2]))
    generated = sorted(p["path_id"] for p in paths if p["path_id"] >= 1_000_000)
    counting = round(share * len(paths))
    first = generated[0] if generated else None
    origin, scan = {}, {}
    for p in paths:
        pid = p["path_id"]
        kind = "real R2R" if pid < 1_000_000 else (
            "counting" if pid < first + counting else "sampled")
        for k in range(len(p["instructions"])):
            origin[f"{pid}_{k}"] = kind
            scan[f"{pid}_{k}"] = p["scan"].split("~")[0]
    rows = [json.loads(line) for line in open(sys.argv[1])]
    by = collections.defaultdict(list)
    for r in rows:
        by[origin[r["instr_id"]]].append(r["sr"])
    print("| paths | episodes | SR | standard error |\n|---|---:|---:|---:|")
    for kind in ("counting", "real R2R", "sampled"):
        v = by.get(kind)
        if v:
            p = sum(v) / len(v)
            print(f"| {kind} | {len(v)} | {p:.3f} | {math.sqrt(p * (1 - p) / len(v)):.3f} |")
    n = len(rows)
    p = sum(r["sr"] for r in rows) / n
    houses = collections.defaultdict(list)
    for r in rows:
        houses[scan[r["instr_id"]]].append(r["sr"])
    clustered = math.sqrt(sum((sum(v) - len(v) * p) ** 2 for v in houses.values())) / n
    print(f"\nall {n}: SR {p:.3f}, standard error {math.sqrt(p * (1 - p) / n):.3f} by episode, "
          f"{clustered:.3f} by house ({len(houses)} houses)")


if __name__ == "__main__":
    main()
