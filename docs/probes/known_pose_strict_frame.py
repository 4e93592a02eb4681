"""Known poses: what the strict score's reference-pixel similarity does to a multi-view reconstruction.

    .venv/bin/python docs/probes/known_pose_strict_frame.py data/eval [--objects 27] [--checkpoint W]

With ground-truth relative poses the reconstruction is in the reference camera's frame, at the dataset's scale
(the poses fix it). ``polysense compare`` scores it like a pose-free per-pixel method: one similarity fitted on
the reference view's pixels (Umeyama with scale), applied to every view. A depth-scale error of the reference
view alone then rescales the whole scene, the other views' correctly posed points included. Beside that
reading this probe scores the same Gaussians placed by the reference view's ground-truth camera, scale 1 (the
strict rule compare uses for reference-frame methods without per-pixel points). Strict F@0.05 / F@0.02.
"""

from __future__ import annotations

import argparse
import json
import zlib
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format, frames
from polysense.model.evaluation import metrics as M
from polysense.model.evaluation.evaluate import _gt_mesh, view_order
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstruct import Reconstructor
from polysense.model.training.data import DataConfig, load_object


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--objects", type=int, default=27)
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--checkpoint", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rec = Reconstructor(ReconstructConfig(checkpoint=args.checkpoint))
    rows = {n: [] for n in args.views}
    for obj_dir in dataset_format.list_objects(args.dataset)[: args.objects]:
        meta = json.loads((obj_dir / "meta.json").read_text())
        obj = load_object(obj_dir, DataConfig(image_size=rec.model_config.image_size))
        _, files = dataset_format.read_cameras(obj_dir)
        mesh = _gt_mesh(obj_dir, meta)
        gt_pts, _ = M.sample_mesh_points(mesh, 16384, np.random.default_rng([0, zlib.crc32(obj.uid.encode()), 1]))
        size = float((mesh.bounds[1] - mesh.bounds[0]).max())
        order = view_order(obj.uid, len(files), 0)
        for n in args.views:
            ids = [int(i) for i in order[:n]]
            given = frames.ref_from_cam(obj.world_from_cam[ids[0]], obj.world_from_cam[ids])
            result = rec.reconstruct([obj_dir / files[i]["rgb"] for i in ids], cam0_from_cam=given)
            fg0 = np.isfinite(obj.depth_z[ids[0]])
            gt_corr = frames.depth_z_to_points_world(
                np.where(fg0, obj.depth_z[ids[0]], 0.0), obj.K_px[ids[0]], obj.world_from_cam[ids[0]]
            )[fg0]
            pred_corr = result.output.points_cam0[0, 0].double().cpu().numpy()[fg0]
            pts, _ = M.sample_gaussian_points(result.gaussians, 16384, np.random.default_rng([0, n]))
            out = []
            for sim in (M.umeyama(pred_corr, gt_corr), obj.world_from_cam[ids[0]]):
                f = M.chamfer_fscore(M.apply_similarity(sim, pts), gt_pts, size)
                out.append((f["fscore@0.05"], f["fscore@0.02"]))
            rows[n].append(out)
        print(obj_dir.name, {n: np.round(r[-1], 3).tolist() for n, r in rows.items()}, flush=True)
    print("| reading (known poses) | " + " | ".join(f"{n} views F@.05 / F@.02" for n in args.views) + " |")
    print("|---|" + "---|" * len(args.views))
    for k, name in enumerate(("reference-pixel similarity (compare's strict)", "reference camera, scale 1")):
        cells = [" / ".join(f"{v:.3f}" for v in np.mean([r[k] for r in rows[n]], axis=0)) for n in args.views]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
