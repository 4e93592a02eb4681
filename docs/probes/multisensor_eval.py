"""Multi-sensor inputs, measured: the same fine-tune with RGB only, with DoLP / AoLP, and with sparse LiDAR depth.

    .venv/bin/python docs/probes/multisensor_eval.py data/sens_train runs/sens_rgb runs/sens_pol runs/sens_lidar \
        --out docs/multisensor.md

Each run folder is a ``polysense train`` run (its ``train_config.json`` names the sensors, ``model.safetensors``
the weights). Scored on the dataset's held-out split (the training split rule: never trained on), 4 views per
object (the same views, fixed grey background, for every run), per object:

* **normal error**: mean angle (deg) between the predicted per-pixel normals and the ground truth on the
  ground-truth foreground (own camera frames);
* **point error**: mean distance of the predicted per-pixel points to the ground-truth ones (own frames,
  object units: the largest side is 1);
* **F@0.05 / F@0.02** of the per-pixel points on predicted foreground (probability > 0.5), placed with the
  ground-truth poses, against the ground-truth surface points, with no alignment at all: the ground-truth poses
  fix frame and scale, and the network predicts depth in the dataset's units.

Rows: all held-out objects, and those with a glass or metal part (what polarization should help with).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from polysense.model import checkpoint as ckpt
from polysense.model.evaluation import metrics as M
from polysense.model.training.data import DataConfig, ObjectDataset, collate
from polysense.model.training.losses import own_frame_targets

VIEWS = 4


def score_run(run: Path, dataset: Path, objects: int) -> tuple[str, list[dict]]:
    tcfg = json.loads((run / "train_config.json").read_text())
    sensors = tuple(tcfg["data"]["sensors"])
    model, mcfg = ckpt.load_model(run / "model.safetensors", "cpu")
    dcfg = DataConfig(image_size=mcfg.image_size, sensors=sensors, background="fixed", max_objects=objects)
    ds = ObjectDataset((str(dataset),), dcfg, "val", progress=False)
    rows = []
    for i in range(len(ds)):
        obj = ds.objects[i]
        batch = collate([ds[(i, 0, VIEWS)]])
        with torch.inference_mode():
            out = model(batch["images"])
        gt_p, gt_n = own_frame_targets(batch)
        valid = batch["valid"][0]
        fgt = valid & (batch["fg"][0] > 0.5)
        cos = (out.normals_own[0] * torch.nn.functional.normalize(gt_n[0], dim=-1)).sum(-1).clamp(-1, 1)
        normal_deg = float(torch.rad2deg(torch.arccos(cos[fgt])).mean())
        point_err = float((out.points_own[0] - gt_p[0]).norm(dim=-1)[fgt].mean())
        R, t = batch["cam0_from_cam"][0, :, :3, :3], batch["cam0_from_cam"][0, :, :3, 3]
        pts = torch.einsum("vij,vhwj->vhwi", R, out.points_own[0]) + t[:, None, None, :]
        pred = pts[out.fg_prob[0] > 0.5].double().numpy()
        surf = batch["surface_cam0"][0].double().numpy()
        f = M.chamfer_fscore(pred, surf, 1.0) if len(pred) else {"fscore@0.05": 0.0, "fscore@0.02": 0.0}
        cats = set(obj.categories)
        rows.append(
            {
                "uid": obj.uid,
                "glass_or_metal": bool(cats & {"glass", "metal"}),
                "normal_deg": normal_deg,
                "point_err": point_err,
                "f05": float(f["fscore@0.05"]),
                "f02": float(f["fscore@0.02"]),
            }
        )
    w = model.patch_embed.weight.detach().abs()  # input channels: RGB, extra sensors, background cue
    extra = w.shape[1] - 3 - int(mcfg.background_cue)
    if extra > 0:
        print(
            f"{run}: mean |weight| of the patch embedding on RGB {float(w[:, :3].mean()):.4f}, "
            f"on the {extra} sensor channels {float(w[:, 3 : 3 + extra].mean()):.4f}"
        )
    return "+".join(("rgb", *sensors)), rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--objects", type=int, default=0, help="first N held-out objects (0 = all)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    results = {}
    for run in args.runs:
        name, rows = score_run(run, args.dataset, args.objects)
        results[f"{name} ({run})"] = rows
    cols = ("normal_deg", "point_err", "f05", "f02")
    heads = ("normal error (deg)", "point error", "F@0.05", "F@0.02")
    lines = []
    for subset, keep in (("all held-out objects", lambda r: True), ("glass or metal", lambda r: r["glass_or_metal"])):
        n = {len([r for r in rows if keep(r)]) for rows in results.values()}
        lines += [f"**{subset}** ({'/'.join(map(str, sorted(n)))} objects, {VIEWS} views each)", ""]
        lines += ["| input (run) | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(cols)]
        for name, rows in results.items():
            sel = [r for r in rows if keep(r)]
            cells = []
            for c in cols:
                v = np.array([r[c] for r in sel])
                se = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else float("nan")
                cells.append(f"{v.mean():.3f} ± {se:.3f}")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    # paired differences against the first run (same objects, same views)
    base_name, base = next(iter(results.items()))
    lines += [f"Paired difference against `{base_name}` (mean ± standard error over the same objects):", ""]
    lines += ["| input (run) | subset | Δ normal error (deg) | Δ F@0.05 | Δ F@0.02 |", "|---|---|---:|---:|---:|"]
    for name, rows in list(results.items())[1:]:
        for subset, keep in (("all", lambda r: True), ("glass or metal", lambda r: r["glass_or_metal"])):
            pairs = [(a, b) for a, b in zip(base, rows) if keep(a)]
            cells = []
            for c in ("normal_deg", "f05", "f02"):
                d = np.array([b[c] - a[c] for a, b in pairs])
                cells.append(f"{d.mean():+.3f} ± {d.std(ddof=1) / np.sqrt(len(d)):.3f}")
            lines.append(f"| {name} | {subset} | " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
        (args.out.with_suffix(".json")).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
