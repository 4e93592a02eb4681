"""Benchmark: LiDAR pipeline rays/s against raw Embree ``intersects_first`` on the same rays, same run.

``python -m polysense.bench.bench_lidar [--out-dir docs] [--repeats 5]`` writes ``bench_lidar.md`` and
``bench_lidar.png``. The pipeline time covers everything :func:`polysense.generator.lidar.scan_points` does:
sensor-to-world directions, the Embree first hit, the float64 hit distance on the hit face's plane,
normals, incidence, intensity, the noise model and the dropout masks. Meshes are icospheres of growing
size (normalized, radius 0.5); two ray sets per mesh: a full HDL-64E revolution (128k rays, most of
which miss an object seen from 2 units) and the part of a dense pattern that points at the object
(most rays hit: the per-hit work dominates).
"""

from __future__ import annotations

import argparse
import time
from functools import partial
from pathlib import Path

import numpy as np

from polysense.generator import lidar
from polysense.generator.asset import Material, ObjectAsset, Part
from polysense.generator.lidar_presets import HDL64E, LidarScaling, resolve_elevations_deg

SUBDIVISIONS: tuple[int, ...] = (3, 5, 7)  # 1.3k, 20k, 330k triangles


def _best_time(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _ray_sets(mesh, world_from_sensor: np.ndarray) -> dict[str, lidar.RayPattern]:
    scaling = LidarScaling(vertical_fov="fit_object")
    elev = resolve_elevations_deg(HDL64E, scaling, world_from_sensor, mesh.vertices)
    full = lidar.ray_pattern(elev, HDL64E.columns, HDL64E.rotation_hz)
    dense = lidar.ray_pattern(elev, 16 * HDL64E.columns, HDL64E.rotation_hz)
    window = np.abs(dense.azimuth_rad) < np.radians(14.0)  # the object spans about +-14 deg from 2 units
    sub = lidar.RayPattern(
        dense.dirs_sensor[window], dense.ring[window], dense.azimuth_rad[window], dense.time_s[window]
    )
    return {"HDL-64E revolution": full, "object window": sub}


def run(repeats: int = 5) -> list[dict]:
    import trimesh

    rows = []
    cfg = lidar.LidarConfig(preset="hdl64e")
    model = lidar.NoiseModel.from_config(cfg, HDL64E)
    world_from_sensor = lidar.world_from_sensor_at(np.array([2.0, 0.0, 0.3]))
    for sub in SUBDIVISIONS:
        sphere = trimesh.creation.icosphere(subdivisions=sub, radius=0.5)
        asset = ObjectAsset(
            "bench", "icosphere", (Part(np.asarray(sphere.vertices), np.asarray(sphere.faces), Material("metal")),)
        )
        mesh = asset.to_trimesh()
        t0 = time.perf_counter()
        caster = lidar.make_embree_caster(mesh)
        caster.intersector.intersects_first(np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]))  # builds the BVH
        build_s = time.perf_counter() - t0
        refl = lidar.reflectivity_per_face(asset, cfg.reflectivity)
        for name, pattern in _ray_sets(mesh, world_from_sensor).items():
            dirs = pattern.dirs_sensor @ world_from_sensor[:3, :3].T
            origins = np.broadcast_to(world_from_sensor[:3, 3], dirs.shape).copy()
            raw_s = _best_time(partial(caster.intersector.intersects_first, origins, dirs), repeats)
            scan = partial(lidar.scan_points, caster, world_from_sensor, pattern, refl, cfg, model)
            pipe_s = _best_time(lambda scan=scan: scan(np.random.default_rng(1)), repeats)
            clean, measured, _ = lidar.scan_points(
                caster, world_from_sensor, pattern, refl, cfg, model, np.random.default_rng(0)
            )
            n = len(pattern.ring)
            rows.append(
                {
                    "faces": int(len(mesh.faces)),
                    "rays": name,
                    "n_rays": int(n),
                    "hit_fraction": len(clean["range"]) / n,
                    "bvh_build_s": build_s,
                    "raw_embree_rays_per_s": n / raw_s,
                    "pipeline_rays_per_s": n / pipe_s,
                    "ratio": raw_s / pipe_s,
                    "points": int(len(measured["range"])),
                }
            )
    return rows


def write_report(rows: list[dict], out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    lines = [
        "# LiDAR caster throughput",
        "",
        "`python -m polysense.bench.bench_lidar` (one run, best of 5 repeats). *Raw* is trimesh's Embree",
        "`intersects_first` (face index only); *pipeline* is `lidar.scan_points`: the same cast plus the",
        "float64 hit distance, normals, intensity, noise and dropouts. Same rays, same run; icospheres of",
        "radius 0.5 seen from 2 units; 2-core shared CPU machine, so absolute numbers are noisy.",
        "",
        "| triangles | rays | n rays | hit fraction | raw Embree (Mrays/s) | pipeline (Mrays/s) | pipeline / raw |",
        "|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['faces']:,} | {r['rays']} | {r['n_rays']:,} | {r['hit_fraction']:.2f} | "
            f"{r['raw_embree_rays_per_s'] / 1e6:.2f} | {r['pipeline_rays_per_s'] / 1e6:.2f} | {r['ratio']:.2f} |"
        )
    worst = min(r["ratio"] for r in rows)
    lines += [
        "",
        f"Worst pipeline / raw ratio: **{worst:.2f}** (aim: at least 0.5).",
        "",
        "![chart](bench_lidar.png)",
        "",
    ]
    (out_dir / "bench_lidar.md").write_text("\n".join(lines))

    fig, ax = plt.subplots(figsize=(8, 4))
    labels = [f"{r['faces'] // 1000 or r['faces']}{'k' if r['faces'] >= 1000 else ''} tris\n{r['rays']}" for r in rows]
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["raw_embree_rays_per_s"] / 1e6 for r in rows], 0.4, label="raw Embree intersects_first")
    ax.bar(x + 0.2, [r["pipeline_rays_per_s"] / 1e6 for r in rows], 0.4, label="LiDAR pipeline (attributes + noise)")
    for xi, r in zip(x, rows):
        ax.text(xi + 0.2, r["pipeline_rays_per_s"] / 1e6, f"{r['ratio']:.2f}x", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel("million rays / s")
    ax.set_title("LiDAR caster vs raw Embree, same rays")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "bench_lidar.png", dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=Path, default=Path("docs"))
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    rows = run(args.repeats)
    write_report(rows, args.out_dir)
    for r in rows:
        print(
            f"{r['faces']:>8} tris  {r['rays']:<20} raw {r['raw_embree_rays_per_s'] / 1e6:6.2f} Mrays/s  "
            f"pipeline {r['pipeline_rays_per_s'] / 1e6:6.2f} Mrays/s  ratio {r['ratio']:.2f}"
        )


if __name__ == "__main__":
    main()
