#!/usr/bin/env python3
"""How far greedy walks follow the reference paths, decision by decision.

Usage: path-agreement.py TRAJECTORIES.json R2R_SPLIT.json
  TRAJECTORIES.json: R2R submission format (`vln-train eval --out`), instr_id "<path_id>_<k>"
  R2R_SPLIT.json:    the split's episodes (e.g. .cache/benchmark/R2R_val_unseen.json)

Prints, over the episodes of the trajectory file: the share whose first move is the reference
path's first hop, the share of decisions taken on the reference path (from the start until
the walk first leaves it) that pick the reference's next viewpoint (or STOP at its end), and
the share of walks that are exactly the reference path.
"""
import json
import sys


def viewpoints(trajectory):
    """The visited viewpoints, turns in place removed."""
    out = []
    for vp, _heading, _elevation in trajectory:
        if not out or out[-1] != vp:
            out.append(vp)
    return out


def main(traj_file, split_file):
    reference = {}
    for ep in json.load(open(split_file)):
        for k in range(len(ep["instructions"])):
            reference[f"{ep['path_id']}_{k}"] = ep["path"]
    n = first = exact = decisions = right = 0
    for entry in json.load(open(traj_file)):
        ref = reference.get(entry["instr_id"])
        if ref is None:
            continue
        walk = viewpoints(entry["trajectory"])
        n += 1
        first += len(walk) > 1 and walk[1] == ref[1]
        exact += walk == ref
        for i, vp in enumerate(ref):
            if i >= len(walk) or walk[i] != vp:
                break
            decisions += 1
            want = ref[i + 1] if i + 1 < len(ref) else "STOP"
            took = walk[i + 1] if i + 1 < len(walk) else "STOP"
            right += want == took
    if n == 0:
        sys.exit(f"no episode of {traj_file} is in {split_file}")
    print(
        f"episodes {n}  first hop right {first / n:.3f}  "
        f"right decisions on the reference path {right / decisions:.3f} ({decisions})  "
        f"exact path {exact / n:.3f}"
    )


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
