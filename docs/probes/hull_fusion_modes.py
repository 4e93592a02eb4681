"""Known-pose fusion, measured: silhouette carving (the previous rule) against the hull fusion modes, beside a
visual hull of the ground-truth masks sampled the same way. The carving row needs a tree from before note 0020
(commit 73964f0 or earlier), where ``ReconstructConfig.fuse_into_hull`` still existed.

    .venv/bin/python docs/probes/hull_fusion_modes.py data/eval [--objects 27] [--views 1 2 4 8]

Every object's views are taken in the eval's fixed order (``evaluation.evaluate.view_order``); the
reconstructor gets the ground-truth relative poses. Scores: F@0.05 / F@0.02 after the *strict* alignment (a
similarity fitted on the reference view's pixels only, no ICP) and after the eval's Umeyama + ICP. The
"hull-gt (pixel rays)" row is the visual hull of the ground-truth masks at the dataset's resolution (128 px) with
the ground-truth poses, sampled along every foreground pixel ray of every view (``hull_fusion`` in ``entry``
mode with exact masks): the classical oracle the model has to match. The row below it is the same hull from
the ground-truth masks at the network's 64 px: what exact masks at the model's resolution would give.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import zlib
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format, frames
from polysense.model.evaluation import metrics as M
from polysense.model.evaluation.evaluate import _gt_mesh, view_order
from polysense.model.reconstruction import hull_fusion
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstruct import Reconstructor
from polysense.model.training.data import DataConfig, load_object


def score(points: np.ndarray, pred_corr, gt_corr, gt_pts, size) -> dict:
    strict = M.umeyama(pred_corr, gt_corr)
    icp = M.align_prediction(pred_corr, gt_corr, points, gt_pts)
    out = {}
    for name, sim in (("strict", strict), ("icp", icp)):
        f = M.chamfer_fscore(M.apply_similarity(sim, points), gt_pts, size)
        out[name] = (f["fscore@0.05"], f["fscore@0.02"])
    return out


def hull_gt_points(obj_hi, ids) -> np.ndarray:
    """Visual hull of GT masks (GT poses), sampled along each view's foreground pixel rays (world frame)."""
    fg = np.stack([np.isfinite(obj_hi.depth_z[i]) for i in ids])
    w_from_c = np.stack([obj_hi.world_from_cam[i] for i in ids])
    K = np.stack([obj_hi.K_px[i] for i in ids])
    pts, src = [], []
    for k in range(len(ids)):
        d = np.where(fg[k], obj_hi.depth_z[ids[k]], 1.0)
        p = frames.depth_z_to_points_world(d, K[k], w_from_c[k])[fg[k]]
        # start the search from the camera's look-at distance, not from the true depth
        o = w_from_c[k][:3, 3]
        r = np.linalg.norm(o)
        u = (p - o) / np.linalg.norm(p - o, axis=1, keepdims=True)
        pts.append(o + r * u)
        src.append(np.full(len(p), k))
    pts, src = np.concatenate(pts), np.concatenate(src)
    cfg = hull_fusion.HullFusionConfig(mode="entry", samples=96, near_frac=0.5, far_frac=1.5, refine_steps=6)
    moved, keep, _ = hull_fusion.fuse_into_hull(pts, src, w_from_c, K, fg, cfg)
    return moved[keep]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--objects", type=int, default=27)
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--modes", nargs="+", default=None, help="a subset of the fusion rows by name")
    ap.add_argument("--checkpoint", type=Path, default=None, help="weights (default: the shipped checkpoint)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rec = Reconstructor(ReconstructConfig(checkpoint=args.checkpoint))
    HF = hull_fusion.HullFusionConfig
    modes = {
        "carve (previous)": None,
        "clip": HF(mode="clip"),
        "entry": HF(mode="entry"),
        "blend 2": HF(mode="blend", blend_views=2.0),
        "clip, masks x2": HF(mode="clip", mask_upsample=2),
        "entry, masks x2": HF(mode="entry", mask_upsample=2),
        "blend 2, masks x2": HF(mode="blend", blend_views=2.0, mask_upsample=2),
    }
    modes = {k: v for k, v in modes.items() if args.modes is None or k in args.modes}
    hulls = ("hull-gt (pixel rays)", f"hull-gt at the network's {rec.model_config.image_size} px")
    rows: dict[str, dict[int, list]] = {m: {n: [] for n in args.views} for m in [*modes, *hulls]}
    objs = dataset_format.list_objects(args.dataset)[: args.objects]
    for obj_dir in objs:
        meta = json.loads((obj_dir / "meta.json").read_text())
        obj = load_object(obj_dir, DataConfig(image_size=rec.model_config.image_size))
        obj_hi = load_object(obj_dir, DataConfig(image_size=128))
        _, files = dataset_format.read_cameras(obj_dir)
        mesh = _gt_mesh(obj_dir, meta)
        gt_pts, _ = M.sample_mesh_points(mesh, 16384, np.random.default_rng([0, zlib.crc32(obj.uid.encode()), 1]))
        size = float((mesh.bounds[1] - mesh.bounds[0]).max())
        order = view_order(obj.uid, len(files), 0)
        for n in args.views:
            ids = [int(i) for i in order[:n]]
            given = frames.ref_from_cam(obj.world_from_cam[ids[0]], obj.world_from_cam[ids])
            fg0 = np.isfinite(obj.depth_z[ids[0]])
            gt_corr = frames.depth_z_to_points_world(
                np.where(fg0, obj.depth_z[ids[0]], 0.0), obj.K_px[ids[0]], obj.world_from_cam[ids[0]]
            )[fg0]
            for name, mode in modes.items():
                fused = {"fuse_into_hull": mode is not None, "hull_fusion": mode or hull_fusion.HullFusionConfig()}
                result = rec.with_config(dataclasses.replace(rec.config, **fused)).reconstruct(
                    [obj_dir / files[i]["rgb"] for i in ids], cam0_from_cam=given
                )
                # the output's own (fused) points of the reference view's pixels
                pred_corr = result.output.points_cam0[0, 0].double().cpu().numpy()[fg0]
                rng = np.random.default_rng([0, zlib.crc32(obj.uid.encode()), n])
                pts, _ = M.sample_gaussian_points(result.gaussians, 16384, rng)
                rows[name][n].append(score(pts, pred_corr, gt_corr, gt_pts, size))
            if n > 1:
                for name, o in zip(hulls, (obj_hi, obj)):
                    f = M.chamfer_fscore(hull_gt_points(o, ids), gt_pts, size)
                    rows[name][n].append({"strict": (f["fscore@0.05"], f["fscore@0.02"])})
        last = {
            name: [x["strict"][0] for x in (per_n[n][-1:] for n in args.views if per_n[n]) for x in x]
            for name, per_n in rows.items()
        }
        print(obj_dir.name, json.dumps({k: [round(v, 3) for v in vals] for k, vals in last.items()}), flush=True)
    lines = [
        "| fusion (known poses) | "
        + " | ".join(f"{n} views strict F@.05 / F@.02 (ICP F@.05)" for n in args.views)
        + " |",
        "|---|" + "---|" * len(args.views),
    ]
    for name, per_n in rows.items():
        cells = []
        for n in args.views:
            r = per_n[n]
            if not r:
                cells.append("")
                continue
            s = np.mean([x["strict"] for x in r], axis=0)
            icp = f" ({np.mean([x['icp'][0] for x in r]):.3f})" if "icp" in r[0] else ""
            cells.append(f"{s[0]:.3f} / {s[1]:.3f}{icp}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    print(f"{len(objs)} objects of {args.dataset}\n{text}")
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
