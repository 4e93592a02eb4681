"""Register complete single-view predictions (pixels + queries, own frame) of view i to view 0's."""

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
NV = int(sys.argv[2])
trim = float(sys.argv[3])
w = float(sys.argv[4])
cfg = va.AlignConfig(trim=trim, silhouette_weight=w)
res = {"current": [], "complete": []}
tt = 0
for d in E.held_out_objects(Path("data/eval"), "all", 14):
    obj = load_object(d, DataConfig(image_size=64))
    _, files = dataset_format.read_cameras(d)
    order = E.view_order(obj.uid, len(files), 0)
    ids = [int(i) for i in order[:NV]]
    paths = [d / files[i]["rgb"] for i in ids]
    r = rec.reconstruct(paths)
    t0 = time.time()
    x = torch.from_numpy(np.stack([v.image for v in rec.views])).permute(0, 3, 1, 2)[:, None]  # [V,1,3,S,S]
    with torch.inference_mode():
        o = rec.model(x)
    own = o.points_own[:, 0].double().numpy()
    fgp = o.fg_prob[:, 0].numpy() > 0.5
    S = own.shape[1]
    K = np.stack(
        [np.array([[f * S, 0, S / 2], [0, f * S, S / 2], [0, 0, 1]]) for f in o.focal_frac[:, 0].double().numpy()]
    )
    masks = dilate_masks(fgp, 1)
    rng = np.random.default_rng(0)
    comp = [np.concatenate([own[k][fgp[k]], o.query_means[k].double().numpy()]) for k in range(NV)]
    vis = [own[k][fgp[k]] for k in range(NV)]
    poses = [np.eye(4)]
    for k in range(1, NV):
        src = comp[k][rng.choice(len(comp[k]), min(800, len(comp[k])), replace=False)]
        rv = va.register_view(src, comp[0], vis[0], np.eye(4), cfg, rng, (K[k], K[0], masks[k], masks[0]))
        poses.append(rv["T"])
    tt += time.time() - t0
    c0w = frames.invert_rigid(obj.world_from_cam[ids[0]])
    tree = cKDTree(frames.transform_points(c0w, obj.surface_world))
    for k in range(1, NV):
        fgk = np.isfinite(obj.depth_z[ids[k]])
        gtsrc = frames.depth_z_to_points_cam_cv(np.where(fgk, obj.depth_z[ids[k]], 0), obj.K_px[ids[k]])[fgk]
        res["current"].append(np.median(tree.query(frames.transform_points(r.cam0_from_cam[k], gtsrc))[0]))
        res["complete"].append(np.median(tree.query(frames.transform_points(poses[k], gtsrc))[0]))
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
print("time per object", tt / 14)
