import sys
import time
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage

from polysense.core import dataset_format, frames
from polysense.model.evaluation import evaluate as E
from polysense.model.evaluation import metrics as M
from polysense.model.reconstruction import reconstruct as R
from polysense.model.reconstruction import view_alignment as va
from polysense.model.reconstruction.silhouette import project_to_pixels
from polysense.model.training.data import DataConfig, load_object

torch.set_num_threads(2)
rec = R.Reconstructor(R.ReconstructConfig(checkpoint=sys.argv[1], reference="first"))
NGRID = int(sys.argv[2]) if len(sys.argv) > 2 else 24


def make_grid(centre, half, n):
    ax = np.linspace(-half, half, n)
    return np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3) + centre


def inside_all(g, T, K, masks):
    H, W = masks.shape[1:]
    ins_all = []
    for k in range(len(T)):
        c, r, z = project_to_pixels(g, T[k], K[k])
        ok = (z > 0) & (c >= 0) & (c < W) & (r >= 0) & (r < H)
        ins = np.zeros(len(g), bool)
        ins[ok] = masks[k][r[ok], c[ok]]
        ins_all.append((ins, c, r, ok))
    return ins_all


def coherence(g, T, K, masks):
    H, W = masks.shape[1:]
    ia = inside_all(g, T, K, masks)
    hull = np.logical_and.reduce([x[0] for x in ia])
    s = []
    for k, (ins, c, r, ok) in enumerate(ia):
        sel = hull & ok
        cov = np.zeros((H, W), bool)
        cov[r[sel], c[sel]] = True
        cov = ndimage.binary_dilation(cov, iterations=1)
        m = masks[k]
        s.append((cov & m).sum() / max(1, (cov | m).sum()))
    return float(np.mean(s))


def optimise(T, K, masks, own, passes=2):
    V = len(T)
    T = T.copy()
    pts0 = own[0][masks[0]]
    centre = np.array([pts0[:, 0].mean(), pts0[:, 1].mean(), np.median(pts0[:, 2]) + 0.25])
    g = make_grid(centre, 0.75, NGRID)
    cfg = va.AlignConfig(azimuth_steps=24, tilts_deg=(-20.0, 0.0, 20.0))
    best = coherence(g, T, K, masks)
    for _ in range(passes):
        for k in range(1, V):
            pk = own[k][masks[k]]
            if len(pk) < 10:
                continue
            ck = np.array([pk[:, 0].mean(), pk[:, 1].mean(), np.median(pk[:, 2]) + 0.25])
            for Tc in va.orbit_hypotheses(ck, centre, cfg):
                T2 = T.copy()
                T2[k] = Tc
                s = coherence(g, T2, K, masks)
                if s > best + 1e-6:
                    best, T = s, T2
    return T, best


res = {}
t_all = 0
for d in E.held_out_objects(Path(sys.argv[3] if len(sys.argv) > 3 else "data/eval"), "all", 14):
    meta = __import__("json").loads((d / "meta.json").read_text())
    obj = load_object(d, DataConfig(image_size=64))
    _, files = dataset_format.read_cameras(d)
    mesh = E._gt_mesh(d, meta)
    rng = np.random.default_rng(0)
    gt, _ = M.sample_mesh_points(mesh, 8192, rng)
    size = float((mesh.bounds[1] - mesh.bounds[0]).max())
    order = E.view_order(obj.uid, len(files), 0)
    for n in (1, 2, 4, 8):
        ids = [int(i) for i in order[:n]]
        paths = [d / files[i]["rgb"] for i in ids]
        r = rec.reconstruct(paths)
        out = {}
        variants = {"default": r}
        if n > 1:
            t0 = time.time()
            T, sc = optimise(r.cam0_from_cam, r.K_model_px, r.fg_prob > 0.5, r.output.points_own[0].double().numpy())
            t_all += time.time() - t0
            variants["coh_carve"] = rec.reconstruct(paths, cam0_from_cam=T)
        else:
            variants["coh_carve"] = r
        fg0 = np.isfinite(obj.depth_z[ids[0]])
        gtc = frames.depth_z_to_points_world(
            np.where(fg0, obj.depth_z[ids[0]], 0), obj.K_px[ids[0]], obj.world_from_cam[ids[0]]
        )[fg0]
        for name, rr in variants.items():
            mp, _ = M.sample_gaussian_points(rr.gaussians, 8192, rng)
            sim = M.align_prediction(rr.output.points_cam0[0, 0].double().numpy()[fg0], gtc, mp, gt)
            res.setdefault((name, n), []).append(M.chamfer_fscore(M.apply_similarity(sim, mp), gt, size)["fscore@0.05"])
for name in ("default", "coh_carve"):
    print(name, [round(float(np.mean(res[(name, n)])), 3) for n in (1, 2, 4, 8)])
print("opt time total", t_all)
