#!/usr/bin/env python3
"""How many walks of two trajectory files visit the same viewpoints, step for step.

Usage: same-trajectories.py A.json B.json
  A.json, B.json: R2R submission format (`vln-train eval --out`, `vln-client replay --out`)

Prints how many of A's episodes (by instr_id) walk exactly the viewpoints of B's, and lists the
first few instr_ids that differ or that B lacks.
"""
import json
import sys


def walks(path):
    """instr_id -> the viewpoints of its trajectory, in order."""
    with open(path) as f:
        return {e["instr_id"]: [step[0] for step in e["trajectory"]] for e in json.load(f)}


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    a, b = walks(sys.argv[1]), walks(sys.argv[2])
    differ = [k for k in a if a[k] != b.get(k)]
    print(f"{len(a) - len(differ)} of {len(a)} trajectories the same ({len(b)} in the second file)")
    if differ:
        print("differ:", ", ".join(str(k) for k in differ[:10]))


if __name__ == "__main__":
    main()
