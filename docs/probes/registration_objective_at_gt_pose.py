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

torch.set_num_threads(1)
rec = R.Reconstructor(R.ReconstructConfig(checkpoint=sys.argv[1], align_views=True, reference="first"))
cfg = va.AlignConfig()
rows = []
for d in E.held_out_objects(Path("data/eval"), "all", 10):
    obj = load_object(d, DataConfig(image_size=64))
    _, files = dataset_format.read_cameras(d)
    order = E.view_order(obj.uid, len(files), 0)
    ids = [int(i) for i in order[:4]]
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
    surf0 = frames.transform_points(c0w, obj.surface_world)
    for k in range(1, 4):
        T_gt = c0w @ obj.world_from_cam[ids[k]]
        src = own[k][fgp[k]]
        few = src[np.random.default_rng(0).choice(len(src), min(150, len(src)), replace=False)]
        rf = ref[np.random.default_rng(0).choice(len(ref), min(400, len(ref)), replace=False)]

        def sc(T):
            return va.trimmed_residual(src, tree, T, cfg.trim) / size, va.silhouette_cost(
                T, few, rf, K[k], K[0], masks[k], masks[0]
            )

        g = sc(T_gt)
        c = sc(r.cam0_from_cam[k])
        gtsrc = frames.depth_z_to_points_cam_cv(
            np.where(np.isfinite(obj.depth_z[ids[k]]), obj.depth_z[ids[k]], 0), obj.K_px[ids[k]]
        )[np.isfinite(obj.depth_z[ids[k]])]
        reg = np.median(cKDTree(surf0).query(frames.transform_points(r.cam0_from_cam[k], gtsrc))[0])
        rows.append((g[0], g[1], c[0], c[1], reg, obj.family))
        print(
            f"{obj.family:10s} view{k}: GT resid {g[0]:.3f} sil {g[1]:.3f} | chosen resid {c[0]:.3f} sil {c[1]:.3f} | reg_err {reg:.3f}"
        )
a = np.array([r[:5] for r in rows], float)
print(
    "mean GT score",
    (a[:, 0] + a[:, 1]).mean(),
    "chosen",
    (a[:, 2] + a[:, 3]).mean(),
    "reg_err median",
    np.median(a[:, 4]),
    "frac<0.05",
    (a[:, 4] < 0.05).mean(),
)
# diagnostics for the last object
print("--- last object", obj.family)
for k in range(4):
    T_gt = c0w @ obj.world_from_cam[ids[k]]
    src = own[k][fgp[k]]
    dd = cKDTree(surf0).query(frames.transform_points(T_gt, src))[0]
    print("view", k, "pred own points posed with GT -> GT surface median", np.median(dd), "n", len(src))
print("queries -> GT surface median", np.median(cKDTree(surf0).query(q)[0]), "n", len(q), "size", size)
