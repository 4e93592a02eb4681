"""Probe: how much of the visual hull's surface the pixel rays reach (model/reconstruction/hull_fill.py).

For the first N objects of a dataset folder, with ground-truth masks and poses at 4 and 8 views of ``polysense
eval``'s view order (seed 0), scores against the ground-truth mesh samples (strict, world frame):
``hull``, the voxel hull's surface (the ``hull-gt`` baseline, 128³), and ``rays``, the hull's entry point along
every foreground pixel ray of every view (``hull_fusion.ray_hull_interval``, the view's own mask excluded, as
hull fusion does), the pixels taken every STRIDE pixels of the 128² images (2: the network's 64² grid).
Prints F@0.02 with its precision and recall, and F@0.05.

    python docs/probes/hull_surface_recall.py data/eval 9 2
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from polysense.model.evaluation import metrics as M
from polysense.model.evaluation.baselines.visual_hull import run_gt
from polysense.model.evaluation.compare import gt_points, inputs_for, load_object
from polysense.model.evaluation.evaluate import held_out_objects, view_order
from polysense.model.reconstruction.hull_fusion import HullFusionConfig, ray_hull_interval


def ray_entries(masks: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray, stride: int) -> np.ndarray:
    """Hull entry points [N,3] (world) of the foreground pixel rays of every view, every ``stride`` pixels."""
    out = []
    for v in range(len(masks)):
        h, w = masks[v].shape
        rows, cols = np.mgrid[0:h:stride, 0:w:stride]
        on = masks[v][rows, cols]
        u, t = cols[on] + stride / 2, rows[on] + stride / 2
        d = np.stack([(u - K[v][0, 2]) / K[v][0, 0], (t - K[v][1, 2]) / K[v][1, 1], np.ones_like(u)], -1)
        d = d @ world_from_cam[v][:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.repeat(world_from_cam[v][None, :3, 3], len(d), 0)
        r = float(np.linalg.norm(world_from_cam[v][:3, 3]))
        lo, hi = np.full(len(d), r - 1.0), np.full(len(d), r + 1.0)
        own = np.full(len(d), v)
        entry, _, hit = ray_hull_interval(
            o, d, lo, hi, world_from_cam, K, masks, own, HullFusionConfig(samples=96, refine_steps=7)
        )
        out.append(o[hit] + entry[hit, None] * d[hit])
    return np.concatenate(out)


def main() -> None:
    root, n_obj, stride = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    scores: dict[tuple[str, int], list[list[float]]] = {}
    for obj_dir in held_out_objects(root, "all", n_obj):
        obj = load_object(obj_dir)
        pts_gt = gt_points(obj, 16384, 0)
        for n in (4, 8):
            ids = list(view_order(obj.uid, len(obj.rgb), 0)[:n])
            views, gt = inputs_for(obj, ids, pts_gt, 0)
            clouds = {
                "hull": run_gt(views).points,
                "rays": ray_entries(views.masks, views.K_px, views.world_from_cam, stride),
            }
            for name, pts in clouds.items():
                s = M.chamfer_fscore(pts, pts_gt, gt.object_size, (0.02, 0.05))
                scores.setdefault((name, n), []).append(
                    [s["fscore@0.02"], s["precision@0.02"], s["recall@0.02"], s["fscore@0.05"]]
                )
    print(f"{root}: {n_obj} objects, ground-truth masks and poses, pixel stride {stride}")
    print("| points | views | F@0.02 | precision@0.02 | recall@0.02 | F@0.05 |")
    print("|---|---:|---:|---:|---:|---:|")
    for (name, n), rows in sorted(scores.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        f2, p2, r2, f5 = np.mean(rows, 0)
        print(f"| {name} | {n} | {f2:.3f} | {p2:.3f} | {r2:.3f} | {f5:.3f} |")


if __name__ == "__main__":
    main()
