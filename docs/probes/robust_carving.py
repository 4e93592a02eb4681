"""Probe: a robust visual hull: drop a Gaussian only when it falls outside more than ``fraction`` x (views
voting on it) of the other views' silhouettes, so one misregistered view (or one mask missing a thin part)
cannot carve away true surface on its own.

    python docs/probes/robust_carving.py data/eval out/robust_carve --fraction 0.25
        [--oracle-poses]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from polysense.model.evaluation.evaluate import EvalConfig, run_eval
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstruct import _MIN_CARVE_PIXELS, Reconstructor, model_intrinsics
from polysense.model.reconstruction.silhouette import dilate_masks, inside_silhouette


class RobustCarveReconstructor(Reconstructor):
    def __init__(self, *a, fraction: float = 0.25, **k):
        super().__init__(*a, **k)
        self.fraction = fraction

    def _carve(self, g, out):
        v = out.points_own.shape[1]
        trusted = self._trusted(v)
        view = g.view_index.cpu().numpy()
        keep = (view < 0) | trusted[np.clip(view, 0, v - 1)]
        fg_all = out.fg_prob[0].float().cpu().numpy() > 0.5
        votes = trusted & (fg_all.reshape(v, -1).sum(1) >= _MIN_CARVE_PIXELS)
        views = np.flatnonzero(votes)
        grown = dilate_masks(fg_all[views], int(self.carve_dilate_px))
        T = out.cam0_from_cam[0].double().cpu().numpy()
        K = model_intrinsics(out)
        pts = g.means.double().cpu().numpy()
        outside = np.zeros(len(pts), np.int64)
        voters = np.zeros(len(pts), np.int64)
        for j, vi in enumerate(views):
            other = view != vi
            outside += (~inside_silhouette(pts, T[vi], K[vi], grown[j])) & other
            voters += other
        keep &= outside <= np.floor(self.fraction * voters)
        return g.index(torch.from_numpy(keep))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("out")
    ap.add_argument("--fraction", type=float, default=0.25)
    ap.add_argument("--oracle-poses", action="store_true")
    ap.add_argument("--consistency-footprints", type=float, default=0.0)
    args = ap.parse_args()
    cfg = EvalConfig(
        dataset=Path(args.dataset),
        out=Path(args.out),
        split="all",
        oracle_poses=args.oracle_poses,
        reconstruct=ReconstructConfig(reference="first"),
    )
    rec = RobustCarveReconstructor(
        ReconstructConfig(checkpoint=None, reference="first", consistency_footprints=args.consistency_footprints),
        fraction=args.fraction,
        carve_estimated_poses=True,
    )
    s = run_eval(cfg, rec)
    for k, row in s["by_views"].items():
        rs = [r for r in s["records"] if str(r["views"]) == k]
        extra = {
            "precision@0.05": np.mean([r["merged"]["precision@0.05"] for r in rs]),
            "recall@0.05": np.mean([r["merged"]["recall@0.05"] for r in rs]),
            "alignment_scale": np.mean([r["alignment_scale"] for r in rs]),
        }
        print(
            k,
            " ".join(
                f"{m}={row[m] if row[m] is None else round(row[m], 3)}"
                for m in ("merged_fscore@0.01", "merged_fscore@0.02", "merged_fscore@0.05", "count_merged", "reg_err")
            ),
            " ".join(f"{m}={v:.3f}" for m, v in extra.items()),
        )


if __name__ == "__main__":
    main()
