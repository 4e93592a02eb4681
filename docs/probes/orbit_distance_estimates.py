"""Probe: how well each view's camera distance to the object centre is estimated from one-view predictions
(4 views per data/eval object, true distance from the GT pose). Prints mean / median error per estimator."""

import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format
from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import reconstruct as R
from polysense.model.training.data import DataConfig, load_object

torch.set_num_threads(2)
rec = R.Reconstructor(
    R.ReconstructConfig(
        checkpoint="model/checkpoints/polysense_small.safetensors", align_views=False, reference="first"
    )
)
rows = []
for d in E.held_out_objects(Path("data/eval"), "all", 27):
    obj = load_object(d, DataConfig(image_size=64))
    _, files = dataset_format.read_cameras(d)
    ids = [int(i) for i in E.view_order(obj.uid, len(files), 0)[:4]]
    for i in ids:
        out = rec.reconstruct([d / files[i]["rgb"]]).output
        own = out.points_own[0, 0].double().numpy()
        fg = out.fg_prob[0, 0].numpy() > 0.5
        q = out.query_means[0].double().numpy()[out.query_opacity[0].numpy() >= 0.1]
        vis = own[fg]
        comp = np.concatenate([vis, q])
        t = obj.world_from_cam[i][:3, 3]
        r = np.linalg.norm(t)
        el = np.degrees(np.arcsin(t[2] / r))
        dz = obj.depth_z[i]
        gfg = np.isfinite(dz)
        rows.append(
            [
                r,
                el,
                np.median(dz[gfg]),
                np.median(vis[:, 2]),
                comp.mean(0)[2],
                0.5 * (comp[:, 2].min() + comp[:, 2].max()),
                q.mean(0)[2],
                *q.mean(0)[:2],
            ]
        )
a = np.array(rows)
np.save("/tmp/p/dist.npy", a)
r = a[:, 0]
print("n", len(a), "r std", r.std())
print(
    "pred median depth vs GT median depth: mean abs",
    np.abs(a[:, 3] - a[:, 2]).mean(),
    "ratio",
    np.median(a[:, 3] / a[:, 2]),
)
for name, col in (
    ("gt median depth", 2),
    ("pred median depth", 3),
    ("complete centroid z", 4),
    ("complete bbox z", 5),
    ("query centroid z", 6),
):
    off = np.median(r - a[:, col])
    err = np.abs(a[:, col] + off - r)
    print(
        f"{name:22s} offset {off:+.3f}  mean abs err {err.mean():.3f}  median {np.median(err):.3f}  <0.05 {np.mean(err < 0.05):.2f}"
    )
print("query centroid xy mean abs", np.abs(a[:, 7:9]).mean(0))
