"""Probe: how much do single-view reconstructions of one object differ, and does shape consensus find a good one?

For every object, each of its views is reconstructed alone (``polysense eval``'s protocol with that view as the
only input, shipped checkpoint). For N = 1, 2, 4, 8 (the first N views of the eval's fixed view order) it prints
the mean F@0.05 of: view 0 (the first input), the best and the worst of the N (oracles), the view with the
largest predicted foreground, the view with the lowest mirror distance alone, the medoid of the shape distances
alone (ties: more foreground), and the view ``Reconstructor(reference="consensus")`` chooses (its own ``_consensus_order`` on those N views: mean shape
distance + mirror distance, model/reconstruction/reference_view.py). Selection only: the chosen view's single-view
reconstruction, without fusing the others (``polysense eval`` scores the fused result). Also: the within-object
rank correlation of the foreground size and of the mirror distance with F@0.05, and the rule's selection and
time for a few ``ReferenceConfig`` settings (time: the whole choice, network passes and merges included).

    python docs/probes/reference_view_selection.py data/eval [--max-objects N] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from polysense.core import dataset_format
from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import reference_view as rv
from polysense.model.reconstruction.reconstruct import Reconstructor, prepare_view


class _KeepLast(Reconstructor):
    def reconstruct(self, *a, **k):
        self.last = super().reconstruct(*a, **k)
        return self.last


VARIANTS = {  # ReferenceConfig settings compared (the first is the default)
    "default": rv.ReferenceConfig(),
    "3 elevations, 24 azimuths, 256 points, 3 x 10 ICP steps": rv.ReferenceConfig(
        elevations_deg=(-5.0, 15.0, 35.0),
        azimuth_steps=24,
        refine_top=3,
        icp_iters=10,
        max_points=256,
        coarse_points=64,
    ),
    "96 points": rv.ReferenceConfig(max_points=96),
}


def _rule_pick(info: dict, rule: str) -> int:
    """The view a rule picks from one ``reference_info`` (all views are candidates up to 8)."""
    fg = np.asarray(info["foreground_px"])
    d = np.array([np.inf if x is None else x for x in info["mean_shape_distance"]])
    m = np.array([np.inf if x is None else x for x in info["mirror_distance"]])
    if rule == "consensus only":
        return rv.choose_reference(np.zeros((len(fg), len(fg))) + d[:, None] * (1 - np.eye(len(fg))), fg)
    if rule == "mirror only":
        return int(np.argmin(m))
    return int(info["reference_view"])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--max-objects", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    cfg = E.EvalConfig(dataset=args.dataset, split="all")
    rec = _KeepLast(None)
    chooser = Reconstructor(model=rec.model)
    order_of = E.view_order
    rows, seconds = [], {name: 0.0 for name in VARIANTS}
    try:
        for d in E.held_out_objects(args.dataset, "all", args.max_objects):
            _, files = dataset_format.read_cameras(d)
            order = order_of(d.name, len(files), cfg.seed)
            f05 = []
            for k in range(8):  # view k of the eval's order as the only input
                E.view_order = lambda uid, n, seed, k=k: np.roll(order_of(uid, n, seed), -k)
                f05.append(E.evaluate_object(rec, d, (1,), cfg)[0]["merged"]["fscore@0.05"])
            views = [prepare_view(d / files[int(i)]["rgb"], rec.cfg.image_size, k) for k, i in enumerate(order[:8])]
            row = {"object": d.name, "f05": f05, "info": {}}
            for name, rcfg in VARIANTS.items():
                chooser.reference_config = rcfg
                for n in (2, 4, 8):
                    chooser.views = views[:n]
                    t0 = time.perf_counter()
                    chooser._consensus_order()
                    seconds[name] += time.perf_counter() - t0
                    row["info"][f"{name}|{n}"] = chooser.reference_info
            rows.append(row)
            print(
                d.name, np.round(f05, 3), [row["info"][f"default|{n}"]["reference_view"] for n in (2, 4, 8)], flush=True
            )
    finally:
        E.view_order = order_of
    F = np.array([r["f05"] for r in rows])
    info8 = [r["info"]["default|8"] for r in rows]
    fg = np.array([i["foreground_px"] for i in info8])
    mirror = np.array([[np.inf if x is None else x for x in i["mirror_distance"]] for i in info8])
    idx = np.arange(len(rows))
    rho = {
        name: np.nanmean([spearmanr(x[i], F[i])[0] for i in idx])
        for name, x in (("foreground px", fg), ("mirror distance", mirror))
    }
    print(
        f"\n{len(rows)} objects; within-object std of the 8 single-view F@0.05: {F.std(1).mean():.3f}; "
        "within-object Spearman correlation with F@0.05: " + ", ".join(f"{k} {v:+.2f}" for k, v in rho.items())
    )
    print(
        "| N | view 0 | best of N | worst of N | largest foreground | lowest mirror distance | shape consensus only | "
        "self-consistency (the rule) |\n|---|---|---|---|---|---|---|---|"
    )
    for n in (1, 2, 4, 8):
        cells = [F[:, 0].mean(), F[:, :n].max(1).mean(), F[:, :n].min(1).mean(), F[idx, fg[:, :n].argmax(1)].mean()]
        for rule in ("mirror only", "consensus only", "rule"):
            cells.append(
                F[:, 0].mean() if n == 1 else F[idx, [_rule_pick(r["info"][f"default|{n}"], rule) for r in rows]].mean()
            )
        print(f"| {n} | " + " | ".join(f"{c:.3f}" for c in cells) + " |")
    print("\n| ReferenceConfig | rule at 2 / 4 / 8 views | ms per choice (2 + 4 + 8 views) |\n|---|---|---|")
    for name in VARIANTS:
        sel = [F[idx, [r["info"][f"{name}|{n}"]["reference_view"] for r in rows]].mean() for n in (2, 4, 8)]
        print(f"| {name} | " + " / ".join(f"{x:.3f}" for x in sel) + f" | {1000 * seconds[name] / len(rows):.0f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
