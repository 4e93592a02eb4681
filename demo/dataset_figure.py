"""Figure of one object's sensors (RGB, depth, normals, mask, DoLP, AoLP, LiDAR) for the README.

python -m polysense.demo.dataset_figure <dataset root> [--out docs/dataset_example.png] [--objects 3]

A column per sensor the shown objects have (the per-view files of cameras.json, the LiDAR scan of
meta.json), in the order of :data:`COLUMNS`; a dataset without polarization or LiDAR gets no column for them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from polysense.core import dataset_format as fmt
from polysense.core import exr_io

#: Column titles in display order; a column appears when at least one shown object has that sensor.
COLUMNS = ("RGB", "depth z", "normal (world)", "mask", "DoLP", "AoLP", "LiDAR scan (x-z)")
LIDAR = "LiDAR scan (x-z)"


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
    meta = json.loads((obj / "meta.json").read_text())
    scan = meta.get("files", {}).get("lidar_scan_00_npz")
    if scan:
        out.append((LIDAR, np.load(obj / scan)["xyz_world"], {}))
    return out


def columns(rows: list[list[tuple[str, np.ndarray, dict]]]) -> list[str]:
    """The column titles a figure of these objects' panels needs: the sensors present, in :data:`COLUMNS` order."""
    present = {title for panels in rows for title, _, _ in panels}
    return [c for c in COLUMNS if c in present]


def draw(objs: list[Path]):
    """A matplotlib figure of ``objs`` (a row each, view 0) and its column titles; the caller saves it."""
    import matplotlib.pyplot as plt

    rows = [_panels(o) for o in objs]
    cols = columns(rows)
    ncol = len(cols)
    fig, axes = plt.subplots(len(rows), ncol, figsize=(2.2 * ncol, 2.3 * len(rows)), squeeze=False)
    for r, (obj, panels) in enumerate(zip(objs, rows)):
        meta = json.loads((obj / "meta.json").read_text())
        for title, img, kw in panels:
            ax = axes[r, cols.index(title)]
            if title == LIDAR:
                ax.scatter(img[:, 0], img[:, 2], s=0.3, c=img[:, 1], cmap="coolwarm")
                ax.set_aspect("equal")
            else:
                ax.imshow(img, **kw)
            ax.set_title(title, fontsize=8)
        axes[r, 0].set_ylabel(f"{meta['family']}\n{','.join(meta['categories'])}", fontsize=7)
        for a in axes[r]:
            a.set_xticks([])
            a.set_yticks([])
    fig.tight_layout()
    return fig, cols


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
    fig, cols = draw(objs)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out} ({', '.join(cols)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
