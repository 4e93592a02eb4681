"""Probe: with ground-truth poses, rescale each view's depth along its rays (1 % grid in 0.85-1.15) to best fit
the reference by the trimmed nearest-neighbour residual, then fuse as usual (polysense eval --oracle-poses on
data/eval). Usage: TRIM OUT [queries]; with "queries" the reference is view 0's points + the query Gaussians
(trim 0.7 was the version first tried), else view 0's points only."""

import dataclasses
import sys
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import reconstruct as R
from polysense.model.reconstruction import view_alignment as va

trim = float(sys.argv[1])
out_dir = sys.argv[2]
orig = R.with_poses


def wp(out, T):
    own = out.points_own[0].double().numpy()
    fg = out.fg_prob[0].numpy() > 0.5
    ref = own[0][fg[0]]
    if len(sys.argv) > 3 and sys.argv[3] == "queries":
        ref = np.concatenate([ref, out.query_means[0].double().numpy()[out.query_opacity[0].numpy() >= 0.1]])
    if len(ref) < 10:
        return orig(out, T)
    tree = cKDTree(ref)
    Tn = T[0].double().numpy()
    s = np.ones(own.shape[0])
    grid = np.linspace(0.85, 1.15, 31)
    rng = np.random.default_rng(0)
    for k in range(1, own.shape[0]):
        src = own[k][fg[k]]
        if len(src) < 10:
            continue
        src = src[rng.choice(len(src), min(800, len(src)), replace=False)]
        s[k] = grid[int(np.argmin([va.trimmed_residual(g * src, tree, Tn[k], trim) for g in grid]))]
    st = torch.from_numpy(s).to(out.points_own.dtype)[None, :, None, None, None]
    out = dataclasses.replace(out, points_own=out.points_own * st, pixel_scales=out.pixel_scales * st)
    return orig(out, T)


R.with_poses = wp
E.run_eval(
    E.EvalConfig(
        dataset=Path("data/eval"),
        out=Path(out_dir),
        split="all",
        oracle_poses=True,
        reconstruct=E.ReconstructConfig(reference="first"),
    )
)
