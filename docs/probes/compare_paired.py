"""Probe: per-object paired change of strict F@0.05 between two ``polysense compare`` runs on the same objects
and views, per method and view count (mean +- standard error), e.g. two checkpoints' ``polysense`` and
``polysense-oracle`` rows (docs/eval_test5/PROTOCOL.md's addendum).

    python docs/probes/compare_paired.py docs/eval_test5/compare_shipped/compare.json docs/eval_test5/compare_shared/compare.json
"""

from __future__ import annotations

import json
import sys

import numpy as np


def scores(path: str) -> dict[tuple[str, str, int], float]:
    return {
        (r["method"], r["uid"], int(r["views"])): r["strict"]["fscore@0.05"]
        for r in json.load(open(path))["records"]
        if r.get("strict")
    }


def main(before: str, after: str) -> None:
    a, b = scores(before), scores(after)
    for method in sorted({k[0] for k in a} & {k[0] for k in b}):
        cells = []
        for n in sorted({k[2] for k in a if k[0] == method}):
            d = np.array([b[k] - a[k] for k in a if k[0] == method and k[2] == n and k in b])
            cells.append(f"{n}: {d.mean():+.3f} ± {d.std(ddof=1) / np.sqrt(len(d)):.3f} ({len(d)} objects)")
        print(f"{method}: " + " / ".join(cells))


if __name__ == "__main__":
    main(*sys.argv[1:3])
