"""Orbit-family grid registration (look-at prior, zero roll): per view (el_i, daz, depth offset) with a
shared el0, scored by the silhouette cost; estimated distances. Compare with the shipped align_views."""

import sys
import time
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
NV = int(sys.argv[1])
W_RES = float(sys.argv[2])
NOBJ = int(sys.argv[3]) if len(sys.argv) > 3 else 27
rec = R.Reconstructor(
    R.ReconstructConfig(
        checkpoint="model/checkpoints/polysense_small.safetensors", align_views=False, reference="first"
    )
)


def Wl(az, e, r):
    return frames.look_at_world_from_cam_cv(
        r * np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)]), np.zeros(3)
    )


ELS = np.radians(np.arange(-10, 41, 10.0))
AZS = np.radians(np.arange(0, 360, 5.0))
DS = np.array([-0.2, -0.1, 0.0, 0.1, 0.2])


def batched_inside(P, T, K, mask):  # P [N,3] in source frame, T [H,4,4] dst_from_src -> [H,N] bool
    q = np.einsum("hij,nj->hni", T[:, :3, :3], P) + T[:, None, :3, 3]
    z = q[..., 2]
    zz = np.where(z > 1e-9, z, 1.0)
    u = np.floor(K[0, 0] * q[..., 0] / zz + K[0, 2]).astype(np.int64)
    v = np.floor(K[1, 1] * q[..., 1] / zz + K[1, 2]).astype(np.int64)
    H, Wd = mask.shape
    ok = (z > 1e-9) & (u >= 0) & (u < Wd) & (v >= 0) & (v < H)
    out = np.zeros(z.shape, bool)
    out[ok] = mask[v[ok], u[ok]]
    return out


res_new, res_old, res_new_indep = [], [], []
t0 = time.time()
for d in E.held_out_objects(Path("data/eval"), "all", NOBJ):
    obj = load_object(d, DataConfig(image_size=64))
    _, files = dataset_format.read_cameras(d)
    ids = [int(i) for i in E.view_order(obj.uid, len(files), 0)[:NV]]
    out = rec.reconstruct([d / files[i]["rgb"] for i in ids]).output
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
    r0 = 0.5 * (ref[:, 2].min() + ref[:, 2].max())
    med0 = np.median(own[0][fgp[0]][:, 2])
    # shipped registration for comparison
    poses_old, _ = va.align_views(
        own, out.fg_prob[0].numpy(), out.cam0_from_cam[0].double().numpy(), q, rng=np.random.default_rng(0), K_px=K
    )
    per_view = []
    for k in range(1, NV):
        src = own[k][fgp[k]]
        if len(src) < 10:
            per_view.append(None)
            continue
        few = src[rng.choice(len(src), min(150, len(src)), replace=False)]
        rk = np.median(src[:, 2]) + (r0 - med0)
        # hypotheses: cam0_from_cami = inv(W(0,e0,r0)) W(az, ei, rk+dd)
        hyp, keys = [], []
        for a, e0 in enumerate(ELS):
            C0 = frames.invert_rigid(Wl(0, e0, r0))
            for b, ei in enumerate(ELS):
                for c, dd in enumerate(DS):
                    for az in AZS:
                        hyp.append(C0 @ Wl(az, ei, rk + dd))
                        keys.append((a, b, c))
        hyp = np.array(hyp)
        inv = np.linalg.inv(hyp)
        cost = 0.5 * (
            (1 - batched_inside(rf, inv, K[k], masks[k]).mean(1))
            + (1 - batched_inside(few, hyp, K[0], masks[0]).mean(1))
        )
        if W_RES > 0:
            moved = np.einsum("hij,nj->hni", hyp[:, :3, :3], few) + hyp[:, None, :3, 3]
            dist = tree.query(moved.reshape(-1, 3))[0].reshape(len(hyp), -1)
            cost = cost + W_RES * np.sort(dist, 1)[:, : int(0.7 * dist.shape[1])].mean(1) / size
        per_view.append((cost.reshape(len(ELS), -1), hyp.reshape(len(ELS), -1, 4, 4)))
    # shared el0: sum of per-view minima
    valid = [p for p in per_view if p is not None]
    if not valid:
        continue
    tot = sum(p[0].min(1) for p in valid)
    a_best = int(np.argmin(tot))
    dz_list = []
    for j, k in enumerate(range(1, NV)):
        if per_view[j] is None:
            continue
        dz = obj.depth_z[ids[k]]
        g = np.isfinite(dz)
        gts = frames.depth_z_to_points_cam_cv(np.where(g, dz, 0), obj.K_px[ids[k]])[g]
        err = lambda T: float(np.median(surf0.query(frames.transform_points(T, gts))[0]))
        c, h = per_view[j]
        res_new.append(err(h[a_best, int(np.argmin(c[a_best]))]))
        ai, hi = np.unravel_index(int(np.argmin(c)), c.shape)
        res_new_indep.append(err(h[ai, hi]))
        res_old.append(err(poses_old[k]))
for name, a in (("shipped", res_old), ("orbit grid, shared el0", res_new), ("orbit grid, per-view el0", res_new_indep)):
    a = np.array(a)
    print(
        f"{name:26s} n={len(a)} <0.02 {np.mean(a < 0.02):.3f} <0.03 {np.mean(a < 0.03):.3f} <0.05 {np.mean(a < 0.05):.3f} median {np.median(a):.3f}"
    )
print("seconds", time.time() - t0)
