"""Probe: polysense eval with ground-truth poses on data/eval, their translations scaled by a fixed factor or
fitted ("auto"): F@0.05 at 1 / 2 / 4 / 8 views. Usage: SCALE|auto N_OBJECTS."""

import sys
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch

from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import reconstruct as R

torch.set_num_threads(2)
mode = sys.argv[1]
n = int(sys.argv[2])
rec = R.Reconstructor(
    R.ReconstructConfig(checkpoint="model/checkpoints/polysense_small.safetensors", reference="first")
)
orig = rec.reconstruct
rec.reconstruct = lambda imgs, progress=None, cam0_from_cam=None: orig(
    imgs, progress, cam0_from_cam, None if mode == "auto" else float(mode)
)
cfg = E.EvalConfig(dataset=Path("data/eval"), oracle_poses=True, reconstruct=E.ReconstructConfig(reference="first"))
recs = []
for d in E.held_out_objects(Path("data/eval"), "all", n):
    recs += E.evaluate_object(rec, d, (1, 2, 4, 8), cfg)
print(
    mode,
    " ".join("%.3f" % np.mean([r["merged"]["fscore@0.05"] for r in recs if r["views"] == v]) for v in (1, 2, 4, 8)),
)
