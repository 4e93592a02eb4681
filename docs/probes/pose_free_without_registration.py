"""Pose-free: what does the test-time registration buy? The default (consensus reference view, registration of
the other views, consistency filter, merge) against the reference view and the query Gaussians alone (no
registration: the other views still shape the output through the network's cross-view attention and the
choice of the reference).

    .venv/bin/python docs/probes/pose_free_without_registration.py data/eval [--objects 27] [--views 1 2 4 8]

Scores as in ``hull_fusion_modes.py``: F@0.05 / F@0.02 after the strict alignment (similarity on the
reference view's pixels, no ICP) and after the eval's Umeyama + ICP, and the reconstruction's wall time.
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format, frames
from polysense.model.evaluation import metrics as M
from polysense.model.evaluation.evaluate import _gt_mesh, view_order
from polysense.model.reconstruction import reconstruct as R
from polysense.model.training.data import DataConfig, load_object

_realign = R._realign_views


def _reference_only(out, cfg=None, **kw):
    """Stand-in for the registration: every view but the reference is left out (untrusted)."""
    v = out.points_own.shape[1]
    return out, [{"view": i, "method": "reference-only", "trusted": i == 0} for i in range(v)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--objects", type=int, default=27)
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 4, 8])
    args = ap.parse_args()
    torch.set_num_threads(1)
    rec = R.Reconstructor()
    variants = ("default (registration)", "reference + queries only")
    rows = {m: {n: [] for n in args.views} for m in variants}
    objs = dataset_format.list_objects(args.dataset)[: args.objects]
    for obj_dir in objs:
        meta = json.loads((obj_dir / "meta.json").read_text())
        obj = load_object(obj_dir, DataConfig(image_size=rec.model_config.image_size))
        _, files = dataset_format.read_cameras(obj_dir)
        mesh = _gt_mesh(obj_dir, meta)
        gt_pts, _ = M.sample_mesh_points(mesh, 16384, np.random.default_rng([0, zlib.crc32(obj.uid.encode()), 1]))
        size = float((mesh.bounds[1] - mesh.bounds[0]).max())
        order = view_order(obj.uid, len(files), 0)
        for n in args.views:
            ids = [int(i) for i in order[:n]]
            for name in variants:
                R._realign_views = _realign if name.startswith("default") else _reference_only
                rec.consistency_footprints = 1.0 if name.startswith("default") else 0.0
                t0 = time.perf_counter()
                result = rec.reconstruct([obj_dir / files[i]["rgb"] for i in ids])
                seconds = time.perf_counter() - t0
                v0 = ids[result.reference_view]
                fg0 = np.isfinite(obj.depth_z[v0])
                gt_corr = frames.depth_z_to_points_world(
                    np.where(fg0, obj.depth_z[v0], 0.0), obj.K_px[v0], obj.world_from_cam[v0]
                )[fg0]
                pred_corr = result.output.points_cam0[0, 0].double().cpu().numpy()[fg0]
                rng = np.random.default_rng([0, zlib.crc32(obj.uid.encode()), n])
                pts, _ = M.sample_gaussian_points(result.gaussians, 16384, rng)
                row = {"seconds": seconds, "count": len(result.gaussians)}
                for key, sim in (
                    ("strict", M.umeyama(pred_corr, gt_corr)),
                    ("icp", M.align_prediction(pred_corr, gt_corr, pts, gt_pts)),
                ):
                    f = M.chamfer_fscore(M.apply_similarity(sim, pts), gt_pts, size)
                    row[key] = (f["fscore@0.05"], f["fscore@0.02"])
                rows[name][n].append(row)
        print(obj_dir.name, flush=True)
    print(f"{len(objs)} objects of {args.dataset}")
    print(
        "| pose-free | "
        + " | ".join(f"{n} views: strict F@.05 / F@.02 (ICP F@.05), s, count" for n in args.views)
        + " |"
    )
    print("|---|" + "---|" * len(args.views))
    for name in variants:
        cells = []
        for n in args.views:
            r = rows[name][n]
            s = np.mean([x["strict"] for x in r], axis=0)
            cells.append(
                f"{s[0]:.3f} / {s[1]:.3f} ({np.mean([x['icp'][0] for x in r]):.3f}), "
                f"{np.mean([x['seconds'] for x in r]):.2f} s, {np.mean([x['count'] for x in r]):.0f}"
            )
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
