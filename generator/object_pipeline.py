"""Generate one object folder: build the asset, sample cameras and lights, run the sensors, write the
format files, then move the folder into place. Runs inside a worker process (or inline).

Completeness: everything is written under ``<root>/.tmp/<uid>.<pid>/`` and renamed to ``<root>/<uid>/``
only at the end; the caller appends the manifest line after the rename. A folder is therefore either
absent, or complete.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import os
import platform
import shutil
import time
from pathlib import Path

import numpy as np

from polysense.core import dataset_format as fmt
from polysense.core import frames
from polysense.core.cameras import sample_cameras
from polysense.core.seeding import rng_for
from polysense.generator import exposure
from polysense.generator.asset import ObjectAsset
from polysense.generator.config import GenerateConfig
from polysense.generator.lights import LightRig, sample_light_rig
from polysense.generator.sensor_api import SensorContext, SensorOutput
from polysense.generator.sources import SourceItem, build_asset

IMAGE_SENSORS = frozenset({"rgb", "depth", "normal", "mask"})


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in ("polysense", "numpy", "trimesh", "bpy", "mitsuba", "pyrender", "embreex", "OpenEXR", "torch"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def write_ground_truth_mesh(asset: ObjectAsset, out_dir: Path, write_glb: bool) -> dict[str, str]:
    """mesh.ply (merged, world frame, Z up) and optionally mesh.glb (textured, glTF Y-up axes)."""
    import trimesh

    files = {"mesh": "mesh.ply"}
    asset.to_trimesh().export(out_dir / "mesh.ply")
    if write_glb:
        scene = trimesh.Scene()
        for i, part in enumerate(asset.parts):
            v = frames.transform_points(frames.GLTF_FROM_WORLD, part.vertices_world)
            m = part.material
            tex = None
            if m.texture_rgb is not None and part.uv is not None:
                from PIL import Image

                tex = Image.fromarray(m.texture_rgb)
            srgb = [float(c) ** (1 / 2.2) for c in m.base_color_rgb]
            pbr = trimesh.visual.material.PBRMaterial(
                name=f"{m.category}_{i}",
                baseColorFactor=[*srgb, 1.0 - 0.7 * m.transmission],
                metallicFactor=m.metallic,
                roughnessFactor=m.roughness,
                baseColorTexture=tex,
            )
            visual = trimesh.visual.TextureVisuals(uv=part.uv, material=pbr) if part.uv is not None else None
            mesh = trimesh.Trimesh(v, part.faces, process=False)
            if visual is not None:
                mesh.visual = visual
            scene.add_geometry(mesh, geom_name=part.name or f"part_{i}")
        scene.export(out_dir / "mesh.glb")
        files["mesh_glb"] = "mesh.glb"
    return files


def run_sensors(ctx: SensorContext, cfg: GenerateConfig, on_stage=None) -> dict[str, SensorOutput]:
    """Run every enabled sensor; returns outputs by sensor group name."""
    sensors = set(cfg.sensors)
    outputs: dict[str, SensorOutput] = {}
    image = frozenset(sensors & IMAGE_SENSORS)

    def stage(name):
        if on_stage is not None:
            on_stage(name)

    if image:
        if cfg.geometry_backend == "pyrender" and "rgb" not in image:
            from polysense.generator import geometry_render

            stage("pyrender")
            outputs["geometry"] = geometry_render.render(ctx, cfg.geometry, image)
        else:
            from polysense.generator import cycles_render

            cycles_set = image if cfg.geometry_backend == "cycles" else frozenset({"rgb"})
            stage("cycles")
            outputs["cycles"] = cycles_render.render(ctx, cfg.resolved_cycles(), cycles_set)
            # The exposure Cycles chose is a scale of the whole rig: the other sensors render under it too.
            ctx = dataclasses.replace(ctx, lights=exposed_rig(ctx.lights, outputs))
            rest = image - cycles_set
            if rest:
                from polysense.generator import geometry_render

                stage("pyrender")
                outputs["geometry"] = geometry_render.render(ctx, cfg.geometry, frozenset(rest))
    if "polarization" in sensors:
        from polysense.generator import mitsuba_render

        stage("polarization")
        outputs["polarization"] = mitsuba_render.render(ctx, cfg.polarization)
    if "lidar" in sensors:
        from polysense.generator import lidar

        stage("lidar")
        outputs["lidar"] = lidar.render(ctx, cfg.lidar)
    if "points" in sensors:
        from polysense.generator import surface_points

        stage("points")
        outputs["points"] = surface_points.render(ctx, cfg.points)
    return outputs


def exposed_rig(rig: LightRig, outputs: dict[str, SensorOutput]) -> LightRig:
    """The rig as the images saw it: ``rig`` scaled by the Cycles exposure factor (1 without RGB)."""
    cycles = outputs.get("cycles")
    scale = float(cycles.meta.get("exposure_scale", 1.0)) if cycles is not None else 1.0
    return rig if scale == 1.0 else rig.scaled(scale)


def clipped_fractions(obj_dir: Path, view_files: dict[int, dict[str, str]]) -> list[float] | None:
    """Per view, the fraction of foreground pixels of ``rgb/*.png`` at >= 0.95 in all channels (None without RGB).

    The foreground is the view's mask when one was written, else the PNG's alpha >= 0.5."""
    from PIL import Image

    if not view_files or any("rgb" not in view_files[i] for i in view_files):
        return None
    out = []
    for i in sorted(view_files):
        rgba = np.asarray(Image.open(obj_dir / view_files[i]["rgb"]).convert("RGBA"))
        if "mask" in view_files[i]:
            fg = np.asarray(Image.open(obj_dir / view_files[i]["mask"]).convert("L")) > 127
        else:
            fg = rgba[..., 3] >= 128
        out.append(round(exposure.clipped_fraction(rgba[..., :3], fg), 6))
    return out


def generate_object(item: SourceItem, cfg: GenerateConfig, root: Path, on_stage=None) -> dict:
    """Write ``<root>/<uid>/`` completely or not at all; returns the manifest record.

    Raises on failure (the caller records the error); the temporary folder is removed in that case."""
    root = Path(root)
    t0 = time.perf_counter()
    tmp = root / ".tmp" / f"{item.uid}.{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        asset = build_asset(item, cfg.seed, cfg.up_axis)
        cameras = sample_cameras(cfg.resolved_cameras(), rng_for(cfg.seed, item.uid, "cameras"))
        rig = sample_light_rig(cfg.lights, rng_for(cfg.seed, item.uid, "lights"))
        ctx = SensorContext(asset=asset, cameras=tuple(cameras), lights=rig, out_dir=tmp, dataset_seed=cfg.seed)
        t_setup = time.perf_counter()
        files = write_ground_truth_mesh(asset, tmp, cfg.write_glb)
        outputs = run_sensors(ctx, cfg, on_stage)
        t_sensors = time.perf_counter()

        view_files: dict[int, dict[str, str]] = {i: {} for i in range(len(cameras))}
        sensor_meta = {}
        for name, out in outputs.items():
            for i, fmap in out.view_files.items():
                view_files.setdefault(i, {}).update(fmap)
            files.update(out.object_files)
            sensor_meta[name] = out.meta
        rig = exposed_rig(rig, outputs)
        clipped = clipped_fractions(tmp, view_files)
        specular = sorted(set(asset.categories) & {"metal", "glass", "glossy_plastic"})
        why = f"; {', '.join(specular)}: highlights of lights stay white" if specular else ""
        clip_warnings = [
            f"view {i}: {100 * c:.1f} % of the foreground clipped (>= {exposure.CLIP_LEVEL} in all channels{why})"
            for i, c in enumerate(clipped or [])
            if c > exposure.WARN_CLIPPED_FRACTION
        ]
        fmt.write_json_atomic(tmp / "cameras.json", fmt.cameras_json(cameras, view_files))
        fmt.write_json_atomic(tmp / "transforms.json", fmt.transforms_json(cameras, view_files))
        bounds = asset.bounds_world()
        meta = {
            "format_version": fmt.FORMAT_VERSION,
            "uid": item.uid,
            "source": asset.source,
            "family": asset.family,
            "shape_tags": list(asset.shape_tags),
            "categories": asset.categories,
            "parts": [
                {"name": p.name, "faces": int(len(p.faces)), "material": p.material.to_json()} for p in asset.parts
            ],
            "normalization": {
                "world_from_source": np.asarray(asset.world_from_source).tolist(),
                "rule": "largest bbox side = 1, bbox centred at origin, Z up",
                "bounds_world": bounds.tolist(),
            },
            "ground_truth_mesh": files["mesh"],
            "files": files,
            "seed": cfg.seed,
            "lights": rig.to_json(),
            "exposure": {
                "rule": cfg.cycles.exposure if clipped is not None else None,
                "scale": float(outputs["cycles"].meta.get("exposure_scale", 1.0)) if "cycles" in outputs else 1.0,
                "clip_level": exposure.CLIP_LEVEL,
                "clipped_fraction": clipped,
            },
            "convention": fmt.CONVENTION,
            "warnings": list(asset.warnings) + clip_warnings,
            "sensors": sensor_meta,
            "timings_s": {"setup": t_setup - t0, "sensors": t_sensors - t_setup},
            "config": cfg.to_json(),
            "versions": package_versions(),
        }
        fmt.write_json_atomic(tmp / "meta.json", meta)
        final = root / item.uid
        if final.exists():  # --overwrite, or a folder a killed run renamed but never listed
            trash = root / ".tmp" / f"{item.uid}.old.{os.getpid()}"
            os.replace(final, trash)
            shutil.rmtree(trash, ignore_errors=True)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {
        "uid": item.uid,
        "dir": item.uid,
        "source": asset.source,
        "family": asset.family,
        "categories": asset.categories,
        "views": len(cameras),
        "seconds": round(time.perf_counter() - t0, 3),
        "clip_warnings": clip_warnings,  # for the run summary; the runner keeps it out of the manifest
    }
