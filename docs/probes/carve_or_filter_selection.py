"""Probe: choose carving or the consistency filter per object, by a label-free score or by an oracle.

Reads two ``polysense eval`` outputs of the same data (carving and filter fusion, same registration) and the
per-view rows of ``carve_veto_scores.py --out``. Carving is chosen for an object when the mean ``keep0`` of
its views 1..n-1 (the share of view 0's foreground points inside view i's grown mask) reaches a threshold;
the oracle takes the better of the two per object.

    python docs/probes/carve_or_filter_selection.py out/eval_az_carve out/eval_az_filter out/veto_az.json
"""

from __future__ import annotations

import json
import sys

import numpy as np


def main() -> None:
    carve_dir, filter_dir, veto_path = sys.argv[1:4]
    f05 = lambda d: {  # noqa: E731
        (r["uid"], r["views"]): r["merged"]["fscore@0.05"] for r in json.load(open(f"{d}/eval.json"))["records"]
    }
    c, f = f05(carve_dir), f05(filter_dir)
    family = {r["uid"]: r["family"] for r in json.load(open(f"{carve_dir}/eval.json"))["records"]}
    keep0: dict[str, list[float]] = {}
    for r in json.load(open(veto_path)):
        keep0.setdefault(r["uid"], []).append(r["keep0"])
    views = sorted({k[1] for k in c})
    print("views", views)
    for name, pick in (
        ("carve", lambda k: c[k]),
        ("filter", lambda k: f[k]),
        ("oracle max", lambda k: max(c[k], f[k])),
    ):
        print(f"{name:>10}: " + " / ".join(f"{np.mean([pick(k) for k in c if k[1] == v]):.3f}" for v in views))
    for fam in sorted(set(family.values())):
        for name, table in (("carve", c), ("filter", f)):
            print(
                f"{fam:>10} {name:>6}: "
                + " / ".join(
                    f"{np.mean([table[k] for k in table if k[1] == v and family[k[0]] == fam]):.3f}" for v in views
                )
            )
    for tau in (0.85, 0.9, 0.95, 0.97, 0.99):

        def pick(k, tau=tau):
            score = np.mean(keep0[k[0]][: k[1] - 1]) if k[1] > 1 else 1.0
            return c[k] if score >= tau else f[k]

        print(f"keep0>={tau}: " + " / ".join(f"{np.mean([pick(k) for k in c if k[1] == v]):.3f}" for v in views))


if __name__ == "__main__":
    main()
