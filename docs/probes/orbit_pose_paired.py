"""Probe: the paired per-object change in RRA@15 between two ``polysense eval-pose`` runs on the same dataset
(the second minus the first), with its standard error over objects, per view count.

    python docs/probes/orbit_pose_paired.py docs/eval_test7/pose_stage1 docs/eval_test7/pose_stage2
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def per_object(folder: str) -> dict[tuple[str, int], float]:
    d = json.loads((Path(folder) / "orbit_pose_eval.json").read_text())
    return {(o["uid"], int(o["views"])): float(o["rra@15"]) for o in d["objects"]}


def main() -> None:
    a, b = per_object(sys.argv[1]), per_object(sys.argv[2])
    if set(a) != set(b):
        raise SystemExit(f"{sys.argv[1]} and {sys.argv[2]} do not hold the same objects and view counts")
    print(f"RRA@15, {sys.argv[2]} minus {sys.argv[1]} (paired over objects)")
    print("| views | objects | first | second | change | SE |")
    print("|---:|---:|---:|---:|---:|---:|")
    for v in sorted({k[1] for k in a}):
        keys = sorted(k for k in a if k[1] == v)
        x, y = np.array([a[k] for k in keys]), np.array([b[k] for k in keys])
        d = y - x
        se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
        print(f"| {v} | {len(d)} | {x.mean():.3f} | {y.mean():.3f} | {d.mean():+.3f} | {se:.3f} |")


if __name__ == "__main__":
    main()
