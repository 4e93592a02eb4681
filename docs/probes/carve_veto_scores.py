"""Probe: can a label-free silhouette score tell well-registered views from misregistered ones?

For every data/eval object (first 8 views of eval's view order) the views are registered. For each view i >= 1 it records:

* ``keep0``: the share of view 0's foreground pixel points that land inside view i's predicted mask (grown by
  2 px) at the registered pose: view 0's visible surface is certainly real, so a correct pose keeps all of it;
* ``keepi``: the same for view i's foreground points inside view 0's mask;
* the registration's own silhouette cost and residual;
* the true error: view i's ground-truth surface placed with the registered pose against view 0's ground-truth
  frame (median nearest distance to the GT surface, dataset units; the model predicts at that scale).

It prints the AUC of each score for "error < 0.03" and the share of good views above score thresholds.

    python docs/probes/carve_veto_scores.py data/eval [--views 8]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from polysense.core import dataset_format, frames
from polysense.model.evaluation import metrics as M
from polysense.model.evaluation.evaluate import _gt_mesh, held_out_objects, view_order
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstruct import Reconstructor, model_intrinsics
from polysense.model.reconstruction.silhouette import dilate_masks, inside_silhouette
from polysense.model.training.data import DataConfig, load_object


def auc(score: np.ndarray, good: np.ndarray) -> float:
    pos, neg = score[good], score[~good]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    return float((pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--out", default=None, help="write the per-view rows as JSON")
    args = ap.parse_args()
    rec = Reconstructor(
        ReconstructConfig(checkpoint=None, reference="first", consistency_footprints=0.0), carve_estimated_poses=True
    )
    rows = []
    for d in held_out_objects(Path(args.dataset), "all"):
        meta = json.loads((d / "meta.json").read_text())
        obj = load_object(d, DataConfig(image_size=rec.cfg.image_size))
        _, files = dataset_format.read_cameras(d)
        ids = [int(i) for i in view_order(obj.uid, len(files), 0)[: args.views]]
        res = rec.reconstruct([d / files[i]["rgb"] for i in ids])
        out = res.output
        own = out.points_own[0].double().numpy()
        fg = out.fg_prob[0].numpy() > 0.5
        grown = dilate_masks(fg, 2)
        K = model_intrinsics(out)
        T = res.cam0_from_cam
        mesh = _gt_mesh(d, meta)
        gt_pts, _ = M.sample_mesh_points(mesh, 8192, np.random.default_rng(0))
        cam0_from_world = frames.invert_rigid(obj.world_from_cam[ids[0]])
        gt_cam0 = frames.transform_points(cam0_from_world, gt_pts)
        p0 = own[0][fg[0]]
        for k in range(1, len(ids)):
            vi = ids[k]
            pk = frames.transform_points(T[k], own[k][fg[k]])
            keep0 = float(inside_silhouette(p0, T[k], K[k], grown[k]).mean()) if len(p0) else 0.0
            keepi = float(inside_silhouette(pk, T[0], K[0], grown[0]).mean()) if len(pk) else 0.0
            gfg = np.isfinite(obj.depth_z[vi])
            g_own = frames.depth_z_to_points_cam_cv(np.where(gfg, obj.depth_z[vi], 0.0), obj.K_px[vi])[gfg]
            err = float(np.median(M.nearest_distances(frames.transform_points(T[k], g_own), gt_cam0)[0]))
            info = rec.alignment_info[k]
            rows.append(
                {
                    "uid": obj.uid,
                    "family": meta.get("family"),
                    "view": k,
                    "keep0": keep0,
                    "keepi": keepi,
                    "sil_cost": info.get("silhouette_cost"),
                    "residual": info.get("residual"),
                    "err": err,
                }
            )
        print(
            obj.uid,
            meta.get("family"),
            " ".join(f"{r['keep0']:.2f}/{r['err']:.3f}" for r in rows[-len(ids) + 1 :]),
            flush=True,
        )
    err = np.array([r["err"] for r in rows])
    good = err < 0.03
    print(f"views {len(rows)}, good (< 0.03) {good.mean():.3f}, < 0.05 {(err < 0.05).mean():.3f}")
    for name, sign in (("keep0", 1), ("keepi", 1), ("sil_cost", -1), ("residual", -1)):
        s = sign * np.array([r[name] if r[name] is not None else np.nan for r in rows], float)
        print(f"{name}: AUC {auc(np.nan_to_num(s, nan=-1e9), good):.3f}")
    k0 = np.array([r["keep0"] for r in rows])
    for t in (0.9, 0.95, 0.98, 0.99, 1.0):
        sel = k0 >= t
        print(
            f"keep0 >= {t}: {sel.mean():.3f} of views, of them good {good[sel].mean() if sel.any() else float('nan'):.3f}, "
            f"< 0.05 {(err[sel] < 0.05).mean() if sel.any() else float('nan'):.3f}"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
