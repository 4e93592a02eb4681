"""Benchmark of the reconstruction model on the CPU: inference time per stage and peak memory against the
number of views, pose-free and with known poses, beside a previous release measured in the same run, and
training throughput (samples/s, data-wait fraction). Writes docs/bench_model.md + .png.

    python -m polysense.bench.bench_model [--previous REV] [--data DATASET_ROOT] [--checkpoint PATH] [--out docs/bench_model]

``--previous REV`` exports git revision REV of this repository (``git archive``), installs it into a temporary
folder (``pip install --no-deps --target``) and runs that revision's own model benchmark first, in a
subprocess on the same inputs and machine, so the two releases' times are side by side from one run.

Inference inputs are 128^2 RGBA PNGs (smooth random blobs on transparent backgrounds) written to a
temporary folder, run through :func:`polysense.model.reconstruction.reconstruct.reconstruct_files` with a loaded model
(model loading excluded), median of ``--repeats`` runs after one warm-up. Peak memory is the process's
peak RSS (``resource.getrusage``), measured with view counts in increasing order so it is the peak of the
largest run so far. Training throughput runs the ``cpu`` preset for ``--train-steps`` steps on ``--data``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format, frames
from polysense.core.cameras import Camera
from polysense.model import checkpoint as ckpt
from polysense.model.network import ModelConfig, ReconNet
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstruct import Reconstructor, reconstruct_files

STAGES = (
    "load_images",
    "reference_view",
    "network",
    "orbit_pose",
    "hull_fusion",
    "hull_fill",
    "merge",
    "write_gaussians",
    "mesh",
    "write_cameras",
)
ORBIT_RADIUS = 1.85  # known-pose runs: cameras on an orbit looking at the origin (the generator's mean radius)


def _blob_image(rng: np.random.Generator, size: int) -> np.ndarray:
    """A smooth random RGBA blob [size,size,4] uint8 on a transparent background."""
    yy, xx = np.mgrid[0:size, 0:size] / size - 0.5
    r = 0.3 + 0.05 * np.sin(3 * np.arctan2(yy, xx) + rng.uniform(0, 6))
    inside = np.sqrt(xx**2 + yy**2) < r
    col = np.clip(rng.uniform(0.2, 0.9, 3)[None, None] * (0.6 + 0.4 * (yy[..., None] + 0.5)), 0, 1)
    out = np.zeros((size, size, 4), np.uint8)
    out[..., :3] = np.round(col * 255 * inside[..., None])
    out[..., 3] = inside * 255
    return out


def _orbit_cameras_json(paths: list[Path], size: int, out: Path) -> Path:
    """A cameras.json placing the inputs on an orbit (even azimuths, 20 deg elevation) around the origin."""
    K = frames.K_from_fov(math.radians(49.1), size, size)
    cams = [
        Camera(
            K,
            frames.look_at_world_from_cam_cv(
                frames.orbit_eye_world(ORBIT_RADIUS, math.radians(20.0), 2 * math.pi * i / len(paths)), np.zeros(3)
            ),
            size,
            size,
        )
        for i in range(len(paths))
    ]
    dataset_format.write_json_atomic(
        out, dataset_format.cameras_json(cams, {i: {"rgb": str(p)} for i, p in enumerate(paths)})
    )
    return out


def bench_inference(
    rec: Reconstructor, views: list[int], size: int, repeats: int, tmp: Path, known_poses: bool = False
) -> list[dict]:
    """Median stage times per view count; ``known_poses``: with an orbit cameras.json (hull fusion runs)."""
    from PIL import Image

    rng = np.random.default_rng(0)
    paths = []
    for i in range(max(views)):
        p = tmp / f"in_{i:02d}.png"
        Image.fromarray(_blob_image(rng, size), "RGBA").save(p)
        paths.append(p)
    rows = []
    for v in views:
        poses = _orbit_cameras_json(paths[:v], size, tmp / f"cameras_{v}.json") if known_poses else None
        runs = []
        for r in range(repeats + 1):
            t0 = time.perf_counter()
            out = reconstruct_files(
                paths[:v],
                tmp / f"out_{v}",
                dataclasses.replace(rec.config, outputs=("gaussians", "mesh", "cameras"), poses=poses),
                reconstructor=rec,
            )
            wall = time.perf_counter() - t0
            rep = json.loads(Path(out["report"]).read_text())
            if r > 0:  # the first run is a warm-up
                runs.append((wall, rep))
        row = {"views": v, "wall_s": statistics.median(w for w, _ in runs)}
        for st in STAGES:
            vals = [rep["timings_s"].get(st) for _, rep in runs]
            row[st] = statistics.median(vals) if all(x is not None for x in vals) else None
        last = runs[-1][1]
        row["gaussians_written"] = last["counts"]["written_gaussians"]
        row["pixel_gaussians"] = last["counts"]["pixel_gaussians"]
        row["merged"] = last["merged"]
        row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        rows.append(row)
        print(json.dumps(row))
    return rows


def previous_release_rows(rev: str, views: list[int], size: int, repeats: int) -> list[dict]:
    """Rows of revision ``rev``'s own model benchmark (its JSON lines), run in a subprocess from an install of
    that revision; [] with a message when it cannot run (not a git checkout, unknown revision)."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as td:
        src, pkg = Path(td) / "src", Path(td) / "pkg"
        src.mkdir()
        try:
            archive = subprocess.run(["git", "-C", str(root), "archive", rev], check=True, capture_output=True)
            subprocess.run(["tar", "-x", "-C", str(src)], input=archive.stdout, check=True)
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "pip",
                    "install",
                    "-q",
                    "--no-deps",
                    "--no-build-isolation",
                    "--target",
                    str(pkg),
                    str(src),
                ],
                check=True,
                capture_output=True,
            )
        except (subprocess.CalledProcessError, FileNotFoundError) as exc:
            print(f"bench_model: previous release {rev} not benchmarked: {exc}")
            return []
        module = (
            "polysense.bench.bench_model"
            if (src / "bench" / "bench_model.py").is_file()
            else "polysense.model.bench_model"
        )
        cmd = [
            sys.executable,
            "-m",
            module,
            "--views",
            *map(str, views),
            "--input-size",
            str(size),
            "--repeats",
            str(repeats),
            "--out",
            str(Path(td) / "out" / "bench"),
        ]
        run = subprocess.run(
            cmd, capture_output=True, text=True, env={**__import__("os").environ, "PYTHONPATH": str(pkg)}
        )
    rows = []
    for line in run.stdout.splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and "views" in row and "wall_s" in row:
            rows.append(row)
    first: dict[int, dict] = {}
    for r in rows:  # the first table of each view count: that release's default settings
        first.setdefault(r["views"], r)
    return [first[v] for v in sorted(first)]


