"""Probe: a cross-view *support* filter in place of merge.consistency_filter: a Gaussian of view >= 1 is kept
when it lies within 1 footprint of a Gaussian of any *other* view (view 0 above opacity 0.1 and the queries
included), so surface that two registered views agree on survives even where view 0 and the queries have
nothing. Runs `polysense eval` with it; arguments are eval's
(docs/notes/0008: --dataset data/eval --split all --out out/probe_support)."""

import sys

import numpy as np
import torch
from scipy.spatial import cKDTree

import polysense.model.reconstruction.merge as M


def support_filter(g, footprints=1.0, ref_min_opacity=0.1, k=16):
    if footprints <= 0 or len(g) == 0:
        return g
    vi = g.view_index.cpu().numpy()
    op = g.opacities.cpu().numpy()
    pts = g.means.double().cpu().numpy()
    ref_idx = np.flatnonzero(((vi <= 0) & (op >= ref_min_opacity)) | (vi > 0))
    cand = np.flatnonzero(vi > 0)
    keep = vi <= 0
    if cand.size == 0:
        return g
    tol = footprints * np.maximum(g.footprint.double().cpu().numpy(), 1e-6)
    tree = cKDTree(pts[ref_idx])
    d, j = tree.query(pts[cand], k=k, distance_upper_bound=float(tol[cand].max()))
    jj = np.where(np.isfinite(d), j, 0)
    other = (vi[ref_idx][jj] != vi[cand][:, None]) & np.isfinite(d) & (d < tol[cand][:, None])
    keep[cand] = other.any(1)
    return g.index(torch.from_numpy(keep))


M.consistency_filter = support_filter
from polysense.model.evaluation import evaluate

raise SystemExit(evaluate.cli_main(sys.argv[1:]))
