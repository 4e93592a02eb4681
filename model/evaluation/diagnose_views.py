"""Per-view geometry quality of a checkpoint: foreground IoU, depth error and depth relief, view 0 vs the others.

    python -m polysense.model.evaluation.diagnose_views --dataset data/test [--checkpoint PATH] [--views 4] [--max-objects 0]

For every object (all splits) the first ``--views`` views of the evaluation's fixed view order
(:func:`polysense.model.evaluation.evaluate.view_order`) are reconstructed; per view, on the ground-truth foreground
pixels at the model's resolution:

* ``fg_iou``: IoU of the predicted foreground (probability > 0.5) against the GT coverage;
* ``threshold_iou``: the same for a non-learned baseline, colour distance > 0.02 to the known grey background
  the images were composited over (what a segmentation head should at least match on these renders);
* ``depth_err``: mean |z_pred - z_gt| in object units (z in the view's own camera, no scale alignment: the
  model predicts absolute depth);
* ``relief_err``: the same after subtracting each map's median (the object's shape along the ray);
* ``relief_std_pred`` / ``relief_std_gt``: the spread of the depth about its median (a flat, billboard-like
  prediction shows as a small predicted spread).

Nothing here needs poses: it measures what each view's own-frame prediction gets right.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

COLUMNS = ("fg_iou", "threshold_iou", "depth_err", "relief_err", "relief_std_pred", "relief_std_gt")


def view_rows(checkpoint: str | None, dataset: Path, views: int, max_objects: int = 0) -> list[dict]:
    from polysense.core import dataset_format
    from polysense.model.evaluation.evaluate import held_out_objects, view_order
    from polysense.model.reconstruction.reconstruct import ReconstructConfig, Reconstructor
    from polysense.model.training.data import FIXED_BACKGROUND_RGB, DataConfig, load_object

    rec = Reconstructor(ReconstructConfig(checkpoint=checkpoint, reference="first"))
    rows = []
    for d in held_out_objects(dataset, "all", max_objects):
        obj = load_object(d, DataConfig(image_size=rec.cfg.image_size))
        _, files = dataset_format.read_cameras(d)
        ids = [int(i) for i in view_order(obj.uid, len(files), 0)[:views]]
        r = rec.reconstruct([d / files[i]["rgb"] for i in ids])
        for k, vi in enumerate(ids):
            gt = obj.depth_z[vi]
            fg = np.isfinite(gt)
            if fg.sum() < 3:
                continue
            pz, gz = r.depth_z[k][fg].astype(np.float64), gt[fg].astype(np.float64)
            rp, rg = pz - np.median(pz), gz - np.median(gz)
            pred_fg = r.fg_prob[k] > 0.5
            thr = np.abs(r.colors_rgb[k] - np.asarray(FIXED_BACKGROUND_RGB, np.float32)).max(-1) > 0.02
            rows.append(
                {
                    "uid": obj.uid,
                    "view": k,
                    "fg_iou": float((pred_fg & fg).sum() / max(1, (pred_fg | fg).sum())),
                    "threshold_iou": float((thr & fg).sum() / max(1, (thr | fg).sum())),
                    "depth_err": float(np.abs(pz - gz).mean()),
                    "relief_err": float(np.abs(rp - rg).mean()),
                    "relief_std_pred": float(rp.std()),
                    "relief_std_gt": float(rg.std()),
                }
            )
    return rows


def summary_table(rows: list[dict]) -> str:
    lines = ["| views | n | " + " | ".join(COLUMNS) + " |", "|---|---:|" + "---:|" * len(COLUMNS)]
    for name, sel in (("view 0", lambda r: r["view"] == 0), ("views 1..", lambda r: r["view"] > 0)):
        rs = [r for r in rows if sel(r)]
        if rs:
            lines.append(
                f"| {name} | {len(rs)} | " + " | ".join(f"{np.mean([r[c] for r in rs]):.3f}" for c in COLUMNS) + " |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m polysense.model.evaluation.diagnose_views", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--max-objects", type=int, default=0)
    args = ap.parse_args(argv)
    print(summary_table(view_rows(args.checkpoint, args.dataset, args.views, args.max_objects)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