def bench_training(data: str, steps: int, tmp: Path) -> dict:
    from polysense.model.training.train import preset, train

    cfg = dataclasses.replace(
        preset("cpu"),
        data_roots=(data,),
        run_dir=str(tmp / "train"),
        steps=steps,
        val_every=0,
        ckpt_every=10**9,
        progress=False,
        resume=False,
    )
    t0 = time.perf_counter()
    s = train(cfg)
    return {
        "steps": steps,
        "batch_size": cfg.batch_size,
        "samples_per_s": s["samples_per_s"],
        "data_wait_fraction": s["data_wait_fraction"],
        "wall_s": time.perf_counter() - t0,
    }


def _share_of_network(row: dict, stages: tuple[str, ...]) -> str:
    """'8 views 12 %': these stages' time as a share of the network's, for one benchmark row."""
    pct = 100 * sum(row[k] or 0.0 for k in stages) / row["network"]
    return f"{row['views']} view{'s' if row['views'] != 1 else ''} {pct:.0f} %"


def write_report(out: Path, rows: list[dict], train_row: dict | None, meta: dict) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    fmt = lambda x: "–" if x is None else (f"{x:.3f}" if isinstance(x, float) else str(x))  # noqa: E731
    prev = meta.get("previous")
    lines = [
        "# Model benchmark (CPU)",
        "",
        f"Generated by `python -m polysense.bench.bench_model{' --previous ' + prev if prev else ''}`. Machine: "
        f"{meta['threads']} torch threads, {meta['device']}; model: {meta['model']} ({meta['params_m']:.2f} M "
        f"parameters, input {meta['image_size']}²); inputs {meta['input_size']}² RGBA PNGs; median of "
        f"{meta['repeats']} runs after a warm-up. `wall` is image files to written `gaussians.ply`/`cameras.json`/"
        "mesh, model loading excluded. Stage columns are the pose-free run's; `hull fusion` and `hull fill` are "
        "the known-pose run's (an orbit cameras.json)."
        + (
            f" `previous` is revision {prev}'s own benchmark (its default settings), run first in the same process "
            "tree on the same machine."
            if prev
            else ""
        ),
        "",
        "| views | load images s | reference view s | network s | orbit pose s | merge s | write PLY s | mesh s | "
        "wall s, pose-free | hull fusion s | hull fill s | wall s, known poses | wall s, previous | Gaussians written | "
        "pixel Gaussians | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        keys = (
            "views",
            "load_images",
            "reference_view",
            "network",
            "orbit_pose",
            "merge",
            "write_gaussians",
            "mesh",
            "wall_s",
            "hull_fusion_known",
            "hull_fill_known",
            "wall_known_s",
            "wall_previous_s",
            "gaussians_written",
            "pixel_gaussians",
            "peak_rss_mb",
        )
        lines.append("| " + " | ".join(fmt(r.get(k)) for k in keys) + " |")
    ratios = [r for r in rows if r.get("wall_previous_s")]
    if ratios:
        lines += [
            "",
            "Pose-free wall time against the previous release: "
            + ", ".join(
                f"{r['views']} view{'s' if r['views'] != 1 else ''} x{r['wall_s'] / r['wall_previous_s']:.2f}"
                for r in ratios
            )
            + ".",
        ]
    no_mesh = [r for r in rows if r["views"] == 4]
    if no_mesh:
        r = no_mesh[0]
        to_ply = r["wall_s"] - (r.get("mesh") or 0.0)
        lines += [
            "",
            f"4 views to `gaussians.ply` + `cameras.json` (wall less the mesh): {to_ply:.3f} s pose-free, "
            f"{r['wall_known_s'] - (r.get('mesh_known') or 0.0):.3f} s with known poses; the mesh "
            f"{r.get('mesh') or 0.0:.3f} s more (issue aims: 0.5 s and 0.3 s).",
        ]
    if train_row:
        lines += [
            "",
            "## Training throughput (`cpu` preset)",
            "",
            "| steps | batch | samples/s | data-wait fraction | wall s |",
            "|---|---|---|---|---|",
            f"| {train_row['steps']} | {train_row['batch_size']} | {train_row['samples_per_s']:.2f} | "
            f"{100 * train_row['data_wait_fraction']:.1f} % | {train_row['wall_s']:.1f} |",
            "",
            f"Training data: `{meta.get('data')}`. Each step draws 1–8 views, so samples/s averages over view counts.",
        ]
    lines += ["", "Note: the machine is shared; timings are indicative (contention inflates multi-threaded runs)."]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    v = [r["views"] for r in rows]
    for st in ("reference_view", "network", "merge", "mesh", "load_images", "write_gaussians"):
        pts = [(r["views"], r[st]) for r in rows if r.get(st) is not None]
        if pts:  # the reference view does not run at one view
            ax.plot(*zip(*pts), "o-", label=st)
    ax.plot(v, [r["wall_s"] for r in rows], "k--", label="wall, pose-free")
    ax.plot(v, [r["wall_known_s"] for r in rows], "k:", label="wall, known poses")
    if ratios:
        ax.plot([r["views"] for r in ratios], [r["wall_previous_s"] for r in ratios], "r--", label=f"wall, {prev}")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("input views")
    ax.set_ylabel("seconds")
    ax.set_title("polysense reconstruct on CPU")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--checkpoint", default=None, help="default: the shipped checkpoint, else a random-init default model"
    )
    ap.add_argument("--data", default=None, help="dataset root for the training-throughput part (skipped without)")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument("--input-size", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--train-steps", type=int, default=20)
    ap.add_argument("--out", default="docs/bench_model")
    ap.add_argument("--previous", default=None, help="git revision to benchmark side by side (e.g. the last release)")
    args = ap.parse_args(argv)
    path = Path(args.checkpoint) if args.checkpoint else ckpt.DEFAULT_CHECKPOINT
    if path.is_file():
        rec, model_name = Reconstructor(ReconstructConfig(checkpoint=path)), str(path.name)
    else:
        torch.manual_seed(0)
        rec, model_name = Reconstructor(model=ReconNet(ModelConfig())), "random-init default ModelConfig"
    meta = {
        "threads": torch.get_num_threads(),
        "device": "cpu",
        "model": model_name,
        "params_m": rec.model.num_parameters() / 1e6,
        "image_size": rec.cfg.image_size,
        "input_size": args.input_size,
        "repeats": args.repeats,
        "data": args.data,
        "previous": args.previous,
    }
    views = sorted(args.views)
    previous = previous_release_rows(args.previous, views, args.input_size, args.repeats) if args.previous else []
    with tempfile.TemporaryDirectory() as td:
        rows = bench_inference(rec, views, args.input_size, args.repeats, Path(td))
        known = bench_inference(rec, views, args.input_size, args.repeats, Path(td), known_poses=True)
        train_row = bench_training(args.data, args.train_steps, Path(td)) if args.data else None
    by_views = {r["views"]: r for r in previous}
    for row, k in zip(rows, known):
        row.update(
            wall_known_s=k["wall_s"],
            hull_fusion_known=k["hull_fusion"],
            hull_fill_known=k["hull_fill"],
            mesh_known=k["mesh"],
        )
        row["wall_previous_s"] = by_views.get(row["views"], {}).get("wall_s")
    if train_row:
        print(json.dumps(train_row))
    write_report(Path(args.out), rows, train_row, meta)
    print(f"wrote {Path(args.out).with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
