"""Probe: per-object paired change of the merged output's strict F@0.05 and F@0.02 between two ``polysense eval``
runs on the same objects (mean +- standard error per view count), e.g. a placement variant against the shipped
reconstruction (note 0020).

    python docs/probes/eval_paired.py out/dev_ref/eval.json out/oracle7/eval.json
"""

from __future__ import annotations

import json
import sys

import numpy as np


def records(path: str) -> dict[tuple[str, int], dict]:
    return {(r["uid"], int(r["views"])): r for r in json.load(open(path))["records"]}


def main(before: str, after: str) -> None:
    a, b = records(before), records(after)
    for n in sorted({k[1] for k in b}):
        keys = [k for k in b if k[1] == n and k in a]
        for score in ("fscore@0.05", "fscore@0.02"):
            x = np.array([a[k]["merged_strict"][score] for k in keys])
            y = np.array([b[k]["merged_strict"][score] for k in keys])
            d = y - x
            se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
            print(f"{n} views {score}: {x.mean():.3f} -> {y.mean():.3f}, {d.mean():+.3f} ± {se:.3f} ({len(d)} objects)")


if __name__ == "__main__":
    main(*sys.argv[1:3])
