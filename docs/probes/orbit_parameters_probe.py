"""Probe: can the frozen trunk tell each view's elevation and camera distance? Ridge regression on the camera
token, the mean patch token and a few geometry statistics of single-view runs on data/train; MAE on data/eval
against predicting the training mean. Usage: CK."""

import sys
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format
from polysense.model import checkpoint as C
from polysense.model.evaluation import evaluate as E
from polysense.model.training.data import DataConfig, load_object

torch.set_num_threads(2)
model, cfg = C.load_model(sys.argv[1], "cpu")
feats = {}


def hook(mod, inp, out):
    feats["tok"] = out


model.norm.register_forward_hook(hook)


def extract(root, nmax):
    X, Y = [], []
    for d in E.held_out_objects(Path(root), "all", nmax):
        obj = load_object(d, DataConfig(image_size=64))
        imgs = torch.from_numpy(obj.rgb_premul.astype(np.float32))  # [V,H,W,3]?
        x = imgs.permute(0, 3, 1, 2)[:, None]  # each view alone: B=V, V=1
        with torch.inference_mode():
            out = model(x)
        tok = feats["tok"]
        f = torch.cat([tok[:, 0], tok[:, 1:].mean(1)], 1).numpy()
        fg = out.fg_prob[:, 0].numpy()
        z = out.points_own[:, 0, ..., 2].numpy()
        n = out.normals_own[:, 0].numpy()
        extra = []
        for v in range(len(fg)):
            w = fg[v] / (fg[v].sum() + 1e-6)
            extra.append([(w * z[v]).sum(), fg[v].sum() / 4096, *(w[..., None] * n[v]).sum((0, 1))])
        X.append(np.concatenate([f, np.array(extra)], 1))
        t = obj.world_from_cam[:, :3, 3]
        r = np.linalg.norm(t, axis=1)
        Y.append(np.stack([np.arcsin(t[:, 2] / r), r], 1))
    return np.concatenate(X), np.concatenate(Y)


Xtr, Ytr = extract("data/train", 450)
Xev, Yev = extract("data/eval", 27)
print(
    Xtr.shape,
    Xev.shape,
    "elev range",
    np.degrees(Ytr[:, 0].min()),
    np.degrees(Ytr[:, 0].max()),
    "r",
    Ytr[:, 1].min(),
    Ytr[:, 1].max(),
)
mu, sd = Xtr.mean(0), Xtr.std(0) + 1e-6
A = np.c_[(Xtr - mu) / sd, np.ones(len(Xtr))]
B = np.c_[(Xev - mu) / sd, np.ones(len(Xev))]
for lam in (1.0, 10.0, 100.0):
    W = np.linalg.solve(A.T @ A + lam * np.eye(A.shape[1]), A.T @ Ytr)
    P = B @ W
    print(
        lam,
        "elev MAE deg %.2f (const %.2f)"
        % (np.degrees(np.abs(P[:, 0] - Yev[:, 0]).mean()), np.degrees(np.abs(Yev[:, 0] - Ytr[:, 0].mean()).mean())),
        "r MAE %.3f (const %.3f)" % (np.abs(P[:, 1] - Yev[:, 1]).mean(), np.abs(Yev[:, 1] - Ytr[:, 1].mean()).mean()),
    )
np.savez("/tmp/orbit_parameters_features.npz", Xtr=Xtr, Ytr=Ytr, Xev=Xev, Yev=Yev)
