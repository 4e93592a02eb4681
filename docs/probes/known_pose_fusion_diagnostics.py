"""Probe: what limits strict F@0.02 with known poses (note 0019). Runs ``polysense eval`` (its arguments after
the mode) with one part of the known-pose path replaced, for diagnosis only:

* ``gt-masks-64``: the hull fusion reads the ground-truth masks (``mask/`` beside ``rgb/``) box-resized to the
  network's grid instead of the predicted ones;
* ``gt-masks-full``: the ground-truth masks at the images' resolution (the rays stay at the network's grid);
* ``no-rim``: each view's rim pixels (foreground with a background 4-neighbour) dropped after the fusion;
* ``merge:FIELD=VALUE,...``: ``MergeConfig`` defaults overridden (e.g. ``merge:cross_view_planarity_tol=0``).

    python docs/probes/known_pose_fusion_diagnostics.py gt-masks-64 --dataset data/eval --split all \\
        --oracle-poses --view-counts 4 8 --out out/diag_gt64
    python docs/probes/known_pose_fusion_diagnostics.py distances data/eval proc-blob-00000 proc-rock-00010

``distances`` prints, for 8 ground-truth-posed views of each named object, the share of fused pixel centres and of
merged centres within 0.01 / 0.02 of the ground-truth mesh, for the ``blend`` and ``entry`` fusion modes.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch


def _patch_masks(full: bool) -> None:
    from PIL import Image

    import polysense.model.reconstruction.reconstructor as R

    stash: dict[str, list[str]] = {}
    reconstruct = R.Reconstructor.reconstruct

    def keep_paths(self, images, *a, **k):
        stash["paths"] = [str(p) for p in images]
        return reconstruct(self, images, *a, **k)

    def gt_masks(fg_prob, K, cfg, threshold=0.5):
        paths = stash["paths"]
        if len(paths) != len(fg_prob):  # a view with an empty predicted mask does not vote: keep the predictions
            return np.asarray(fg_prob) > threshold, np.asarray(K, np.float64)
        s = fg_prob.shape[-1]
        out = []
        for p in paths:
            m = np.asarray(Image.open(p.replace("/rgb/", "/mask/")).convert("L"), np.float32) / 255
            out.append(m if full else np.asarray(Image.fromarray(m).resize((s, s), Image.BOX)))
        m = np.stack(out) > 0.5
        u = m.shape[-1] / s
        return m, np.diag([u, u, 1.0]) @ np.asarray(K, np.float64)

    R.Reconstructor.reconstruct = keep_paths
    R.fusion_masks = gt_masks


def _patch_no_rim() -> None:
    from scipy import ndimage

    import polysense.model.reconstruction.reconstructor as R

    fuse = R.Reconstructor._fuse_into_hull

    def no_rim(self, out):
        fused, keep = fuse(self, out)
        v, h, w = out.points_own.shape[1:4]
        fg = out.fg_prob[0].float().cpu().numpy() > 0.5
        rim = fg & ~np.stack([ndimage.binary_erosion(m) for m in fg])
        k = keep.numpy().copy()
        k[: v * h * w] &= ~rim.reshape(-1)
        return fused, torch.from_numpy(k)

    R.Reconstructor._fuse_into_hull = no_rim


def _patch_merge(spec: str) -> None:
    import polysense.model.reconstruction.merge as Mg

    fields = {f.name: f for f in dataclasses.fields(Mg.MergeConfig)}
    over = dict(kv.split("=") for kv in spec.split(",") if kv)
    original = Mg.MergeConfig

    def make(**kw):
        for k, v in over.items():
            kw.setdefault(k, type(fields[k].default)(float(v)))
        return original(**kw)

    Mg.MergeConfig = make


def distances(root: str, uids: list[str]) -> None:
    import trimesh

    from polysense.core import dataset_format, frames
    from polysense.model.evaluation import metrics as M
    from polysense.model.evaluation.evaluate import _gt_mesh, view_order
    from polysense.model.reconstruction.config import ReconstructConfig
    from polysense.model.reconstruction.hull_fusion import HullFusionConfig
    from polysense.model.reconstruction.reconstructor import Reconstructor

    torch.set_num_threads(1)
    for mode in ("blend", "entry"):
        rec = Reconstructor(ReconstructConfig(hull_fusion=HullFusionConfig(mode=mode)))
        for uid in uids:
            d = Path(root) / uid
            cams, files = dataset_format.read_cameras(d)
            W = np.stack([np.asarray(c.world_from_cam) for c in cams])
            mesh = _gt_mesh(d, json.loads((d / "meta.json").read_text()))
            ids = [int(i) for i in view_order(uid, len(files), 0)[:8]]
            r = rec.reconstruct(
                [d / files[i]["rgb"] for i in ids], cam0_from_cam=frames.ref_from_cam(W[ids[0]], W[ids])
            )
            pg = r.pixel_gaussians
            pix = pg.index((pg.view_index >= 0) & (pg.opacities >= 0.02))
            row = []
            for g in (pix, r.gaussians):
                pts = M.apply_similarity(W[ids[0]], g.means.double().numpy())
                _, dist, _ = trimesh.proximity.closest_point(mesh, pts)
                row += [(dist < 0.01).mean(), (dist < 0.02).mean()]
            print(f"{mode} {uid}: pixel centres within 0.01 / 0.02: {row[0]:.3f} / {row[1]:.3f}; "
                  f"merged centres {row[2]:.3f} / {row[3]:.3f}")  # fmt: skip


def main() -> None:
    mode, rest = sys.argv[1], sys.argv[2:]
    if mode == "distances":
        return distances(rest[0], rest[1:])
    if mode in ("gt-masks-64", "gt-masks-full"):
        _patch_masks(full=mode == "gt-masks-full")
    elif mode == "no-rim":
        _patch_no_rim()
    elif mode.startswith("merge:"):
        _patch_merge(mode[len("merge:") :])
    else:
        raise SystemExit(f"unknown mode {mode!r}")
    from polysense.model.evaluation import evaluate

    raise SystemExit(evaluate.cli_main(rest))


if __name__ == "__main__":
    main()
