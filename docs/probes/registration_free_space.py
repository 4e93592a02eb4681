"""Probe: add a free-space (visibility) term to the registration score. A point of view i placed in view 0's
frame must not lie clearly *in front of* view 0's predicted depth where view 0 sees foreground (it would hide
what view 0 sees), and the same for view 0's points seen from view i. Score = registration score +
W x the mean violation fraction; tolerance TOL x depth. Prints the share of views within 0.03 / 0.05 of the
true pose (symmetry-blind) and F@0.05 per view count (consistency filter, the default fusion).
Usage: CK W TOL [N_OBJECTS]"""

import sys
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from polysense.core import frames
from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import reconstruct as R
from polysense.model.reconstruction import view_alignment as va
from polysense.model.reconstruction.silhouette import project_to_pixels
from polysense.model.training.data import DataConfig, load_object

torch.set_num_threads(2)
ck, w_fs, tol = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
nobj = int(sys.argv[4]) if len(sys.argv) > 4 else 27
CUR = {}
orig_sil = va.silhouette_cost


def violation(points_cam0, T, K, depth, fg):
    H, W = fg.shape
    col, row, z = project_to_pixels(points_cam0, T, K)
    ok = (z > 1e-9) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    v = np.zeros(len(z), bool)
    d = depth[row[ok], col[ok]]
    v[ok] = fg[row[ok], col[ok]] & (z[ok] < d * (1.0 - tol))
    return v.mean()


def sil_fs(T, src, ref, K_i, K_0, fg_i, fg_0):
    base = orig_sil(T, src, ref, K_i, K_0, fg_i, fg_0)
    if "depth_i" not in CUR:
        return base
    fs = 0.5 * (
        violation(frames.transform_points(T, src), np.eye(4), K_0, CUR["depth_0"], CUR["fg_0"])
        + violation(ref, T, K_i, CUR["depth_i"], CUR["fg_i"])
    )
    return base + w_fs * fs


va.silhouette_cost = sil_fs
orig_reg = va.register_view


def reg(src, ref, ref_visible, T_init, cfg, rng, sil=None):
    K_i = sil[0]
    i = CUR["K_index"][id(K_i)] if id(K_i) in CUR["K_index"] else None
    if i is not None:
        CUR.update(depth_i=CUR["depth"][i], fg_i=CUR["fg"][i], depth_0=CUR["depth"][0], fg_0=CUR["fg"][0])
    return orig_reg(src, ref, ref_visible, T_init, cfg, rng, sil)


va.register_view = reg
orig_align = va.align_views


def align(points_own, fg_prob, T_pred, q, cfg=None, rng=None, K_px=None, **kw):
    CUR["depth"] = points_own[..., 2]
    CUR["fg"] = fg_prob > 0.5
    K_list = [K_px[i] for i in range(len(K_px))]
    CUR["K_index"] = {id(k): i for i, k in enumerate(K_list)}
    kl = np.empty(len(K_list), object)  # K_px[i] must be the same object each time it is indexed
    for i, k in enumerate(K_list):
        kl[i] = k
    return orig_align(points_own, fg_prob, T_pred, q, cfg=cfg, rng=rng, K_px=kl, **kw)


va.align_views = align
rec = R.Reconstructor(R.ReconstructConfig(checkpoint=ck, reference="first"))
cur = {}
orig_rec = rec.reconstruct


def wrapped(paths, cam0_from_cam=None, progress=None):
    cur["obj"] = load_object(Path(paths[0]).parent.parent, DataConfig(image_size=64))
    cur["ids"] = [int(Path(p).stem) for p in paths]
    return orig_rec(paths, cam0_from_cam=cam0_from_cam)


rec.reconstruct = wrapped
regs = []
orig_realign = R._realign_views


def realign(out, cfg=None):
    out2, info = orig_realign(out, cfg)
    obj, ids = cur["obj"], cur["ids"]
    c0w = frames.invert_rigid(obj.world_from_cam[ids[0]])
    surf0 = cKDTree(frames.transform_points(c0w, obj.surface_world))
    T = out2.cam0_from_cam[0].double().numpy()
    for k in range(1, len(ids)):
        dz = obj.depth_z[ids[k]]
        fg = np.isfinite(dz)
        if fg.sum() >= 3:
            pts = frames.depth_z_to_points_cam_cv(np.where(fg, dz, 0), obj.K_px[ids[k]])[fg]
            regs.append(float(np.median(surf0.query(frames.transform_points(T[k], pts))[0])))
    return out2, info


R._realign_views = realign
recs = []
for d in E.held_out_objects(Path("data/eval"), "all", nobj):
    recs += E.evaluate_object(
        rec,
        d,
        (1, 2, 4, 8),
        E.EvalConfig(dataset=Path("data/eval"), reconstruct=E.ReconstructConfig(reference="first")),
    )
for n in (1, 2, 4, 8):
    print(
        n,
        "F@0.05 %.4f" % np.mean([r["merged"]["fscore@0.05"] for r in recs if r["views"] == n]),
        "count %.0f" % np.mean([r["count_merged"] for r in recs if r["views"] == n]),
    )
a = np.array(regs)
print("views", len(a), "reg<0.03 %.3f <0.05 %.3f median %.3f" % ((a < 0.03).mean(), (a < 0.05).mean(), np.median(a)))
