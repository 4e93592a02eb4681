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

torch.set_num_threads(1)
rec = R.Reconstructor(R.ReconstructConfig(checkpoint=sys.argv[1], align_views=True, reference="first"))
rec_net = R.Reconstructor(R.ReconstructConfig(checkpoint=sys.argv[1], align_views=False, reference="first"))
NV = int(sys.argv[2])
trim = float(sys.argv[3])
w = float(sys.argv[4])
cfg = va.AlignConfig(trim=trim, silhouette_weight=w, azimuth_steps=12, tilts_deg=(-30, 0, 30), refine_top=3)
res = {"current": [], "pairs": [], "network": [], "orbit_prior_random": []}
tt = 0
for d in E.held_out_objects(Path("data/eval"), "all", 14):
    obj = load_object(d, DataConfig(image_size=64))
    _, files = dataset_format.read_cameras(d)
    order = E.view_order(obj.uid, len(files), 0)
    ids = [int(i) for i in order[:NV]]
    r = rec.reconstruct([d / files[i]["rgb"] for i in ids])
    out = r.output
    out_net = rec_net.reconstruct([d / files[i]["rgb"] for i in ids]).output
    own = out.points_own[0].double().numpy()
    fgp = out.fg_prob[0].numpy() > 0.5
    K = R.model_intrinsics(out)
    masks = dilate_masks(fgp, 1)
    rng = np.random.default_rng(0)
    P = [own[k][fgp[k]] for k in range(NV)]
    P = [p[rng.choice(len(p), min(400, len(p)), replace=False)] if len(p) else p for p in P]
    t0 = time.time()
    pair = {}
    for i in range(NV):
        for j in range(NV):
            if i == j or len(P[i]) < 10 or len(P[j]) < 10:
                continue
            if (j, i) in pair:  # reuse inverse
                T, s = pair[(j, i)]
                pair[(i, j)] = (frames.invert_rigid(T), s)
                continue
            rv = va.register_view(P[j], P[i], P[i], np.eye(4), cfg, rng, (K[j], K[i], masks[j], masks[i]))
            pair[(i, j)] = (rv["T"], rv["score"])  # cam_i_from_cam_j
    # Prim from view 0
    placed = {0: np.eye(4)}
    while len(placed) < NV:
        best = None
        for i in placed:
            for j in range(NV):
                if j in placed or (i, j) not in pair:
                    continue
                if best is None or pair[(i, j)][1] < best[0]:
                    best = (pair[(i, j)][1], i, j)
        if best is None:
            break
        _, i, j = best
        placed[j] = placed[i] @ pair[(i, j)][0]
    tt += time.time() - t0
    c0w = frames.invert_rigid(obj.world_from_cam[ids[0]])
    surf0 = frames.transform_points(c0w, obj.surface_world)
    tree = cKDTree(surf0)
    for k in range(1, NV):
        fgk = np.isfinite(obj.depth_z[ids[k]])
        gtsrc = frames.depth_z_to_points_cam_cv(np.where(fgk, obj.depth_z[ids[k]], 0), obj.K_px[ids[k]])[fgk]
        res["current"].append(np.median(tree.query(frames.transform_points(r.cam0_from_cam[k], gtsrc))[0]))
        res["network"].append(
            np.median(tree.query(frames.transform_points(out_net.cam0_from_cam[0, k].double().numpy(), gtsrc))[0])
        )
        az = np.random.default_rng(k).uniform(0, 2 * np.pi)
        Rr = va.Rotation.from_rotvec([0, -az, 0]).as_matrix()
        Tr = np.eye(4)
        c = np.array([0, 0, 1.85])
        Tr[:3, :3] = Rr
        Tr[:3, 3] = c - Rr @ c
        res["orbit_prior_random"].append(np.median(tree.query(frames.transform_points(Tr, gtsrc))[0]))
        if k in placed:
            res["pairs"].append(np.median(tree.query(frames.transform_points(placed[k], gtsrc))[0]))
for k, v in res.items():
    v = np.array(v)
    print(
        k,
        "median reg",
        np.median(v).round(4),
        "frac<0.03",
        (v < 0.03).mean().round(3),
        "frac<0.05",
        (v < 0.05).mean().round(3),
    )
print("pairs time per object", tt / 14)
