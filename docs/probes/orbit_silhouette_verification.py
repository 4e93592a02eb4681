"""Probe: can silhouettes tell a right orbit-pose camera from a wrong one? (note 0020)

For the first N views (``polysense eval``'s order, seed 0) of every object of a dataset folder, the shipped
pose-free reconstruction is run; each non-reference view, put where its orbit-pose camera says, is scored by
silhouette containment of the predicted foreground points (depth back-projected): ``ref``: the smaller of the
share of the reference view's points inside this view's mask and of this view's points inside the reference's;
``all``: the same against every other view, averaged; masks grown by 0 / 1 / 2 pixels. Prints, per score and for
the network's own azimuth confidence, the area under the ROC curve for "rotation truly within 15 deg", and the
share within 15 deg of the views kept above a few thresholds.

    python docs/probes/orbit_silhouette_verification.py data/eval 8
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage
from scipy.stats import rankdata

from polysense.core import dataset_format, frames
from polysense.model.evaluation import evaluate as E
from polysense.model.evaluation import metrics as M
from polysense.model.reconstruction.reconstructor import Reconstructor
from polysense.model.reconstruction.silhouette import inside_silhouette_many


def auc(good: np.ndarray, score: np.ndarray) -> float:
    r = rankdata(score)
    npos, nneg = good.sum(), (~good).sum()
    return float((r[good].sum() - npos * (npos + 1) / 2) / (npos * nneg)) if npos and nneg else float("nan")


def main(root: Path, n: int) -> None:
    torch.set_num_threads(1)
    rec = Reconstructor()
    rows = []
    for od in E.held_out_objects(root, "all"):
        cams, files = dataset_format.read_cameras(od)
        ids = [int(i) for i in E.view_order(od.name, len(files), 0)[:n]]
        res = rec.reconstruct([od / files[i]["rgb"] for i in ids])
        ref = res.reference_view
        W = [np.asarray(cams[i].world_from_cam, np.float64) for i in ids]
        conf = {a["view"]: a.get("azimuth_confidence", 1.0) for a in rec.alignment_info}
        fg = res.fg_prob > 0.5
        pts = []
        for k in range(n):
            ok = fg[k] & np.isfinite(res.depth_z[k])
            p = frames.depth_z_to_points_cam_cv(np.where(ok, res.depth_z[k], 0.0), res.K_model_px[k])[ok]
            pts.append(frames.transform_points(res.cam0_from_cam[k], p))
        cam_from_cam0 = np.stack([frames.invert_rigid(T) for T in res.cam0_from_cam])
        grown = {d: [ndimage.binary_dilation(m, iterations=d) if d else m for m in fg] for d in (0, 1, 2)}

        def inside(points, k, d, c=cam_from_cam0, K=res.K_model_px, g=grown):
            return inside_silhouette_many(points, c[k : k + 1], K[k], g[d][k])[0].mean()

        for k in range(n):
            if k == ref:
                continue
            gt = np.linalg.inv(W[ref]) @ W[k]  # the true relative pose
            row = {
                "err": float(M.rotation_angle_deg(res.cam0_from_cam[k][:3, :3], gt[:3, :3])),
                "conf": conf.get(k, 1.0),
                "baseline": float(M.rotation_angle_deg(np.eye(3), gt[:3, :3])),
            }
            others = [j for j in range(n) if j != k]
            for d in (0, 1, 2):
                row[f"ref{d}"] = min(inside(pts[ref], k, d), inside(pts[k], ref, d))
                row[f"all{d}"] = min(
                    np.mean([inside(pts[k], j, d) for j in others]), np.mean([inside(pts[j], k, d) for j in others])
                )
            rows.append(row)
    good = np.array([r["err"] <= 15 for r in rows])
    print(f"{len(rows)} views, {good.mean():.3f} within 15 deg, {np.mean([r['err'] <= 7 for r in rows]):.3f} within 7")
    base = np.array([r["baseline"] for r in rows])
    for tol in (7, 15):
        ok = np.array([r["err"] <= tol for r in rows])
        print(
            f"true angle to the reference: {base[ok].mean():.1f} deg for views within {tol} deg, "
            f"{base[~ok].mean():.1f} for the others; within {tol} deg by that angle: "
            + ", ".join(
                f"<{b}: {ok[(base >= a) & (base < b)].mean():.2f}" for a, b in ((0, 30), (30, 60), (60, 90), (90, 181))
            )
        )
    for key in ["conf"] + [f"{a}{d}" for a in ("ref", "all") for d in (0, 1, 2)]:
        s = np.array([r[key] for r in rows])
        kept = " ".join(
            f">={t}: {good[s >= t].mean() if (s >= t).any() else float('nan'):.2f} of {(s >= t).mean():.2f}"
            for t in (0.8, 0.9, 0.95)
        )
        print(f"{key}: AUC {auc(good, s):.3f}; within 15 deg of those kept {kept}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 8)
