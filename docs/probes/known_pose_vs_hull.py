"""Probe: a known-pose ``polysense eval --oracle-poses`` run against ``polysense compare --methods hull-gt`` on the
same objects and views, paired per object: the mean difference of strict F@0.05 and F@0.02 at 4 and 8 views
with its standard error over objects; uids after the two files are left out (e.g. an object whose masks fail).

    python docs/probes/known_pose_vs_hull.py docs/eval_test8/eval_oracle/eval.json docs/eval_test8/compare_hull/compare.json
    python docs/probes/known_pose_vs_hull.py docs/eval_test10/eval_oracle_shipped/eval.json \
        docs/eval_test10/compare_hull/compare.json proc-rock-00010
"""

from __future__ import annotations

import json
import sys

import numpy as np


def main(eval_json: str, compare_json: str, *left_out: str) -> None:
    runs = [r for r in json.load(open(eval_json))["records"] if r["uid"] not in left_out]
    hull = {
        (r["uid"], int(r["views"])): r["strict"]
        for r in json.load(open(compare_json))["records"]
        if r["method"] == "hull-gt" and r.get("strict")
    }
    print("| views | strict F | polysense | hull-gt | paired difference |")
    print("|---:|---|---:|---:|---:|")
    for n in (4, 8):
        for tau in ("0.05", "0.02"):
            pairs = [
                (r["merged_strict"][f"fscore@{tau}"], hull[(r["uid"], n)][f"fscore@{tau}"])
                for r in runs
                if int(r["views"]) == n and (r["uid"], n) in hull
            ]
            a, b = np.array(pairs).T
            d = a - b
            se = d.std(ddof=1) / np.sqrt(len(d))
            print(f"| {n} | @{tau} | {a.mean():.3f} | {b.mean():.3f} | {d.mean():+.3f} ± {se:.3f} ({len(d)} objects) |")


if __name__ == "__main__":
    main(*sys.argv[1:])
