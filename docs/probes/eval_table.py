"""Probe: one line per ``polysense eval`` output: strict F@0.05 / F@0.02 (no ICP), ICP F@0.05, RRA@15 (share of
view pairs whose relative rotation is within 15 degrees), mean rotation error of views 1.. against view 0, merged
Gaussian count and seconds per object, at each view count; then the paired change of strict F@0.05 against the
first file (mean +- standard error over objects) for every other file.

    python docs/probes/eval_table.py out/dev_shipped/eval.json out/dev_net/eval.json ...
"""

from __future__ import annotations

import json
import sys

import numpy as np


def _by_views(path: str) -> dict[int, list[dict]]:
    out: dict[int, list[dict]] = {}
    for r in json.load(open(path))["records"]:
        out.setdefault(int(r["views"]), []).append(r)
    return out


def _mean(xs) -> float:
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else float("nan")


def _strict(r: dict, key: str) -> float:
    return r["merged_strict"][key]


def _camera(r: dict, key: str) -> float | None:
    return (r.get("camera") or {}).get(key)


def main(paths: list[str]) -> None:
    runs = {p: _by_views(p) for p in paths}
    views = sorted(next(iter(runs.values())))
    multi = [n for n in views if n > 1]
    print(
        "| eval | strict F@0.05 | strict F@0.02 | ICP F@0.05 | RRA@15 (2+ views) | rot. error deg | merged count | s / object |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for p, rv in runs.items():
        cols = [
            " / ".join(f"{_mean([_strict(r, 'fscore@0.05') for r in rv[n]]):.3f}" for n in views),
            " / ".join(f"{_mean([_strict(r, 'fscore@0.02') for r in rv[n]]):.3f}" for n in views),
            " / ".join(f"{_mean([r['merged']['fscore@0.05'] for r in rv[n]]):.3f}" for n in views),
            " / ".join(f"{_mean([_camera(r, 'rra@15') for r in rv[n]]):.2f}" for n in multi),
            " / ".join(f"{_mean([_camera(r, 'rotation_error_deg_mean') for r in rv[n]]):.1f}" for n in multi),
            " / ".join(f"{_mean([r['count_merged'] for r in rv[n]]):.0f}" for n in views),
            " / ".join(f"{_mean([r['timings_s'].get('reconstruct_wall') for r in rv[n]]):.2f}" for n in views),
        ]
        print(f"| {p} | " + " | ".join(cols) + " |")
    base = runs[paths[0]]
    for p in paths[1:]:
        cells = []
        for n in views:
            a = {r["uid"]: _strict(r, "fscore@0.05") for r in base[n]}
            b = {r["uid"]: _strict(r, "fscore@0.05") for r in runs[p][n]}
            d = np.array([b[u] - a[u] for u in a if u in b])
            cells.append(f"{d.mean():+.3f} ± {d.std(ddof=1) / np.sqrt(len(d)):.3f}")
        print(f"{p} - {paths[0]}, strict F@0.05 at {' / '.join(map(str, views))} views: {' / '.join(cells)}")


if __name__ == "__main__":
    main(sys.argv[1:])
