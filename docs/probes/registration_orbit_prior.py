"""Probe: known elevation and distance of every view (GT plus optional Gaussian noise: argv elevation noise
in degrees, distance noise in object units): only the azimuth about the world up axis is searched (5 deg grid),
scored by the registration objective (combined, silhouette only, residual only). Prints the fraction of views
whose symmetry-blind registration error (median distance of the true surface, posed, to the GT surface) is
below 0.02 / 0.03 / 0.05. Usage: CK VIEWS SIL_WEIGHT ELEV_NOISE_DEG DIST_NOISE."""

"""Probe: with GT elevation and radius (only the azimuth about the world up axis unknown), does the
registration objective pick the right azimuth?"""
import sys
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from polysense.core import dataset_format, frames
from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import reconstruct as R
from polysense.model.reconstruction import view_alignment as va
from polysense.model.reconstruction.silhouette import dilate_masks
from polysense.model.training.data import DataConfig, load_object

torch.set_num_threads(2)
rec = R.Reconstructor(R.ReconstructConfig(checkpoint=sys.argv[1], align_views=False, reference="first"))
cfg = va.AlignConfig()
nv = int(sys.argv[2])
w_sil = float(sys.argv[3])
se = np.radians(float(sys.argv[4]))
sr = float(sys.argv[5])
nrng = np.random.default_rng(1)


def W(az, e, r):
    return frames.look_at_world_from_cam_cv(
        r * np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)]), np.zeros(3)
    )


def orbit(Tw):
    t = Tw[:3, 3]
    r = np.linalg.norm(t)
    return np.arctan2(t[1], t[0]), np.arcsin(t[2] / r), r


def rz(phi):
    T = np.eye(4)
    c, s = np.cos(phi), np.sin(phi)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


regs, regs_sil, regs_res, phis = [], [], [], []
for d in E.held_out_objects(Path("data/eval"), "all", 27):
    obj = load_object(d, DataConfig(image_size=64))
    _, files = dataset_format.read_cameras(d)
    ids = [int(i) for i in E.view_order(obj.uid, len(files), 0)[:nv]]
    r = rec.reconstruct([d / files[i]["rgb"] for i in ids])
    out = r.output
    own = out.points_own[0].double().numpy()
    fgp = out.fg_prob[0].numpy() > 0.5
    K = R.model_intrinsics(out)
    q = out.query_means[0].double().numpy()[out.query_opacity[0].numpy() >= 0.1]
    ref = np.concatenate([own[0][fgp[0]], q])
    tree = cKDTree(ref)
    size = np.sqrt(((ref - ref.mean(0)) ** 2).sum(1).mean())
    masks = dilate_masks(fgp, 1)
    c0w = frames.invert_rigid(obj.world_from_cam[ids[0]])
    surf0 = cKDTree(frames.transform_points(c0w, obj.surface_world))
    rng = np.random.default_rng(0)
    rf = ref[rng.choice(len(ref), min(400, len(ref)), replace=False)]
    a0, e0, r0 = orbit(obj.world_from_cam[ids[0]])
    e0 += se * nrng.standard_normal()
    r0 += sr * nrng.standard_normal()
    for k in range(1, nv):
        ak, ek, rk = orbit(obj.world_from_cam[ids[k]])
        ek += se * nrng.standard_normal()
        rk += sr * nrng.standard_normal()
        src = own[k][fgp[k]]
        if len(src) < 10:
            continue
        few = src[rng.choice(len(src), min(300, len(src)), replace=False)]
        dz = obj.depth_z[ids[k]]
        fg = np.isfinite(dz)
        gts = frames.depth_z_to_points_cam_cv(np.where(fg, dz, 0), obj.K_px[ids[k]])[fg]
        grid = np.radians(np.arange(0, 360, 5.0))
        res = []
        for phi in grid:
            T = frames.invert_rigid(W(0, e0, r0)) @ W(phi, ek, rk)
            rs = va.trimmed_residual(few, tree, T, cfg.trim) / size
            sc = va.silhouette_cost(T, few, rf, K[k], K[0], masks[k], masks[0])
            res.append((rs, sc))
        res = np.array(res)

        def reg_of(j):
            T = frames.invert_rigid(W(0, e0, r0)) @ W(grid[j], ek, rk)
            return float(np.median(surf0.query(frames.transform_points(T, gts))[0]))

        regs.append(reg_of(int(np.argmin(res[:, 0] + w_sil * res[:, 1]))))
        regs_sil.append(reg_of(int(np.argmin(res[:, 1]))))
        regs_res.append(reg_of(int(np.argmin(res[:, 0]))))
for name, a in (("combined", regs), ("silhouette only", regs_sil), ("residual only", regs_res)):
    a = np.array(a)
    print(
        f"{name:16s} n={len(a)} reg<0.02 {np.mean(a < 0.02):.2f} <0.03 {np.mean(a < 0.03):.2f} <0.05 {np.mean(a < 0.05):.2f} median {np.median(a):.3f}"
    )
