#!/usr/bin/env python3
"""SR by path length (hops) from `vln-train eval --scores FILE` and the split's R2R file.

Usage: sr-by-hops.py SCORES.jsonl R2R_split.json [WEIGHTS_SCORES.jsonl WEIGHTS_R2R.json]
With the optional pair, also prints SR weighted to that other split's mix of path lengths.
"""
import collections
import json
import sys


def by_hops(scores_path, r2r_path):
    hops = {}
    for ep in json.load(open(r2r_path)):
        for k in range(len(ep["instructions"])):
            hops[f"{ep['path_id']}_{k}"] = len(ep["path"]) - 1
    out = collections.defaultdict(list)
    for line in open(scores_path):
        s = json.loads(line)
        out[hops[s["instr_id"]]].append(s["sr"])
    return out


def main():
    if len(sys.argv) not in (3, 5):
        sys.exit(__doc__)
    a = by_hops(sys.argv[1], sys.argv[2])
    print("| hops | episodes | SR |\n|---:|---:|---:|")
    for h in sorted(a):
        print(f"| {h} | {len(a[h])} | {sum(a[h]) / len(a[h]):.3f} |")
    if len(sys.argv) == 5:
        w = by_hops(sys.argv[3], sys.argv[4])
        n = sum(len(v) for v in w.values())
        sr = sum(len(w[h]) / n * sum(a[h]) / len(a[h]) for h in w if a.get(h))
        print(f"SR weighted to the other split's path lengths: {sr:.3f}")


if __name__ == "__main__":
    main()
