"""The stability suite's datasets (the generator's side of ``polysense compare --suite stability``).

:data:`polysense.model.evaluation.stability.SOURCES` names each generated set (views, families, a forced
material category, a camera rule); :func:`ensure_sources` makes them under one root with the suite's seed.
Sets with the generator's own cameras and materials run through the generator (``runner.run``); the others
through :func:`generate_custom`, which builds each object as the generator does (its asset builder with
``make_procedural_asset(uid, seed, category)``, its light rig, its sensors, its file layout and manifest) but with
the material category forced on every part or the cameras placed by :data:`CAMERA_RULES`, in a spawned process
(Blender stays out of the caller). This lives with the tools because the model never imports the generator
(docs/ARCHITECTURE.md).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from polysense.core import dataset_format, frames
from polysense.model.evaluation.stability import RESOLUTION, SAMPLES, SENSORS, SOURCES, SUITE_SEED, Source


def opposite_eyes(rng: np.random.Generator) -> list[np.ndarray]:
    """Two camera centres ~180 deg apart in azimuth (+-5 deg), elevations U[0, 30] deg, radius U[1.5, 2.2]."""
    a0 = rng.uniform(0, 2 * math.pi)
    az = [a0, a0 + math.pi + math.radians(rng.uniform(-5, 5))]
    return [frames.orbit_eye_world(rng.uniform(1.5, 2.2), math.radians(rng.uniform(0, 30)), a) for a in az]


def arc_eyes(rng: np.random.Generator) -> list[np.ndarray]:
    """Eight camera centres evenly over a 30 deg azimuth arc, one elevation U[0, 30] deg (+-2), one radius."""
    a0, e0, r = rng.uniform(0, 2 * math.pi), rng.uniform(0, 30), rng.uniform(1.5, 2.2)
    return [frames.orbit_eye_world(r, math.radians(e0 + rng.uniform(-2, 2)), a0 + math.radians(d))
            for d in np.linspace(0, 30, 8)]  # fmt: skip


CAMERA_RULES = {"opposite": opposite_eyes, "arc": arc_eyes}
"""Camera rules of the generated view-geometry sources: rng -> camera centres (world), looking at the origin."""


def generate_config(root: Path, source: Source, count: int):
    from polysense.generator.config import GenerateConfig

    return GenerateConfig(out=str(root), count=count, views=source.views, resolution=RESOLUTION, samples=SAMPLES,
                          sensors=SENSORS, seed=SUITE_SEED, write_glb=False, families=source.families)  # fmt: skip


def generate_custom(cfg_json: dict, category: str | None, cameras: str) -> list[str]:
    """Objects of ``cfg_json`` (a GenerateConfig) with a forced material ``category`` and/or cameras from
    ``CAMERA_RULES[cameras]``, written in the generator's format; runs in a spawned process (Blender)."""
    import os
    import shutil

    from polysense.core.cameras import Camera, sample_cameras
    from polysense.core.seeding import rng_for
    from polysense.generator.config import config_from_json
    from polysense.generator.lights import sample_light_rig
    from polysense.generator.object_pipeline import package_versions, run_sensors, write_ground_truth_mesh
    from polysense.generator.procedural import make_procedural_asset, procedural_uids
    from polysense.generator.sensor_api import SensorContext

    cfg = config_from_json(cfg_json)
    root = Path(cfg.out)
    root.mkdir(parents=True, exist_ok=True)
    done = dataset_format.finished_uids(root)
    written = []
    for uid in procedural_uids(cfg.count, cfg.families or None):
        if uid in done:
            continue
        t0 = time.perf_counter()
        asset = make_procedural_asset(uid, cfg.seed, category)
        rng = rng_for(cfg.seed, uid, "cameras")
        if cameras == "shell":
            cams = sample_cameras(cfg.resolved_cameras(), rng)
        else:
            K = frames.K_from_fov(math.radians(cfg.cameras.fov_x_deg), cfg.resolution, cfg.resolution)
            cams = [Camera(K.copy(), frames.look_at_world_from_cam_cv(e, np.zeros(3)), cfg.resolution, cfg.resolution)
                    for e in CAMERA_RULES[cameras](rng)]  # fmt: skip
        rig = sample_light_rig(cfg.lights, rng_for(cfg.seed, uid, "lights"))
        tmp = root / ".tmp" / f"{uid}.{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        ctx = SensorContext(asset=asset, cameras=tuple(cams), lights=rig, out_dir=tmp, dataset_seed=cfg.seed)
        files = write_ground_truth_mesh(asset, tmp, False)
        view_files: dict[int, dict[str, str]] = {i: {} for i in range(len(cams))}
        for out in run_sensors(ctx, cfg).values():
            for i, fmap in out.view_files.items():
                view_files.setdefault(i, {}).update(fmap)
            files.update(out.object_files)
        dataset_format.write_json_atomic(tmp / "cameras.json", dataset_format.cameras_json(cams, view_files))
        meta = {"format_version": dataset_format.FORMAT_VERSION, "uid": uid, "source": asset.source,
                "family": asset.family, "shape_tags": list(asset.shape_tags), "categories": asset.categories,
                "ground_truth_mesh": files["mesh"], "files": files, "seed": cfg.seed,
                "stability": {"category": category, "cameras": cameras}, "convention": dataset_format.CONVENTION,
                "config": cfg.to_json(), "versions": package_versions()}  # fmt: skip
        dataset_format.write_json_atomic(tmp / "meta.json", meta)
        os.replace(tmp, root / uid)
        dataset_format.append_jsonl(root / "manifest.jsonl", {"uid": uid, "dir": uid, "family": asset.family,
                                                              "categories": asset.categories, "views": len(cams),
                                                              "seconds": round(time.perf_counter() - t0, 3)})  # fmt: skip
        written.append(uid)
    shutil.rmtree(root / ".tmp", ignore_errors=True)
    return written


def ensure_source(root: Path, name: str, count: int) -> Path:
    """Generate (or finish) the dataset of source ``name`` with ``count`` objects under ``root/name``."""
    src = SOURCES[name]
    path = Path(root) / name
    if path.is_dir() and len(dataset_format.list_objects(path)) >= count:
        return path
    cfg = generate_config(path, src, count)
    if src.category is None and src.cameras == "shell":
        from polysense.generator import runner

        summary = runner.run(cfg, progress=False)
        if summary.failed:
            raise RuntimeError(f"stability.py: generating {name}: {summary.failed[0]['error']}")
    else:
        import concurrent.futures
        import multiprocessing as mp

        path.mkdir(parents=True, exist_ok=True)
        dataset_format.write_json_atomic(path / "config.json", cfg.to_json())
        with concurrent.futures.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
            pool.submit(generate_custom, cfg.to_json(), src.category, src.cameras).result()
    return path


def ensure_sources(root: Path, count: int) -> tuple[dict[str, Path], float]:
    """Every source of the suite with at least ``count`` objects under ``root`` (generated or finished as
    needed); returns ``{source name: dataset root}`` and the seconds spent generating."""
    t0 = time.perf_counter()
    paths = {name: ensure_source(Path(root), name, count) for name in sorted(SOURCES)}
    return paths, time.perf_counter() - t0
