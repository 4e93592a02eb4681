"""Benchmark the add-on's 3DGS import/export against Blender's native ``wm.ply_import`` (same run).

``python bench/bench_addon.py [--sizes 100000 1000000] [--reconstruct-views 1 4 8] [--out docs/bench_addon.md]``

Each measurement runs in a fresh bpy process (so peak RSS is its own); peak memory is the process's peak
RSS minus its RSS right after ``import bpy``. Reconstruct timing: ``bpy.ops.polysense.reconstruct`` (the
synchronous path) from the call to the objects being in the scene, in Blender's Python, CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_WORKER = "--worker"


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _worker(kind: str, ply: str, out: str) -> dict:
    import bpy

    from polysense.addon import ply_operators

    base = _rss_mb()
    t0 = time.perf_counter()
    if kind == "native_import":
        bpy.ops.wm.ply_import(filepath=ply)
    elif kind == "addon_import":
        ply_operators.import_gaussian_ply(bpy.context, ply, display_mode="AUTO")
    elif kind == "native_export":
        bpy.ops.wm.ply_import(filepath=ply)
        t0 = time.perf_counter()
        bpy.ops.wm.ply_export(filepath=out, export_selected_objects=True, ascii_format=False)
    elif kind == "addon_export":
        obj = ply_operators.import_gaussian_ply(bpy.context, ply)
        t0 = time.perf_counter()
        ply_operators.export_gaussian_ply(obj, out)
    else:
        raise ValueError(f"bench_addon: unknown worker {kind!r}")
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "peak_mb": _peak_mb() - base}


def _run_worker(kind: str, ply: Path, out: Path) -> dict:
    env = {**os.environ, "BLENDER_USER_RESOURCES": tempfile.mkdtemp(prefix="bench_blender_")}
    proc = subprocess.run(
        [sys.executable, __file__, _WORKER, kind, str(ply), str(out)], capture_output=True, text=True, env=env
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH_JSON ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"bench_addon worker {kind} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    return json.loads(lines[-1][len("BENCH_JSON ") :])


def _write_ply(path: Path, n: int, rng: np.random.Generator) -> None:
    from polysense.core.gaussian_ply import write_gaussian_ply

    q = rng.normal(size=(n, 4))
    write_gaussian_ply(path, rng.normal(size=(n, 3)), np.exp(rng.normal(-4, 0.5, (n, 3))), q / np.linalg.norm(q, axis=1, keepdims=True),
                       rng.uniform(0.05, 0.95, n), rng.uniform(size=(n, 3)), rng.normal(size=(n, 3, 15)) * 0.1)  # fmt: skip


_RECON_WORKER = r"""
import os, sys, time, json, tempfile
import bpy
import polysense.addon as addon
addon.register()
scene = bpy.context.scene
images, ckpt, out = sys.argv[1].split(","), sys.argv[2], sys.argv[3]
for p in images:
    scene.polysense.images.add().filepath = p
scene.polysense.checkpoint, scene.polysense.output_dir = ckpt, out
t0 = time.perf_counter()
res = bpy.ops.polysense.reconstruct()
dt = time.perf_counter() - t0
coll = [c for c in scene.collection.children if c.name.startswith("Polysense")][0]
print("BENCH_JSON " + json.dumps({"seconds": dt, "result": sorted(res), "objects": len(coll.objects)}))
"""


def _bench_reconstruct(views: list[int], work: Path) -> tuple[list[str], str]:
    rows, note = [], ""
    try:
        import torch

        from polysense.model import checkpoint as ckpt
        from polysense.model.network import ModelConfig, ReconNet
    except ImportError as exc:
        return [], f"Reconstruct timing skipped: the model does not import ({exc})."
    path = ckpt.DEFAULT_CHECKPOINT
    if not path.is_file():
        torch.manual_seed(0)
        path = ckpt.save_model(work / "untrained.safetensors", ReconNet(ModelConfig()))
        note = "No trained checkpoint was present: timed with an untrained network of the default architecture."
    from PIL import Image

    rng = np.random.default_rng(0)
    images = []
    for i in range(max(views)):
        p = work / f"view_{i}.png"
        Image.fromarray((rng.uniform(size=(128, 128, 3)) * 255).astype(np.uint8)).save(p)
        images.append(str(p))
    script = work / "recon_worker.py"
    script.write_text(_RECON_WORKER)
    for k in views:
        env = {**os.environ, "BLENDER_USER_RESOURCES": tempfile.mkdtemp(prefix="bench_blender_")}
        proc = subprocess.run([sys.executable, str(script), ",".join(images[:k]), str(path), str(work / f"recon_{k}")],
                              capture_output=True, text=True, env=env)  # fmt: skip
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH_JSON ")]
        if proc.returncode != 0 or not lines:
            rows.append(f"| {k} | failed: {(proc.stderr.strip().splitlines() or ['?'])[-1][:120]} |")
            continue
        r = json.loads(lines[-1][len("BENCH_JSON ") :])
        rows.append(f"| {k} | {r['seconds']:.2f} | {r['objects']} |")
    return rows, note


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == _WORKER:
        print("BENCH_JSON " + json.dumps(_worker(*argv[1:4])), flush=True)
        return 0
    ap = argparse.ArgumentParser(description="3DGS import/export benchmark vs native wm.ply_import")
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--reconstruct-views", type=int, nargs="*", default=[1, 4, 8])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs" / "bench_addon.md"))
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    lines = [
        "# Add-on benchmark: 3DGS PLY import/export",
        "",
        f"Generated by `python bench/bench_addon.py` on {platform.node()} ({os.cpu_count()} CPUs), "
        f"Python {platform.python_version()}, bpy module (Blender 5.0). SH degree 3 (62 float properties). "
        "Each cell is a fresh bpy process; memory is peak RSS above the RSS after `import bpy`.",
        "",
        "Add-on import = read + all raw attributes + display attributes (activated opacity, scale, rotation, "
        "colour) + the Geometry Nodes display modifier. Native = `bpy.ops.wm.ply_import` / `wm.ply_export`.",
        "",
        "| splats | native import s | add-on import s | native import MB | add-on import MB | native export s | add-on export s |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    with tempfile.TemporaryDirectory(prefix="bench_addon_") as tmp:
        work = Path(tmp)
        for n in args.sizes:
            ply = work / f"g{n}.ply"
            _write_ply(ply, n, rng)
            r = {
                k: _run_worker(k, ply, work / f"{k}.ply")
                for k in ("native_import", "addon_import", "native_export", "addon_export")
            }
            lines.append(
                f"| {n:,} | {r['native_import']['seconds']:.2f} | {r['addon_import']['seconds']:.2f} | "
                f"{r['native_import']['peak_mb']:.0f} | {r['addon_import']['peak_mb']:.0f} | "
                f"{r['native_export']['seconds']:.2f} | {r['addon_export']['seconds']:.2f} |"
            )
            print(lines[-1], flush=True)
            ply.unlink()
        if args.reconstruct_views:
            rows, note = _bench_reconstruct(args.reconstruct_views, work)
            lines += ["", "## Reconstruct button to objects in the scene (CPU, execute path)", ""]
            if note:
                lines += [note, ""]
            if rows:
                lines += ["| images | seconds | objects imported |", "|---:|---:|---:|", *rows]
            print("\n".join(lines[-len(rows) - 2 :]), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
