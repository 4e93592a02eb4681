"""The reconstruction half of ``make demo``: reconstruct a held-out object of a generated dataset with the
shipped checkpoint, pose-free and with the dataset's poses (known-pose hull fusion), score both against the
ground truth for 1, 2 and 4 views (strict: the reference view's similarity alone; ICP: the eval's alignment),
and draw a comparison figure.

    python -m polysense.demo.demo_reconstruct <dataset root> <out dir> [--figure PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from polysense.core import dataset_format
from polysense.model.reconstruction.config import ReconstructConfig


def pick_held_out(root: Path) -> Path:
    """The first object of the model's held-out split (a family never trained on, when present)."""
    from polysense.model.training.data import DataConfig, split_of

    cfg = DataConfig()
    objs = dataset_format.list_objects(root)
    metas = [(d, json.loads((d / "meta.json").read_text())) for d in objs]
    for d, m in metas:  # prefer a family the model never saw
        if m.get("family") in cfg.val_families:
            return d
    for d, m in metas:
        if split_of(m, cfg) == "val":
            return d
    if not objs:
        raise ValueError(f"{root}: no finished objects")
    return objs[0]


def comparison_figure(
    images: list[Path], panels: list[tuple[str, np.ndarray, np.ndarray | None]], out_png: Path
) -> None:
    """Inputs, then point panels in a camera frame: front (x, -y) and side (z, -y) projections.

    ``panels``: (title, points [N,3] in an input view's OpenCV frame, colours [N,3] or None)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    n_in = len(images)
    fig, axes = plt.subplots(2, max(n_in, len(panels)), figsize=(2.4 * max(n_in, len(panels)), 5.2), squeeze=False)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_axis_off()
    for k, p in enumerate(images):
        axes[0, k].imshow(Image.open(p))
        axes[0, k].set_title(f"input {k}", fontsize=8)
        axes[0, k].set_axis_on()
    for k, (title, pts, col) in enumerate(panels):
        ax = axes[1, k]
        ax.set_axis_on()
        c = "0.35" if col is None else np.clip(col, 0, 1)
        if "side" in title:  # seen from the camera's right: depth z to the right, image up (-y) up
            ax.scatter(pts[:, 2], -pts[:, 1], s=0.5, c=c)
        else:
            ax.scatter(pts[:, 0], -pts[:, 1], s=0.5, c=c)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=8)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def reconstruct_demo(root: Path, out: Path, figure: Path | None = None, checkpoint: Path | None = None) -> dict:
    from polysense.model.evaluation.evaluate import EvalConfig, evaluate_object, view_order
    from polysense.model.reconstruction.reconstruct import Reconstructor, reconstruct_files

    obj = pick_held_out(root)
    meta = json.loads((obj / "meta.json").read_text())
    _, files = dataset_format.read_cameras(obj)
    order = view_order(obj.name, len(files), 0)
    images = [obj / files[int(i)]["rgb"] for i in order[:4]]
    rec = Reconstructor(ReconstructConfig(checkpoint=checkpoint))
    out.mkdir(parents=True, exist_ok=True)
    written = reconstruct_files(images, out, reconstructor=rec)
    cfg = EvalConfig(dataset=root, points=8192)
    scores = {
        mode: {
            r["views"]: r for r in evaluate_object(rec, obj, (1, 2, 4), dataclasses.replace(cfg, oracle_poses=known))
        }
        for mode, known in (("pose-free", False), ("known poses", True))
    }
    # Figure: each prediction next to the ground truth in its output frame (the reference view's camera), no
    # alignment needed.
    import trimesh

    from polysense.core import frames

    mesh = trimesh.load(obj / meta["ground_truth_mesh"], process=False)
    cams, _ = dataset_format.read_cameras(obj)
    gt_world = mesh.sample(6000, seed=0)
    panels, side = [], []
    world_from_cam = np.stack([cams[int(i)].world_from_cam for i in order[:4]])
    runs = [(1, None), (4, None), (4, frames.ref_from_cam(world_from_cam[0], world_from_cam))]
    for n, given in runs:
        res = rec.reconstruct(images[:n], cam0_from_cam=given)
        r = res.reference_view
        label = "known poses" if given is not None else "pose-free"
        if n == 1 or r != 0:
            gt = frames.transform_points(cams[int(order[r])].cam_from_world, gt_world)
            panels.append((f"ground truth, input {r}'s frame, front", gt, None))
            side.append((f"ground truth, input {r}'s frame, side", gt, None))
        g = res.gaussians.index(res.gaussians.opacities > 0.3)
        pts, col = g.means.double().numpy(), g.colors_rgb.numpy()
        panels.append((f"{n} view(s), {label}: {len(res.gaussians)} Gaussians, front", pts, col))
        side.append((f"{n} view(s), {label}, side", pts, col))
    if figure is not None:
        comparison_figure(images, panels + side, figure)
    summary = {
        "object": obj.name,
        "family": meta.get("family"),
        "categories": meta.get("categories"),
        "outputs": written,
        "fscore_by_views": {
            mode: {n: {"strict": r["merged_strict"], "icp": r["merged"]} for n, r in rows.items()}
            for mode, rows in scores.items()
        },
    }
    dataset_format.write_json_atomic(out / "demo_summary.json", summary)
    report = json.loads(Path(written["report"]).read_text())
    print(f"\nreconstructed held-out object {obj.name} (family {meta.get('family')}, never trained on) from 4 views:")
    for k in ("gaussians", "mesh_glb", "mesh_ply", "cameras", "report"):
        if k in written:
            print(f"  {k:<10} {written[k]}")
    print(
        f"  {report['counts']['written_gaussians']} Gaussians (merged from {report['counts']['pixel_gaussians']} pixel-aligned), "
        f"{report['timings_s']['total']:.2f} s"
    )
    print("  F-score against the ground truth (strict: no ICP / after ICP):")
    for mode, rows in scores.items():
        cells = [
            f"{n} view{'s' if n > 1 else ''} F@0.05 {r['merged_strict']['fscore@0.05']:.3f} / {r['merged']['fscore@0.05']:.3f}"
            for n, r in rows.items()
        ]
        print(f"    {mode:<12} " + "   ".join(cells))
    if figure is not None:
        print(f"  figure: {figure}")
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--checkpoint", type=Path, default=None)
    args = ap.parse_args(argv)
    reconstruct_demo(args.root, args.out, args.figure, args.checkpoint)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
