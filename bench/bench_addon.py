"""Benchmark the add-on's 3DGS import/export against Blender's native ``wm.ply_import`` (same run).

``python bench/bench_addon.py [--sizes 100000 1000000] [--reconstruct-views 1 4 8] [--click-images IMG ...]
[--out docs/bench_addon.md]``

Each measurement runs in a fresh bpy process (so peak RSS is its own); peak memory is the process's peak
RSS minus its RSS right after ``import bpy``. Reconstruct timing: ``bpy.ops.polysense.reconstruct`` (the
synchronous path) from the call to the objects being in the scene, in Blender's Python, CPU.

Clicks (issue 23): the built extension zip installed into a fresh bpy process, the external Python set to
this interpreter and forced, two clicks on the same images with a fresh process per click (Keep Model Loaded
off: what every click cost before the model worker) and then two with the model worker, all in one run;
beside each click its ``report.json`` total (the reconstruction's own time) and the import into the scene.

Splats (issue 23): the splat display mode in Cycles against the reference rasterizer on a reconstruction
(bench/splat_fidelity.py: PSNR / SSIM, from the reconstruction's reference camera and two views turned
+-30 degrees about the Gaussians), and Cycles' time per frame at ``--splat-sizes`` random Gaussians.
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


_CLICK_WORKER = r"""
import importlib, json, os, sys, time
import bpy
zip_path, python, checkpoint, out_root, *images = sys.argv[1:]
assert bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True) == {"FINISHED"}
MODULE = "bl_ext.user_default.polysense"
panel = importlib.import_module(MODULE + ".reconstruct_panel")
model_worker = importlib.import_module(MODULE + ".model_worker")
import_s = []
_import_results = panel._import_results
def timed_import(*args, **kwargs):  # measures the import into the scene inside the click; behaviour unchanged
    t0 = time.perf_counter()
    out = _import_results(*args, **kwargs)
    import_s.append(time.perf_counter() - t0)
    return out
panel._import_results = timed_import
s = bpy.context.scene.polysense
for p in images:
    s.images.add().filepath = p
s.checkpoint = checkpoint
prefs = bpy.context.preferences.addons[MODULE].preferences
prefs.force_external, prefs.python_path = True, python
rows = []
for mode in ("one_shot", "worker"):
    prefs.keep_model_loaded = mode == "worker"
    for click in (1, 2):
        s.output_dir = os.path.join(out_root, f"{mode}_{click}")
        t0 = time.perf_counter()
        result = bpy.ops.polysense.reconstruct()
        seconds = time.perf_counter() - t0
        assert result == {"FINISHED"}, result
        with open(os.path.join(s.output_dir, "report.json")) as f:
            total = json.load(f)["timings_s"]["total"]
        rows.append({"mode": mode, "click": click, "seconds": seconds, "report_total_s": total, "import_s": import_s[-1]})
ready = dict(model_worker._shared.ready_info) if model_worker._shared is not None else {}
print("BENCH_JSON " + json.dumps({"rows": rows, "ready": ready}))
"""


def _click_images(given: list[str] | None, work: Path) -> tuple[list[str], str]:
    """The clicks' inputs: ``given``, else four views of the first data/eval object, else four noise images."""
    if given:
        return list(given), f"{len(given)} given images"
    root = Path(__file__).resolve().parents[1] / "data" / "eval"
    objects = sorted(p for p in root.glob("*/rgb") if len(list(p.glob("*.png"))) >= 4) if root.is_dir() else []
    if objects:
        views = sorted(objects[0].glob("*.png"))[:4]
        return [str(p) for p in views], f"4 views of data/eval/{objects[0].parent.name}"
    from PIL import Image

    rng = np.random.default_rng(0)
    paths = []
    for i in range(4):
        p = work / f"click_{i}.png"
        Image.fromarray((rng.uniform(size=(128, 128, 3)) * 255).astype(np.uint8)).save(p)
        paths.append(str(p))
    return paths, "4 noise images (128 px; no data/eval present)"


