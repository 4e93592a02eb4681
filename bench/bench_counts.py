"""Gaussian counts of the shipped model on a simple and a detailed object (issue checks of the merge).

    python -m polysense.bench.bench_counts [--out docs/bench_counts.md] [--checkpoint PATH] [--resolution 128]

Renders a cube and a detailed shape (the bumpy sphere of :mod:`polysense.bench.synthetic_scene`, Stanford
bunny-like relief) with the generator (Cycles RGB, 8 orbit views), reconstructs each with the real model
and reports the written (merged) and pixel-aligned counts for: one view, the same image twice, 2, 4 and 8
views. What it shows: whether the count follows the object (cube < detailed at the same input) rather
than the number of images (same image twice ~ once; 8 views <= 1.5x one view).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path


def _write_meshes(folder: Path) -> dict[str, Path]:
    import trimesh

    from polysense.bench.synthetic_scene import bumpy_sphere_mesh

    folder.mkdir(parents=True, exist_ok=True)
    paths = {"cube": folder / "cube.ply", "detailed": folder / "detailed.ply"}
    trimesh.creation.box([1.0, 1.0, 1.0]).export(paths["cube"])
    bumpy_sphere_mesh().export(paths["detailed"])
    return paths


def _generate(mesh: Path, out: Path, resolution: int, views: int) -> Path:
    cmd = [
        sys.executable,
        "-m",
        "polysense.cli",
        "generate",
        "--source",
        str(mesh),
        "--out",
        str(out),
        "--views",
        str(views),
        "--resolution",
        str(resolution),
        "--samples",
        "32",
        "--seed",
        "5",
        "--sensors",
        "rgb",
        "depth",
        "normal",
        "mask",
        "--no-write-glb",
    ]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    from polysense.core import dataset_format

    objs = dataset_format.list_objects(out)
    if not objs:
        raise RuntimeError(f"bench_counts: the generator wrote no object for {mesh} into {out}")
    return objs[0]


def run(checkpoint: str | None, resolution: int, views: int = 8, reference: str = "consensus") -> dict:
    import numpy as np

    from polysense.core import dataset_format, frames
    from polysense.model.reconstruction.reconstruct import ReconstructConfig, Reconstructor

    rec = Reconstructor(ReconstructConfig(checkpoint=checkpoint, reference=reference))
    rows = {}
    with tempfile.TemporaryDirectory(prefix="polysense-counts-") as tmp:
        tmp = Path(tmp)
        for name, mesh in _write_meshes(tmp / "meshes").items():
            obj = _generate(mesh, tmp / f"ds_{name}", resolution, views)
            cams, files = dataset_format.read_cameras(obj)
            imgs = [obj / f["rgb"] for f in files]
            cases = {
                "1 view": imgs[:1],
                "same image twice": [imgs[0], imgs[0]],
                "2 views": imgs[:2],
                "4 views": imgs[:4],
                f"{views} views": imgs[:views],
            }
            out = {}
            gt = frames.ref_from_cam(cams[0].world_from_cam, np.stack([c.world_from_cam for c in cams[:views]]))
            cases[f"{views} views, ground-truth poses"] = imgs[:views]
            for case, paths in cases.items():
                r = rec.reconstruct(paths, cam0_from_cam=gt if "ground-truth" in case else None)
                out[case] = {
                    "merged": len(r.gaussians),
                    "pixel_aligned": int((r.pixel_gaussians.view_index >= 0).sum()),
                    "views_left_out": int((~r.view_trusted).sum()),
                }
            rows[name] = out
    return {"resolution": resolution, "checkpoint": str(checkpoint or "shipped"), "reference": reference, "rows": rows}


def write_report(result: dict, out_md: Path) -> None:
    rows = result["rows"]
    cases = list(next(iter(rows.values())).keys())
    lines = [
        "# Gaussian counts of the shipped model: simple vs detailed object",
        "",
        f"Regenerate with `polysense bench counts` (or `python -m polysense.bench.bench_counts`) (Cycles renders at {result['resolution']}², "
        f"checkpoint {result['checkpoint']}, reference view: {result.get('reference', 'consensus')}). Merged = what `polysense reconstruct` writes; pixel-aligned = "
        "one Gaussian per pixel per view before carving and merging. The last row gives the reconstructor the "
        "ground-truth relative poses (hull fusion of the views, model/reconstruction/hull_fusion.py).",
        "",
        "| input | "
        + " | ".join(f"{n} merged" for n in rows)
        + " | "
        + " | ".join(f"{n} pixel-aligned" for n in rows)
        + " |",
        "|---|" + "---:|" * (2 * len(rows)),
    ]
    for c in cases:
        lines.append(
            f"| {c} | "
            + " | ".join(str(rows[n][c]["merged"]) for n in rows)
            + " | "
            + " | ".join(str(rows[n][c]["pixel_aligned"]) for n in rows)
            + " |"
        )
    lines.append("")
    for n in rows:
        one, twice = rows[n]["1 view"]["merged"], rows[n]["same image twice"]["merged"]
        more = "; ".join(
            f"{c} / 1 view = {rows[n][c]['merged'] / max(one, 1):.2f}"
            for c in cases
            if c.split()[0].isdigit() and c != "1 view"
        )
        lines.append(f"- {n}: same image twice / once = {twice / max(one, 1):.3f}; {more}")
    if "cube" in rows and "detailed" in rows:
        ratio = [rows["cube"][c]["merged"] / max(rows["detailed"][c]["merged"], 1) for c in cases]
        lines.append(f"- cube / detailed merged count per input: {', '.join(f'{x:.2f}' for x in ratio)}")
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text("\n".join(lines) + "\n")
    out_md.with_suffix(".json").write_text(json.dumps(result, indent=1))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m polysense.bench.bench_counts", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("docs/bench_counts.md"))
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument(
        "--reference",
        choices=["consensus", "first"],
        default="consensus",
        help="the reconstructor's reference view (first: the behaviour before commit ae40e4c)",
    )
    args = ap.parse_args(argv)
    result = run(args.checkpoint, args.resolution, reference=args.reference)
    write_report(result, args.out)
    print(args.out.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
