#!/usr/bin/env python3
"""Paired differences (B - A) of two `vln-train eval --scores` files over the same episodes.

Usage: paired-scores.py A.jsonl B.jsonl
For SR and SPL, prints both means, the mean per-episode difference with its standard error
(sample standard deviation of the differences over sqrt(n)), and how many episodes' success
changed. Use it where `vln-train compare` does not apply: one model walked on two data sources
(a split on the world's own features and on a recapture, for instance).
"""
import json
import math
import sys


def load(path):
    return [json.loads(line) for line in open(path) if line.strip()]


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    a, b = load(sys.argv[1]), load(sys.argv[2])
    if [x["instr_id"] for x in a] != [x["instr_id"] for x in b]:
        sys.exit("the two files do not hold the same episodes in the same order")
    n = len(a)
    if n < 2:
        sys.exit("need at least two episodes")
    for metric in ("sr", "spl"):
        d = [y[metric] - x[metric] for x, y in zip(a, b)]
        mean = sum(d) / n
        sd = math.sqrt(sum((v - mean) ** 2 for v in d) / (n - 1))
        ma = sum(x[metric] for x in a) / n
        mb = sum(y[metric] for y in b) / n
        print(f"{metric.upper():<4} A {ma:.3f}  B {mb:.3f}  B - A {mean:+.4f} +- {sd / math.sqrt(n):.4f}")
    changed = sum(1 for x, y in zip(a, b) if x["sr"] != y["sr"])
    print(f"episodes whose success changed: {changed} of {n}")


if __name__ == "__main__":
    main()
