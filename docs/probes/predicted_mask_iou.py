"""Probe: how well the network's predicted masks cover the object, per object of a dataset folder at 8 views
(``polysense eval``'s view order, seed 0): IoU of the predicted foreground (probability > 0.5, the network's grid)
with the ground-truth foreground (GT depth finite, block-averaged to that grid, > 0.5), the worst view and the
mean over views; the 6 worst objects, and the median and mean over all.

``--background grey`` composites each RGBA render over the fixed grey of inference (what ``polysense eval``
does); ``object`` over the object's own mean colour over the 8 views (a low-contrast stress test: the case a
grey object meets over the grey); ``--noise S`` adds Gaussian noise of sigma S to the composite (seeded per
object). ``near-bg`` is the share of foreground pixels within 0.08 of the background colour in every channel.

    python docs/probes/predicted_mask_iou.py data/test9
    python docs/probes/predicted_mask_iou.py data/eval --background object --checkpoint runs/mask/model.safetensors
"""

from __future__ import annotations

import argparse
import zlib
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format
from polysense.core.image_io import composite_on_background, load_image
from polysense.model.evaluation.compare import load_object
from polysense.model.evaluation.evaluate import view_order
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstructor import Reconstructor
from polysense.model.training.data import FIXED_BACKGROUND_RGB


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--background", choices=("grey", "object"), default="grey")
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--all", action="store_true", help="print every object, not only the 6 worst")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rec = Reconstructor(ReconstructConfig(merge=False, checkpoint=args.checkpoint))
    rows = []
    for uid in sorted(p.name for p in args.dataset.iterdir() if (p / "cameras.json").is_file()):
        d = args.dataset / uid
        obj = load_object(d)
        _, files = dataset_format.read_cameras(d)
        ids = [int(i) for i in view_order(obj.uid, len(files), 0)[:8]]
        loaded = [load_image(d / files[i]["rgb"]) for i in ids]
        loaded = [(rgb, np.ones(rgb.shape[:2], np.float32) if a is None else a) for rgb, a in loaded]
        if args.background == "object":
            num = sum((rgb * a[..., None]).reshape(-1, 3).sum(0) for rgb, a in loaded)
            bg = tuple(float(c) for c in num / max(sum(a.sum() for _, a in loaded), 1e-6))
        else:
            bg = FIXED_BACKGROUND_RGB
        rng = np.random.default_rng(zlib.crc32(uid.encode()))
        images = []
        for rgb, a in loaded:
            im = composite_on_background(rgb, a, bg)
            if args.noise > 0:
                im = np.clip(im + rng.normal(0.0, args.noise, im.shape), 0.0, 1.0).astype(np.float32)
            images.append(im)
        r = rec.reconstruct(images)
        ious, near = [], []
        for k, vi in enumerate(ids):
            gt = np.isfinite(obj.depth_z[vi])
            n = r.fg_prob.shape[-1]
            s = gt.shape[0] // n
            gt_s = gt.reshape(n, s, n, s).mean((1, 3)) > 0.5
            pr = r.fg_prob[k] > 0.5
            ious.append((pr & gt_s).sum() / max((pr | gt_s).sum(), 1))
            near.append((np.abs(loaded[k][0][gt] - np.asarray(bg)).max(-1) < 0.08).mean())
        rows.append((min(ious), float(np.mean(ious)), float(np.mean(near)), uid))
    rows.sort(key=lambda t: t[1])
    for m, a, nb, u in rows if args.all else rows[:6]:
        print(f"{u}: worst view IoU {m:.2f}, mean {a:.2f}, near-bg {nb:.2f}")
    means = [a for _, a, _, _ in rows]
    print(
        f"all objects ({args.background} background, noise {args.noise}): median of mean IoU {np.median(means):.3f}, "
        f"mean {np.mean(means):.3f} ± {np.std(means, ddof=1) / np.sqrt(len(means)):.3f}"
    )


if __name__ == "__main__":
    main()