def _bench_clicks(given_images: list[str] | None, work: Path) -> list[str]:
    """Markdown lines of the clicks section."""
    try:
        from polysense.model import checkpoint as ckpt
    except ImportError as exc:
        return [f"Click timing skipped: the model does not import ({exc})."]
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "addon"))
    try:
        import build_extension
    finally:
        sys.path.pop(0)
    zip_path = build_extension.build(work / "dist", copy_wheel_to_source=False)
    images, what = _click_images(given_images, work)
    script = work / "click_worker.py"
    script.write_text(_CLICK_WORKER)
    env = {**os.environ, "BLENDER_USER_RESOURCES": tempfile.mkdtemp(prefix="bench_blender_")}
    cmd = [
        sys.executable,
        str(script),
        str(zip_path),
        sys.executable,
        str(ckpt.DEFAULT_CHECKPOINT),
        str(work / "clicks"),
        *images,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH_JSON ")]
    if proc.returncode != 0 or not lines:
        return [f"Click timing failed: {(proc.stderr.strip().splitlines() or ['?'])[-1][:200]}"]
    r = json.loads(lines[-1][len("BENCH_JSON ") :])
    label = {"one_shot": "fresh process per click", "worker": "model worker"}
    out = [
        f"Inputs: {what}; shipped checkpoint; external Python forced (as in a Blender without torch). "
        "Click = `bpy.ops.polysense.reconstruct()` to the objects in the scene; total = that click's "
        "`report.json` `timings_s.total`; import = the import into the scene inside the click.",
        "",
        "| external Python | click | click s | report total s | import s | click / (total + import) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for row in r["rows"]:
        ratio = row["seconds"] / (row["report_total_s"] + row["import_s"])
        out.append(f"| {label[row['mode']]} | {row['click']} | {row['seconds']:.2f} | {row['report_total_s']:.2f} | "
                   f"{row['import_s']:.2f} | {ratio:.2f} |")  # fmt: skip
    ready = r.get("ready") or {}
    if ready:
        out += ["", f"The worker's start (in its first click): imports {ready['import_s']:.2f} s, checkpoint "
                    f"{ready['load_s']:.2f} s."]  # fmt: skip
    second = next(x for x in r["rows"] if x["mode"] == "worker" and x["click"] == 2)
    ratio = second["seconds"] / (second["report_total_s"] + second["import_s"])
    out += ["", f"Aim (issue 23): second click <= 1.5 x (total + import); measured {ratio:.2f} x."]
    return out


def _bench_splats(images: list[str], what: str, sizes: list[int], work: Path) -> list[str]:
    """Markdown lines of the splat display section (fidelity on a reconstruction of ``images``, timing)."""
    try:
        from polysense.bench import splat_fidelity as sf
        from polysense.model import checkpoint as ckpt
    except ImportError as exc:
        return [f"Splat comparison skipped: {exc}."]
    rec = work / "splat_reconstruction"
    cmd = [sys.executable, "-m", "polysense.cli.main", "reconstruct", *images, "-o", str(rec), "--checkpoint",
           str(ckpt.DEFAULT_CHECKPOINT), "--outputs", "gaussians", "cameras"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        return [f"Splat comparison failed: {(proc.stderr.strip().splitlines() or ['?'])[-1][:200]}"]
    from polysense.core.gaussian_ply import read_gaussian_ply

    cameras = json.loads((rec / "cameras.json").read_text())
    ref = cameras["views"][cameras["reference_view"]]
    K, ref_pose, size = np.array(ref["K"]), np.array(ref["world_from_cam"]), (ref["width"], ref["height"])
    n_splats = len(read_gaussian_ply(rec / "gaussians.ply"))
    center = np.median(read_gaussian_ply(rec / "gaussians.ply").positions, axis=0)
    out = [
        f"The reconstruction of {what} ({n_splats} Gaussians, shipped checkpoint), rendered at "
        f"{size[0]}x{size[1]} px by Cycles (CPU, pixel filter 0.01 px: one sample at each pixel centre, as the "
        "reference evaluates; deterministic) and by model/reconstruction/gaussian_render.py (3DGS's 0.3 px^2 "
        "dilation, blending in display values), white background. *Linear*: the default (splats emit linear "
        "colour, Standard view: overlaps blend in linear light); *viewer*: `splat_render_settings(scene, "
        "viewer_blend=True)` (stored colours, Raw view: blends as a 3DGS viewer). The last column is the "
        "linear render against the reference blending in linear light too: the geometry alone.",
        "",
        "| camera | blend | PSNR dB | SSIM | PSNR dB, reference blending linear |",
        "|---|---|---:|---:|---:|",
    ]
    for label, angle in (("reference view", 0.0), ("turned +30 deg", 30.0), ("turned -30 deg", -30.0)):
        pose = sf.orbit_world_from_cam(ref_pose, center, np.radians(angle))
        r = sf.compare(rec / "gaussians.ply", K, pose, *size, background=1.0)
        lin, view = r["standard"], r["viewer_blend"]
        out.append(
            f"| {label} | linear | {lin['psnr_db']:.1f} | {lin['ssim']:.3f} | {lin['psnr_linear_blend_db']:.1f} |"
        )
        out.append(f"| {label} | viewer | {view['psnr_db']:.1f} | {view['ssim']:.3f} | |")
        print(out[-2], out[-1], sep="\n", flush=True)
    if sizes:
        from polysense.core import frames

        out += ["", "Time per frame, Cycles CPU, 256x256 px, 1 sample, random Gaussians (normal centres, "
                    "sigma ~ 0.018, opacity 0.3-0.95) seen from 6 units; render = `bpy.ops.render.render` "
                    "(Geometry Nodes evaluation, BVH build and path tracing), import = the PLY into the scene.",
                "", "| splats | import s | render s |", "|---:|---:|---:|"]  # fmt: skip
        K = frames.K_from_fov(np.radians(50), 256, 256)
        pose = frames.look_at_world_from_cam_cv(np.array([0.0, -6.0, 1.0]), np.zeros(3))
        for n in sizes:
            ply = sf.random_gaussians(work / f"splats_{n}.ply", n, np.random.default_rng(0))
            _, timing = sf.render_blender(ply, K, pose, 256, 256)
            out.append(f"| {n:,} | {timing['import_s']:.2f} | {timing['render_s']:.1f} |")
            print(out[-1], flush=True)
            ply.unlink()
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == _WORKER:
        print("BENCH_JSON " + json.dumps(_worker(*argv[1:4])), flush=True)
        return 0
    ap = argparse.ArgumentParser(description="3DGS import/export benchmark vs native wm.ply_import")
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--reconstruct-views", type=int, nargs="*", default=[1, 4, 8])
    ap.add_argument("--click-images", nargs="*", default=None, help="inputs of the click timing (default: data/eval)")
    ap.add_argument("--no-clicks", action="store_true", help="skip the first / second click timing")
    ap.add_argument("--splat-sizes", type=int, nargs="*", default=[100_000, 1_000_000])
    ap.add_argument("--no-splats", action="store_true", help="skip the splat display comparison and timing")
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
        if not args.no_clicks:
            load = f"Load average (1 min) before the clicks: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs."
            click_lines = _bench_clicks(args.click_images, work)
            lines += ["", "## First and second click: fresh process vs model worker (CPU, external Python)", ""]
            lines += [load, "", *click_lines]
            print("\n".join(click_lines), flush=True)
        if not args.no_splats:
            images, what = _click_images(args.click_images, work)
            lines += ["", "## Splat display against the reference rasterizer (Cycles, CPU)", ""]
            lines += _bench_splats(images, what, args.splat_sizes, work)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
