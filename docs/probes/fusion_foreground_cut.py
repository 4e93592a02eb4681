"""Probe: drop pixel Gaussians whose foreground probability is below THR before fusion (registered poses,
polysense eval on data/eval). Usage: THR OUT."""

import sys
import warnings

warnings.filterwarnings("ignore")
import dataclasses
from pathlib import Path

import torch

from polysense.model import network as N
from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import reconstruct as R

thr = float(sys.argv[1])
orig = N.pixel_gaussian_set


def pgs(out, item=0, include_queries=True, min_opacity=0.0):
    fg = out.fg_prob
    out2 = dataclasses.replace(
        out, pixel_opacity=torch.where(fg >= thr, out.pixel_opacity, torch.zeros_like(out.pixel_opacity))
    )
    return orig(out2, item, include_queries, min_opacity)


R.pixel_gaussian_set = pgs
E.run_eval(
    E.EvalConfig(
        dataset=Path(sys.argv[3] if len(sys.argv) > 3 else "data/eval"),
        out=Path(sys.argv[2]),
        split="all",
        reconstruct=E.ReconstructConfig(reference="first"),
    )
)
