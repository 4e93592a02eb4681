import sys
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage

from polysense.core import dataset_format, frames
from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import reconstruct as R
from polysense.model.reconstruction.silhouette import project_to_pixels
from polysense.model.training.data import DataConfig, load_object

torch.set_num_threads(2)
rec = R.Reconstructor(R.ReconstructConfig(checkpoint=sys.argv[1], reference="first"))
NV = int(sys.argv[2])


def coherence(T, K, masks, centre, half, n=40):
    ax = np.linspace(-half, half, n)
    g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3) + centre
    H, W = masks.shape[1:]
    inside = np.ones(len(g), bool)
    proj = []
    for k in range(len(T)):
        c, r, z = project_to_pixels(g, T[k], K[k])
        ok = (z > 0) & (c >= 0) & (c < W) & (r >= 0) & (r < H)
        ins = np.zeros(len(g), bool)
        ins[ok] = masks[k][r[ok], c[ok]]
        inside &= ins
        proj.append((c, r, ok))
    scores = []
    for k in range(len(T)):
        c, r, ok = proj[k]
        sel = inside & ok
        cov = np.zeros((H, W), bool)
        cov[r[sel], c[sel]] = True
        cov = ndimage.binary_dilation(cov, iterations=1)
        m = masks[k]
        scores.append((cov & m).sum() / max(1, (cov | m).sum()))
    return float(np.mean(scores))


rows = []
for d in E.held_out_objects(Path("data/eval"), "all", 14):
    obj = load_object(d, DataConfig(image_size=64))
    _, files = dataset_format.read_cameras(d)
    order = E.view_order(obj.uid, len(files), 0)
    ids = [int(i) for i in order[:NV]]
    r = rec.reconstruct([d / files[i]["rgb"] for i in ids])
    masks = r.fg_prob > 0.5
    K = r.K_model_px
    T_gt = frames.ref_from_cam(obj.world_from_cam[ids[0]], obj.world_from_cam[ids])
    pts = r.output.points_own[0, 0].double().numpy()[masks[0]]
    centre = np.array([0, 0, np.median(pts[:, 2]) + 0.25])
    half = 0.8
    cg, cr = coherence(T_gt, K, masks, centre, half), coherence(r.cam0_from_cam, K, masks, centre, half)
    rows.append((cg, cr))
    print(obj.family, round(cg, 3), round(cr, 3))
a = np.array(rows)
print("GT", a[:, 0].mean(), "registered", a[:, 1].mean(), "GT better frac", (a[:, 0] > a[:, 1]).mean())
