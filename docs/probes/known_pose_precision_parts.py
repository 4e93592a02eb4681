"""Probe: where known-pose precision at 0.02 goes (note 0021). For the first N objects of a dataset folder at V
views with ground-truth poses (``polysense eval``'s view order, seed 0), the reconstruction is run twice, unmerged
and merged, and the precision / recall at 0.02 x object size against the ground-truth mesh samples is printed for:
the fused pixel Gaussians' centres, the hull fill's centres, the query Gaussians' centres (unmerged, opacity >
0.05), the merged Gaussians' means, and the points the evaluation samples inside the merged Gaussians.

    python docs/probes/known_pose_precision_parts.py data/eval 9 8
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format, frames
from polysense.model.evaluation import metrics as M
from polysense.model.evaluation.compare import gt_points, load_object
from polysense.model.evaluation.evaluate import held_out_objects, view_order
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstructor import Reconstructor


def main() -> None:
    torch.set_num_threads(1)
    root, n_obj, v = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    merged_rec = Reconstructor(config=ReconstructConfig())
    unmerged_rec = merged_rec.with_config(dataclasses.replace(merged_rec.config, merge=False))
    fill_opacity = merged_rec.config.hull_fill.opacity
    rows: dict[str, list[tuple[float, float]]] = {}
    for obj_dir in held_out_objects(root, "all", n_obj):
        obj = load_object(obj_dir)
        pts_gt = gt_points(obj, 16384, 0)
        size = float((obj.mesh.bounds[1] - obj.mesh.bounds[0]).max())
        _, files = dataset_format.read_cameras(obj_dir)
        ids = list(view_order(obj.uid, len(files), 0)[:v])
        given = frames.ref_from_cam(obj.world_from_cam[ids[0]], obj.world_from_cam[ids])
        images = [obj_dir / files[i]["rgb"] for i in ids]
        world_from_ref = obj.world_from_cam[ids[0]]

        def score(name: str, points_ref: np.ndarray, world_from_ref=world_from_ref, pts_gt=pts_gt, size=size) -> None:
            if len(points_ref):
                s = M.chamfer_fscore(frames.transform_points(world_from_ref, points_ref), pts_gt, size, (0.02,))
                rows.setdefault(name, []).append((s["precision@0.02"], s["recall@0.02"]))

        g = unmerged_rec.reconstruct(images, cam0_from_cam=given).gaussians
        vis = g.opacities.numpy() > 0.05
        vi = g.view_index.numpy()
        fill = (vi == -1) & np.isclose(g.opacities.numpy(), fill_opacity)
        means = g.means.double().numpy()
        score("fused pixel centres", means[vis & (vi >= 0)])
        score("hull fill centres", means[vis & fill])
        score("query Gaussian centres", means[vis & (vi == -1) & ~fill])
        m = merged_rec.reconstruct(images, cam0_from_cam=given).gaussians
        score("merged means", m.means.double().numpy())
        score("points sampled in the merged Gaussians", M.sample_gaussian_points(m, 16384, np.random.default_rng(0))[0])
    print(f"{root}: {n_obj} objects, {v} views, ground-truth poses")
    print("| points | objects | precision@0.02 | recall@0.02 |")
    print("|---|---:|---:|---:|")
    for name, pr in rows.items():
        p, r = np.mean(pr, 0)
        print(f"| {name} | {len(pr)} | {p:.3f} | {r:.3f} |")


if __name__ == "__main__":
    main()
