"""Probe: the trimmed 3D residual of each view against view 0 + queries ("v0+q") and against all other views
("all") with ground-truth poses whose translations are scaled by 0.70..1.30: where it is lowest (8 views,
12 data/eval objects). Quoted in model/reconstruction/known_poses.py."""

import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from polysense.core import dataset_format, frames
from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import known_poses as kp
from polysense.model.reconstruction import reconstruct as R

torch.set_num_threads(2)
rec = R.Reconstructor(
    R.ReconstructConfig(
        checkpoint="model/checkpoints/polysense_small.safetensors", align_views=False, reference="first"
    )
)
grid = np.round(np.arange(0.70, 1.31, 0.05), 2)
print("scale     ", " ".join(f"{g:5.2f}" for g in grid))
best = []
for d in E.held_out_objects(Path("data/eval"), "all", 12):
    cams, files = dataset_format.read_cameras(d)
    ids = [int(i) for i in E.view_order(d.name, len(files), 0)[:8]]
    imgs = [d / files[i]["rgb"] for i in ids]
    T = kp.relative_poses(kp.read_world_from_cam(d / "cameras.json", imgs))
    out = rec.reconstruct(imgs).output
    own = out.points_own[0].double().numpy()
    fg = out.fg_prob[0].numpy() > 0.5
    q = out.query_means[0].double().numpy()[out.query_opacity[0].numpy() >= 0.1]
    pts = [own[i][fg[i]] for i in range(len(own))]
    for name, ref in (("v0+q", np.concatenate([pts[0], q])), ("all", None)):
        res = []
        for s in grid:
            Ts = kp.scale_translations(T, s)
            cl = [frames.transform_points(Ts[i], pts[i]) for i in range(len(pts))]
            r = []
            for i in range(1, len(pts)):
                R_ = ref if ref is not None else np.concatenate([c for j, c in enumerate(cl) if j != i])
                dd = np.sort(cKDTree(R_).query(cl[i])[0])
                r.append(dd[: len(dd) // 2].mean())
            res.append(np.mean(r))
        best.append((name, grid[int(np.argmin(res))]))
        print(f"{d.name[5:15]:10s} {name:4s}", " ".join(f"{x:5.3f}" for x in res))
for n in ("v0+q", "all"):
    print(n, "argmin scales", [b for m, b in best if m == n])
