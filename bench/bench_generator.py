"""Generator benchmark: views per second per core for each sensor, per-object wall time at the default preset,
and a process-per-object baseline (a fresh Blender process per object, the Objaverse-XL way) doing the
same work. Writes ``docs/bench_generator.md`` and ``docs/bench_generator.json``.

Besides wall-clock rates it records, per sensor, the CPU seconds of this process per view (or object): every
thread of Cycles, Mitsuba, Embree and EGL counted, so the figure holds on a machine shared with other jobs,
where wall time does not (the load average at the start and end is recorded too), and the bytes each sensor
writes per view; and, for the default preset's dataset, the bytes per object folder and per object in a
webdataset shard. docs/scale.md projects large runs from these.

    python -m polysense.bench.bench_generator [--resolution 256] [--objects 4] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from polysense.core import dataset_format as fmt
from polysense.core.cameras import sample_cameras
from polysense.core.seeding import rng_for
from polysense.generator.config import GenerateConfig
from polysense.generator.lights import sample_light_rig
from polysense.generator.procedural import make_procedural_asset, procedural_uids
from polysense.generator.sensor_api import SensorContext


def _sensor_throughput(cfg: GenerateConfig, uids: list[str], tmp: Path) -> list[dict]:
    """Time each sensor alone on the same objects (inside this process; bpy imported once beforehand)."""
    import bpy  # noqa: F401  (import cost is measured separately)

    from polysense.generator import cycles_render, geometry_render, lidar, mitsuba_render, surface_points

    rows = []
    jobs = [
        (
            f"rgb (Cycles, {cfg.samples} spp)",
            "view",
            lambda c: cycles_render.render(c, cfg.resolved_cycles(), frozenset({"rgb"})),
        ),
        (
            "depth+normal+mask (Cycles data pass)",
            "view",
            lambda c: cycles_render.render(c, cfg.resolved_cycles(), frozenset({"depth", "normal", "mask"})),
        ),
        (
            "depth+normal+mask (pyrender EGL)",
            "view",
            lambda c: geometry_render.render(c, cfg.geometry, frozenset({"depth", "normal", "mask"})),
        ),
        (
            f"polarization (Mitsuba, {cfg.polarization.samples} spp)",
            "view",
            lambda c: mitsuba_render.render(c, cfg.polarization),
        ),
        (f"lidar ({cfg.lidar.preset}, {cfg.lidar.scans} scans)", "object", lambda c: lidar.render(c, cfg.lidar)),
        (
            f"points ({cfg.points.surface_count} surface + {cfg.points.near_surface_count} near)",
            "object",
            lambda c: surface_points.render(c, cfg.points),
        ),
    ]
    ctxs = []
    for uid in uids:
        asset = make_procedural_asset(uid, cfg.seed)
        cams = sample_cameras(cfg.resolved_cameras(), rng_for(cfg.seed, uid, "cameras"))
        rig = sample_light_rig(cfg.lights, rng_for(cfg.seed, uid, "lights"))
        ctxs.append((asset, cams, rig))
    for name, unit, fn in jobs:
        # warm-up (JIT compilation, EGL context, kernel loading) on the first object, not timed
        out = tmp / "warm"
        out.mkdir(parents=True, exist_ok=True)
        fn(SensorContext(ctxs[0][0], tuple(ctxs[0][1]), ctxs[0][2], out, cfg.seed))
        total, cpu, written, count = 0.0, 0.0, 0, 0
        for k, (asset, cams, rig) in enumerate(ctxs):
            out = tmp / f"{k}"
            shutil.rmtree(out, ignore_errors=True)
            out.mkdir(parents=True)
            t, c = time.perf_counter(), time.process_time()
            fn(SensorContext(asset, tuple(cams), rig, out, cfg.seed))
            total += time.perf_counter() - t
            cpu += time.process_time() - c
            written += _tree_bytes(out)
            count += len(cams) if unit == "view" else 1
        rate = count / total
        rows.append(
            {
                "sensor": name,
                "unit": unit,
                "per_s": rate,
                "per_s_per_core": rate / os.cpu_count(),
                "seconds": total,
                "cpu_s_per_unit": cpu / count,
                "bytes_per_unit": written / count,
            }
        )
    return rows


def _tree_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def _dataset_storage(root: Path) -> dict:
    """Mean bytes per object folder of a dataset, by top-level entry, and per object once packed into a
    webdataset shard (core/shards.py)."""
    from polysense.core import shards

    objs = fmt.list_objects(root)
    by_entry: dict[str, int] = {}
    for d in objs:
        for p in d.iterdir():
            key = p.name + ("/" if p.is_dir() else "")
            by_entry[key] = by_entry.get(key, 0) + (_tree_bytes(p) if p.is_dir() else p.stat().st_size)
    shard = root.parent / "storage_probe.tar"
    shards.write_shard(shard, [(d.name, d) for d in objs])
    out = {
        "objects": len(objs),
        "folder_bytes_per_object": sum(by_entry.values()) / len(objs),
        "shard_bytes_per_object": shard.stat().st_size / len(objs),
        "by_entry_bytes_per_object": {k: v / len(objs) for k, v in sorted(by_entry.items())},
    }
    shard.unlink()
    return out


def _bpy_import_seconds() -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import bpy"], check=True, capture_output=True)
    return time.perf_counter() - t


def _run_preset(cfg: GenerateConfig, recycle_every: int) -> dict:
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, workers=1, recycle_every=recycle_every))
    from polysense.generator import runner

    shutil.rmtree(cfg.out, ignore_errors=True)
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    summary = runner.run(cfg, progress=False)
    wall = time.perf_counter() - t
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the workers, joined by the end of the run
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    if summary.failed:
        raise RuntimeError(f"benchmark objects failed: {summary.failed}")
    setup = []
    for d in fmt.list_objects(cfg.out):
        meta = json.loads((d / "meta.json").read_text())
        setup.append(meta["timings_s"]["setup"] + meta["sensors"].get("cycles", {}).get("setup_s", 0.0))
    n = len(summary.done)
    storage = _dataset_storage(Path(cfg.out))
    return {
        "objects": n,
        "wall_s": wall,
        "per_object_s": wall / n,
        "cpu_s_per_object": cpu / n,
        "scene_setup_s": sum(setup) / n,
        "storage": storage,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--objects", type=int, default=4)
    ap.add_argument("--quick", action="store_true", help="64 px, 2 objects (a smoke test, not the published table)")
    ap.add_argument("--docs", default="docs")
    args = ap.parse_args(argv)
    if args.quick:
        args.resolution, args.objects = 64, 2
    tmp = Path(tempfile.mkdtemp(prefix="polysense_bench_"))
    load_start = os.getloadavg()
    try:
        base = GenerateConfig(out=str(tmp / "ds"), views=args.views, resolution=args.resolution, count=args.objects)
        uids = procedural_uids(args.objects)
        sensors = _sensor_throughput(base, uids, tmp / "sensors")
        bpy_s = _bpy_import_seconds()
        persistent = _run_preset(base, recycle_every=20)
        per_object = _run_preset(base, recycle_every=1)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load_end = os.getloadavg()
    startup_share = (bpy_s / args.objects + persistent["scene_setup_s"]) / persistent["per_object_s"]
    result = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "resolution": args.resolution,
        "views": args.views,
        "objects": args.objects,
        "sensors": sensors,
        "bpy_import_s": bpy_s,
        "loadavg_start": load_start,
        "loadavg_end": load_end,
        "default_preset": {
            "persistent_workers": persistent,
            "process_per_object": per_object,
            "speedup": per_object["per_object_s"] / persistent["per_object_s"],
            "startup_and_setup_share": startup_share,
        },
    }
    lines = [
        "# Generator benchmark",
        "",
        f"`python -m polysense.bench.bench_generator --resolution {args.resolution} --objects {args.objects}`"
        f" on {os.cpu_count()} CPU cores ({platform.processor() or platform.machine()}); {args.views} views per object,"
        f" procedural objects {', '.join(uids)}. Each sensor is timed alone after a warm-up.",
        "",
        f"## Sensors at {args.resolution}²",
        "",
        "| sensor | unit | per second | per second per core | CPU s per unit | KiB written per unit |",
        "|---|---|---:|---:|---:|---:|",
    ]
    lines += [
        f"| {r['sensor']} | {r['unit']} | {r['per_s']:.2f} | {r['per_s_per_core']:.2f} | {r['cpu_s_per_unit']:.3f} |"
        f" {r['bytes_per_unit'] / 1024:.1f} |"
        for r in sensors
    ]
    lines += [
        "",
        "CPU s per unit: CPU time of the benchmark process (all its threads) per view or object. Load average"
        f" (1/5/15 min) at the start: {' / '.join(f'{x:.2f}' for x in load_start)}; at the end:"
        f" {' / '.join(f'{x:.2f}' for x in load_end)}.",
    ]
    p, q = persistent, per_object
    lines += [
        "",
        f"## Default preset ({base.views} views at {base.resolution}², {base.samples} spp, sensors {', '.join(base.sensors)})",
        "",
        "| mode | objects | wall s | s / object | CPU s / object | scene setup s / object |",
        "|---|---:|---:|---:|---:|---:|",
        f"| persistent worker (recycled every 20 objects) | {p['objects']} | {p['wall_s']:.1f} | {p['per_object_s']:.2f} |"
        f" {p['cpu_s_per_object']:.2f} | {p['scene_setup_s']:.3f} |",
        f"| fresh process per object (Objaverse-XL style) | {q['objects']} | {q['wall_s']:.1f} | {q['per_object_s']:.2f} |"
        f" {q['cpu_s_per_object']:.2f} | {q['scene_setup_s']:.3f} |",
        "",
        f"Process-per-object / persistent: **{result['default_preset']['speedup']:.2f}×** slower. `import bpy` in a fresh"
        f" process: {bpy_s:.2f} s. Startup (amortized over the batch) plus scene setup is"
        f" **{100 * startup_share:.1f} %** of the per-object time with persistent workers (aim: < 10 %).",
    ]
    st = p["storage"]
    lines += [
        "",
        f"## Storage per object (default preset, {st['objects']} objects)",
        "",
        "| entry | KiB per object |",
        "|---|---:|",
    ]
    lines += [f"| {k} | {v / 1024:.1f} |" for k, v in st["by_entry_bytes_per_object"].items()]
    lines += [
        f"| **object folder** | **{st['folder_bytes_per_object'] / 1024:.1f}** |",
        f"| **in a webdataset shard** (`--output-format webdataset`) | **{st['shard_bytes_per_object'] / 1024:.1f}** |",
    ]
    docs = Path(args.docs)
    docs.mkdir(parents=True, exist_ok=True)
    suffix = "_quick" if args.quick else ""
    (docs / f"bench_generator{suffix}.md").write_text("\n".join(lines) + "\n")
    (docs / f"bench_generator{suffix}.json").write_text(json.dumps(result, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
