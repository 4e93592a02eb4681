"""Project a large generation run (default: 800,000 objects × 24 views) from measured costs: CPU core-hours,
storage, and hours on a Ray cluster of N nodes. Reads ``docs/bench_generator.json`` (``polysense bench
generator``: CPU seconds per view and per object, bytes per view and per object) and
``docs/bench_ray_scaling.json`` (``python -m polysense.bench.bench_ray_scaling``: the measured efficiency of
2 pinned workers on 2 cores); writes ``docs/scale_projection.md`` and ``.json``.

    python -m polysense.bench.scale_projection [--objects 800000] [--views 24] [--nodes 1 8 32 128]
        [--cores-per-node 64]

Everything it prints is arithmetic on those measurements and on the arguments; the cluster shape
(``--cores-per-node``, ``--nodes``) is an assumption of the projection, not a measurement.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

#: Published figures the projection is set against (quoted, with where they are stated).
SYNCDREAMER = {
    "objects": 800_000,
    "gpus": 8,  # V100
    "days": 14,  # "about 2 weeks to render 800k models using 8 V100 GPUs" (liuyuan-pal/SyncDreamer issue #14)
    "views": 32,  # blender_script.py --num_images 16, run twice per object (--camera_type fixed, random): README
    "resolution": 256,  # blender_script.py: 256x256 RGBA PNG, Cycles 128 spp on the GPU, denoised
    "dataset_bytes": 1.6e12,  # README news 2023-09-12: "the training data (about 1.6T)"
}

#: Per-view entries of an object folder at the default preset (the rest is per object: meshes, JSON, points).
PER_VIEW_ENTRIES = ("rgb/", "depth/", "normal/", "mask/")


def _sensor(bench: dict, prefix: str) -> dict:
    rows = [r for r in bench["sensors"] if r["sensor"].startswith(prefix)]
    if len(rows) != 1:
        raise SystemExit(f"docs/bench_generator.json: no single sensor row starting with {prefix!r}")
    return rows[0]


def project(bench: dict, scaling: dict | None, objects: int, views: int, nodes: list[int], cores_per_node: int) -> dict:
    preset = bench["default_preset"]["persistent_workers"]
    measured_views = bench["views"]
    rgb, dnm = _sensor(bench, "rgb"), _sensor(bench, "depth+normal+mask (Cycles")
    per_view_cpu = rgb["cpu_s_per_unit"] + dnm["cpu_s_per_unit"]
    # the preset's end-to-end CPU time per object (measured_views views), plus the extra views at the sensors' rate
    cpu_per_object = preset["cpu_s_per_object"] + (views - measured_views) * per_view_cpu
    st = preset["storage"]
    per_view_bytes = sum(v for k, v in st["by_entry_bytes_per_object"].items() if k in PER_VIEW_ENTRIES)
    per_view_bytes /= measured_views
    fixed_bytes = st["folder_bytes_per_object"] - per_view_bytes * measured_views
    folder_bytes = fixed_bytes + views * per_view_bytes
    shard_bytes = folder_bytes * st["shard_bytes_per_object"] / st["folder_bytes_per_object"]
    efficiency = 1.0
    if scaling is not None:
        pinned = [
            r for r in scaling["runs"] if r["pinned"] and r["workers"] == max(x["workers"] for x in scaling["runs"])
        ]
        if pinned:
            efficiency = sum(r["efficiency"] for r in pinned) / len(pinned)
    core_hours = objects * cpu_per_object / 3600
    extras = {}
    pol, lid = _sensor(bench, "polarization"), _sensor(bench, "lidar")
    extras["polarization on every view"] = {
        "core_hours": objects * views * pol["cpu_s_per_unit"] / 3600,
        "bytes": objects * views * pol["bytes_per_unit"],
    }
    extras["lidar (per object)"] = {
        "core_hours": objects * lid["cpu_s_per_unit"] / 3600,
        "bytes": objects * lid["bytes_per_unit"],
    }
    return {
        "objects": objects,
        "views": views,
        "resolution": bench["resolution"],
        "samples_per_pixel": rgb["sensor"],
        "cpu_s_per_object": cpu_per_object,
        "cpu_s_per_view_rgb_and_geometry": per_view_cpu,
        "core_hours": core_hours,
        "ray_efficiency": efficiency,
        "cores_per_node": cores_per_node,
        "hours_on_nodes": {n: core_hours / (n * cores_per_node * efficiency) for n in nodes},
        "folder_bytes_per_object": folder_bytes,
        "shard_bytes_per_object": shard_bytes,
        "total_shard_bytes": objects * shard_bytes,
        "shards_of_100": objects / 100,
        "extras": extras,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", type=int, default=800_000)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 8, 32, 128])
    ap.add_argument("--cores-per-node", type=int, default=64)
    ap.add_argument("--docs", default="docs")
    args = ap.parse_args(argv)
    docs = Path(args.docs)
    bench = json.loads((docs / "bench_generator.json").read_text())
    scaling_path = docs / "bench_ray_scaling.json"
    scaling = json.loads(scaling_path.read_text()) if scaling_path.is_file() else None
    p = project(bench, scaling, args.objects, args.views, args.nodes, args.cores_per_node)
    cmd = "python -m polysense.bench.scale_projection " + " ".join(argv if argv is not None else [])
    tb = 1e12
    lines = [
        "# Projection of a large run",
        "",
        f"`{cmd.strip()}`, from docs/bench_generator.json ({bench['views']} views at {bench['resolution']}², measured"
        f" on {bench['machine']['cpus']} cores) and docs/bench_ray_scaling.json. An estimate: measured per-object and"
        " per-view costs of procedural objects, multiplied out; the cluster shape is an assumption.",
        "",
        f"Default preset (rgb, depth, normal, mask, points; {bench['resolution']}²), {p['views']} views per object:",
        "",
        "| quantity | value |",
        "|---|---:|",
        f"| CPU s per object ({bench['views']}-view preset measured end to end, + {p['views'] - bench['views']} views"
        f" × {p['cpu_s_per_view_rgb_and_geometry']:.3f} CPU s for RGB + depth/normal/mask) | {p['cpu_s_per_object']:.1f} |",
        f"| core-hours for {p['objects']:,} objects | {p['core_hours']:,.0f} |",
        f"| Ray efficiency used (2 workers pinned to 2 cores, measured) | {100 * p['ray_efficiency']:.0f} % |",
    ]
    lines += [
        f"| hours on {n} node{'s' if n > 1 else ''} × {p['cores_per_node']} cores | {h:,.1f} |"
        for n, h in p["hours_on_nodes"].items()
    ]
    lines += [
        f"| storage per object (folder) | {p['folder_bytes_per_object'] / 2**20:.2f} MiB |",
        f"| storage per object (webdataset shard) | {p['shard_bytes_per_object'] / 2**20:.2f} MiB |",
        f"| storage for {p['objects']:,} objects (shards) | {p['total_shard_bytes'] / tb:.2f} TB |",
        f"| shards of 100 objects | {p['shards_of_100']:,.0f} |",
        "",
        "Optional sensors on top of the preset:",
        "",
        "| sensor | + core-hours | + TB |",
        "|---|---:|---:|",
    ]
    lines += [f"| {k} | {v['core_hours']:,.0f} | {v['bytes'] / tb:.2f} |" for k, v in p["extras"].items()]
    sd = SYNCDREAMER
    sd_gpu_hours = sd["gpus"] * sd["days"] * 24
    sd_gpu_s_per_view = sd_gpu_hours * 3600 / (sd["objects"] * sd["views"])
    rgb = _sensor(bench, "rgb")
    rgb_px = bench["resolution"] ** 2
    ours_rgb_core_hours = sd["objects"] * sd["views"] * rgb["cpu_s_per_unit"] * (sd["resolution"] ** 2 / rgb_px) / 3600
    p["syncdreamer"] = {
        "gpu_hours": sd_gpu_hours,
        "gpu_s_per_view": sd_gpu_s_per_view,
        "bytes_per_object": sd["dataset_bytes"] / sd["objects"],
        "polysense_rgb_core_hours_same_job": ours_rgb_core_hours,
    }
    lines += [
        "",
        "Against SyncDreamer's published run (figures quoted in bench/scale_projection.py with their sources):",
        "",
        "| quantity | value |",
        "|---|---:|",
        f"| SyncDreamer: GPU-hours ({sd['gpus']} V100 × {sd['days']} days) | {sd_gpu_hours:,} |",
        f"| SyncDreamer: GPU-s per view ({sd['objects']:,} objects × {sd['views']} RGBA views at {sd['resolution']}²,"
        f" 128 spp) | {sd_gpu_s_per_view:.3f} |",
        f"| SyncDreamer: bytes per object (≈{sd['dataset_bytes'] / 1e12:.1f} TB / {sd['objects']:,}) |"
        f" {sd['dataset_bytes'] / sd['objects'] / 2**20:.2f} MiB |",
        f"| polysense RGB alone ({rgb['sensor']}, CPU s per view scaled by pixel count to {sd['resolution']}²) for the"
        f" same {sd['objects']:,} × {sd['views']} views: core-hours | {ours_rgb_core_hours:,.0f} |",
    ]
    docs.mkdir(parents=True, exist_ok=True)
    (docs / "scale_projection.md").write_text("\n".join(lines) + "\n")
    (docs / "scale_projection.json").write_text(json.dumps(p, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
