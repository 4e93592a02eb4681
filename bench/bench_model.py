"""Benchmark of the reconstruction model on the CPU: inference time per stage and peak memory against the
number of views, and training throughput (samples/s, data-wait fraction). Writes docs/bench_model.md + .png.

    python -m polysense.bench.bench_model [--data DATASET_ROOT] [--checkpoint PATH] [--out docs/bench_model]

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
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from polysense.model import checkpoint as ckpt
from polysense.model.network import ModelConfig, ReconNet
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstruct import Reconstructor, reconstruct_files

STAGES = (
    "load_images",
    "reference_view",
    "network",
    "align_views",
    "consistency_filter",
    "merge",
    "write_gaussians",
    "mesh",
    "write_cameras",
)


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


def bench_inference(rec: Reconstructor, views: list[int], size: int, repeats: int, tmp: Path) -> list[dict]:
    from PIL import Image

    rng = np.random.default_rng(0)
    paths = []
    for i in range(max(views)):
        p = tmp / f"in_{i:02d}.png"
        Image.fromarray(_blob_image(rng, size), "RGBA").save(p)
        paths.append(p)
    rows = []
    for v in views:
        runs = []
        for r in range(repeats + 1):
            t0 = time.perf_counter()
            out = reconstruct_files(
                paths[:v],
                tmp / f"out_{v}",
                ReconstructConfig(outputs=("gaussians", "mesh", "cameras")),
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


def bench_add_views(model: ReconNet, n_views: int, size: int, tmp: Path) -> list[dict]:
    """Seconds of each ``add_views`` call (one new view, up to ``n_views``) for the joint reconstructor (the
    network reruns every view so far) and the ``incremental`` one (only the new view): Result only, no files."""
    from PIL import Image

    rng = np.random.default_rng(1)
    paths = []
    for i in range(n_views):
        p = tmp / f"add_{i:02d}.png"
        Image.fromarray(_blob_image(rng, size), "RGBA").save(p)
        paths.append(p)
    times = {}
    for name, incremental in (("joint", False), ("incremental", True)):
        rec = Reconstructor(ReconstructConfig(incremental=incremental), model=model)
        rec.reconstruct(paths[:1])  # warm-up
        rec.reconstruct(paths[:1])
        ts = []
        for p in paths[1:]:
            t0 = time.perf_counter()
            rec.add_views([p])
            ts.append(time.perf_counter() - t0)
        times[name] = ts
    rows = [
        {"views_after": k + 2, "joint_s": times["joint"][k], "incremental_s": times["incremental"][k]}
        for k in range(n_views - 1)
    ]
    for r in rows:
        print(json.dumps(r))
    return rows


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


def write_report(
    out: Path, rows: list[dict], train_row: dict | None, meta: dict, add_rows: list[dict] | None = None
) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    fmt = lambda x: "–" if x is None else (f"{x:.3f}" if isinstance(x, float) else str(x))  # noqa: E731
    lines = [
        "# Model benchmark (CPU)",
        "",
        f"Generated by `python -m polysense.bench.bench_model`. Machine: {meta['threads']} torch threads, "
        f"{meta['device']}; model: {meta['model']} ({meta['params_m']:.2f} M parameters, input {meta['image_size']}²); "
        f"inputs {meta['input_size']}² RGBA PNGs; median of {meta['repeats']} runs after a warm-up. "
        "`wall` is image files to written `gaussians.ply`/`cameras.json`/mesh, model loading excluded.",
        "",
        "| views | load images s | reference view s | network s | align views s | prune + consistency filter s | merge s | write PLY s | mesh s | wall s | wall s, `--reference first` | Gaussians written | pixel Gaussians | merged | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            "| "
            + " | ".join(
                fmt(r.get(k))
                for k in (
                    "views",
                    "load_images",
                    "reference_view",
                    "network",
                    "align_views",
                    "consistency_filter",
                    "merge",
                    "write_gaussians",
                    "mesh",
                    "wall_s",
                    "wall_first_s",
                    "gaussians_written",
                    "pixel_gaussians",
                    "merged",
                    "peak_rss_mb",
                )
            )
            + " |"
        )
    if len(rows) >= 2:
        a, b = rows[0], rows[-1]
        lines += [
            "",
            f"Growth from {a['views']} to {b['views']} views: network x{b['network'] / a['network']:.2f}, "
            f"wall x{b['wall_s'] / a['wall_s']:.2f} (views x{b['views'] / a['views']:.0f}). The reference view "
            "(model/reconstruction/reference_view.py) reconstructs every view alone and compares the shapes of at most 8 "
            "of them, so its cost stops growing with the square of the views at 8; `--reference first` "
            "skips it.",
        ]
        merging = ", ".join(_share_of_network(r, ("merge",)) for r in rows if r["network"])
        stage = ", ".join(_share_of_network(r, ("consistency_filter", "merge")) for r in rows if r["network"])
        lines += [
            "",
            f"Merging (`merge_gaussians`) as a share of network time: {merging}. With the pruning and the "
            f"consistency filter before it: {stage} "
            "(issue aim: under 10 % at 8 views).",
        ]
    if add_rows:
        lines += [
            "",
            "## Adding one view at a time (`add_views`)",
            "",
            "Seconds per call that adds one view (network, registration, merge; no files). Joint: the network "
            "attends over all views, so every call reruns them all. `incremental=True`: only the new view.",
            "",
            "| views after the call | joint s | incremental s |",
            "|---|---|---|",
        ]
        lines += [f"| {r['views_after']} | {r['joint_s']:.3f} | {r['incremental_s']:.3f} |" for r in add_rows]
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
    for st in (
        "reference_view",
        "network",
        "align_views",
        "consistency_filter",
        "merge",
        "mesh",
        "load_images",
        "write_gaussians",
    ):
        pts = [(r["views"], r[st]) for r in rows if r.get(st) is not None]
        if pts:  # stages that do not run at one view (reference view, registration) start at two
            ax.plot(*zip(*pts), "o-", label=st)
    ax.plot(v, [r["wall_s"] for r in rows], "k--", label="wall (files to PLY)")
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
    }
    with tempfile.TemporaryDirectory() as td:
        rows = bench_inference(rec, sorted(args.views), args.input_size, args.repeats, Path(td))
        rec.reference = "first"
        for row, first in zip(rows, bench_inference(rec, sorted(args.views), args.input_size, args.repeats, Path(td))):
            row["wall_first_s"] = first["wall_s"]
        rec.reference = "consensus"
        add_rows = (
            bench_add_views(rec.model, max(args.views), args.input_size, Path(td)) if max(args.views) > 1 else None
        )
        train_row = bench_training(args.data, args.train_steps, Path(td)) if args.data else None
    if train_row:
        print(json.dumps(train_row))
    write_report(Path(args.out), rows, train_row, meta, add_rows)
    print(f"wrote {Path(args.out).with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
