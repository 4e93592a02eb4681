"""Figure of one object's sensors (RGB, depth, normals, mask, DoLP, AoLP, LiDAR) for the README.

python -m polysense.demo.dataset_figure <dataset root> [--out docs/dataset_example.png] [--objects 3]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from polysense.core import dataset_format as fmt
from polysense.core import exr_io


def _panels(obj: Path, view: int = 0) -> list[tuple[str, np.ndarray, dict]]:
    from PIL import Image

    cams, files = fmt.read_cameras(obj)
    f = files[view]
    out = []
    if "rgb" in f:
        rgba = np.asarray(Image.open(obj / f["rgb"]).convert("RGBA"), dtype=np.float32) / 255
        out.append(("RGB", rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:]), {}))
    if "depth" in f:
        d = exr_io.read_depth_exr(obj / f["depth"])
        fin = np.isfinite(d)
        out.append(("depth z", np.where(fin, d, np.nan), {"cmap": "viridis"}))
    if "normal" in f:
        n = exr_io.read_rgb_exr(obj / f["normal"])[..., :3]
        out.append(("normal (world)", np.clip(0.5 + 0.5 * n, 0, 1) * (np.abs(n).sum(-1, keepdims=True) > 0), {}))
    if "mask" in f:
        out.append(("mask", np.asarray(Image.open(obj / f["mask"])), {"cmap": "gray"}))
    if "dolp" in f:
        dolp = exr_io.read_exr(obj / f["dolp"])
        out.append(("DoLP", next(iter(dolp.values())), {"cmap": "magma", "vmin": 0, "vmax": 1}))
    if "aolp" in f:
        aolp = exr_io.read_exr(obj / f["aolp"])
        out.append(("AoLP", next(iter(aolp.values())), {"cmap": "twilight", "vmin": 0, "vmax": np.pi}))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root")
    ap.add_argument("--out", default="docs/dataset_example.png")
    ap.add_argument("--objects", type=int, default=3)
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objs = fmt.list_objects(args.root)[: args.objects]
    if not objs:
        raise SystemExit(f"{args.root}: no finished objects in manifest.jsonl")
    rows = [_panels(o) for o in objs]
    ncol = max(len(r) for r in rows) + 1
    fig, axes = plt.subplots(len(rows), ncol, figsize=(2.2 * ncol, 2.3 * len(rows)), squeeze=False)
    for r, (obj, panels) in enumerate(zip(objs, rows)):
        meta = json.loads((obj / "meta.json").read_text())
        for c, (title, img, kw) in enumerate(panels):
            axes[r, c].imshow(img, **kw)
            axes[r, c].set_title(title, fontsize=8)
        ax = axes[r, ncol - 1]
        scan = meta["files"].get("lidar_scan_00_npz")
        if scan:
            pts = np.load(obj / scan)
            xyz = pts["xyz_world"]
            ax.scatter(xyz[:, 0], xyz[:, 2], s=0.3, c=xyz[:, 1], cmap="coolwarm")
            ax.set_aspect("equal")
            ax.set_title("LiDAR scan (x-z)", fontsize=8)
        axes[r, 0].set_ylabel(f"{meta['family']}\n{','.join(meta['categories'])}", fontsize=7)
        for a in axes[r]:
            a.set_xticks([])
            a.set_yticks([])
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
