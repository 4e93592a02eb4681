"""Probe: how far the network's focal is from the true one (pose-free reconstructions of every object of a
dataset folder at 8 views, ``polysense eval``'s view order, seed 0): relative error fx_pred / fx_true - 1.

    python docs/probes/network_focal_error.py data/eval
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format
from polysense.model.evaluation.compare import load_object
from polysense.model.evaluation.evaluate import held_out_objects, view_order
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstructor import Reconstructor


def main() -> None:
    torch.set_num_threads(1)
    rec = Reconstructor(ReconstructConfig())
    rel = []
    for d in held_out_objects(Path(sys.argv[1]), "all", 0):
        obj = load_object(d)
        _, files = dataset_format.read_cameras(d)
        ids = list(view_order(obj.uid, len(files), 0)[:8])
        r = rec.reconstruct([d / files[i]["rgb"] for i in ids])
        rel.append(np.array([c.K_px[0, 0] for c in r.cameras]) / obj.K_px[ids][:, 0, 0] - 1)
    rel = np.concatenate(rel)
    print(
        f"{len(rel)} views: focal relative error mean {rel.mean():+.5f}, RMS {np.sqrt((rel**2).mean()):.5f}, "
        f"max |.| {np.abs(rel).max():.5f}"
    )


if __name__ == "__main__":
    main()
