"""Probe: how well the network's predicted masks cover the object, per object of a dataset folder at 8 views
(``polysense eval``'s view order, seed 0): IoU of the predicted foreground (probability > 0.5, the network's grid)
with the ground-truth foreground (GT depth finite, block-averaged to that grid, > 0.5), the worst view and the
mean over views; the 6 worst objects and the median over all.

    python docs/probes/predicted_mask_iou.py data/test9
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format
from polysense.model.evaluation.compare import load_object
from polysense.model.evaluation.evaluate import view_order
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstructor import Reconstructor


def main() -> None:
    torch.set_num_threads(1)
    rec = Reconstructor(ReconstructConfig(merge=False))
    allv = []
    root = Path(sys.argv[1])
    for uid in sorted(p.name for p in root.iterdir() if (p / "cameras.json").is_file()):
        d = root / uid
        obj = load_object(d)
        cams, files = dataset_format.read_cameras(d)
        ids = [int(i) for i in view_order(obj.uid, len(files), 0)[:8]]
        r = rec.reconstruct([d / files[i]["rgb"] for i in ids])
        ious = []
        for k, vi in enumerate(ids):
            gt = np.isfinite(obj.depth_z[vi])
            s = gt.shape[0] // r.fg_prob.shape[-1]
            gt_s = gt.reshape(r.fg_prob.shape[-1], s, r.fg_prob.shape[-1], s).mean((1, 3)) > 0.5
            pr = r.fg_prob[k] > 0.5
            ious.append((pr & gt_s).sum() / max((pr | gt_s).sum(), 1))
        allv.append((min(ious), np.mean(ious), uid))
    allv.sort()
    for m, a, u in allv[:6]:
        print(f"{u}: worst view IoU {m:.2f}, mean {a:.2f}")
    print(f"all objects: median of mean IoU {np.median([a for _, a, _ in allv]):.2f}")


if __name__ == "__main__":
    main()
