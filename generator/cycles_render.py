"""Cycles (CPU, through the ``bpy`` module) sensor: RGB, depth, world normals and foreground masks.

Two renders per view, no compositor (Blender 5 removed ``scene.node_tree``):

* **beauty** (``cfg.samples`` spp, Blackman-Harris filter ``cfg.filter_width_px``): the Combined pass as a
  float32 multilayer EXR, read back in numpy. Combined is linear, premultiplied RGBA with
  ``film_transparent`` (alpha = coverage). Every view is rendered before any PNG is written, so that one
  exposure factor for the object can be chosen (``cfg.exposure``, :mod:`polysense.generator.exposure`:
  "highlight_cap" darkens an object just enough that at most ``cfg.max_clipped_fraction`` of each view's
  foreground is white in all channels; "fixed" keeps the factor 1). The PNG is made in numpy: scale by the
  factor, un-premultiply, clip to [0, 1], sRGB OETF — exactly what Blender's "Standard" view transform does
  — then 8-bit; alpha is stored straight. ``rgb_linear/*.exr`` (optional) keeps the scaled premultiplied
  linear RGBA. Scaling the image is scaling every light and the ambient by the factor (Cycles is linear in
  emitted power, up to its indirect-light clamp), which is how the pipeline hands the other sensors the
  same exposure.
* **data** (1 spp, filter width ``cfg.data_filter_width_px`` ≈ 0 so the one camera ray passes through the
  pixel centre, no bounces): the view-layer Depth and Normal passes. Measured on bpy 5.0.1 (and checked in
  ``tests/generator/test_cycles_render.py``): Depth.Z is the planar z-distance (not ray length), the
  background gets 1e10 (converted to +inf), Normal is world space (0 on background).

Blender 5 writes multilayer EXRs as *multi-part* files (one part per pass); ``exr_io.read_exr`` reads every
part. Blender's per-frame log lines ("Saved: ...") are kept off stdout so progress bars stay readable.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path
from typing import Literal

import numpy as np

from polysense.core import exr_io, image_io
from polysense.generator import exposure, studio_template
from polysense.generator.sensor_api import SensorContext, SensorOutput

CYCLES_SENSORS = frozenset({"rgb", "depth", "normal", "mask"})
#: Cycles writes this depth where a camera ray hits nothing; anything at least this far is background.
BACKGROUND_DEPTH_MIN = 1e9


@dataclasses.dataclass(frozen=True)
class CyclesConfig:
    """Cycles CPU render settings."""

    samples: int = 32
    """Samples per pixel of the beauty (RGB) render; a fixed count (adaptive sampling is off)."""
    filter_width_px: float = 1.5
    """Blackman-Harris pixel filter width of the beauty render (Blender's default)."""
    data_filter_width_px: float = 0.01
    """Filter width of the 1-spp data render: ~0 puts each ray at the pixel centre (exact depth/normal)."""
    max_bounces: int = 8
    """Total light-path bounces of the beauty render (glass needs several)."""
    threads: int = 0
    """CPU render threads; 0 = all cores."""
    write_linear_exr: bool = False
    """Also write ``rgb_linear/{i:04d}.exr`` (linear, premultiplied RGBA)."""
    denoise: bool = False
    """OpenImageDenoise on the beauty render (off by default: it is slow on CPU and not noise-free anyway)."""
    seed: int | None = None
    """Cycles seed; None derives it from ``ctx.rng("cycles")`` (same dataset seed + uid -> same noise)."""
    template: str = "auto"
    """"auto": ``studio.blend`` when found, else the studio built in code; "blend" or "code" to force one."""
    persistent_data: bool = True
    """Keep Cycles' scene (BVH, images) between the views of one object."""
    exposure: Literal["highlight_cap", "fixed"] = "highlight_cap"
    """"highlight_cap": scale the object's lights by the largest factor <= 1 that keeps at most
    ``max_clipped_fraction`` of each view's foreground from clipping, counting diffuse-lit pixels only (the
    highlights of lights in metal and glass stay white; docs/exposure.md); "fixed": the rig as sampled."""
    max_clipped_fraction: float = 0.01
    """Fraction of a view's foreground allowed to be white (>= 0.95 in all channels) under "highlight_cap"."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.max_clipped_fraction < 1.0:
            raise ValueError(f"cycles: max_clipped_fraction must be in [0, 1), got {self.max_clipped_fraction}")


def _pass(chans: dict[str, np.ndarray], name: str, path: Path) -> np.ndarray:
    for key, arr in chans.items():
        if key == name or key.endswith("." + name):
            return arr
    raise ValueError(f"{path}: Cycles EXR lacks channel {name!r} (has {sorted(chans)})")


def premultiplied_to_png_rgba(rgba_premult: np.ndarray) -> np.ndarray:
    """Linear premultiplied RGBA [H,W,4] -> uint8 RGBA [H,W,4]: straight alpha, sRGB-encoded colour."""
    rgba = np.asarray(rgba_premult, dtype=np.float64)
    alpha = np.clip(rgba[..., 3:4], 0.0, 1.0)
    straight = np.where(alpha > 1e-6, rgba[..., :3] / np.maximum(alpha, 1e-6), 0.0)
    out = np.empty(rgba.shape[:2] + (4,), np.uint8)
    out[..., :3] = np.round(image_io.linear_to_srgb(straight, np.float64) * 255.0).astype(np.uint8)
    out[..., 3] = np.round(alpha[..., 0] * 255.0).astype(np.uint8)
    return out


def cycles_depth_to_depth_z(depth_pass: np.ndarray) -> np.ndarray:
    """Cycles Depth.Z [H,W] (planar, 1e10 on background) -> depth_z [H,W] float32 with +inf on background."""
    d = np.asarray(depth_pass, dtype=np.float32).copy()
    d[~np.isfinite(d) | (d >= BACKGROUND_DEPTH_MIN) | (d <= 0.0)] = np.inf
    return d


def cycles_normal_to_unit(normal_pass: np.ndarray, foreground: np.ndarray) -> np.ndarray:
    """Cycles Normal [H,W,3] (world space) -> unit normals, exactly 0 where ``foreground`` is False."""
    n = np.asarray(normal_pass, dtype=np.float64)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    unit = np.where(norm > 1e-12, n / np.maximum(norm, 1e-12), 0.0)
    unit[~foreground] = 0.0
    return unit.astype(np.float32)


def _render_to_exr(bpy, scene, path: Path) -> dict[str, np.ndarray]:
    from polysense.generator import bpy_scene

    scene.render.filepath = str(path)
    with bpy_scene.quiet_stdout():
        bpy.ops.render.render(write_still=True)
    if not path.is_file():
        raise ValueError(f"{path}: Cycles did not write the render")
    return exr_io.read_exr(path)


def render(ctx: SensorContext, cfg: CyclesConfig, sensors: frozenset[str]) -> SensorOutput:
    """Render ``sensors`` ⊆ {"rgb","depth","normal","mask"} for every camera of ``ctx`` with Cycles.

    Writes under ``ctx.out_dir``: ``rgb/{i:04d}.png`` (RGBA8, sRGB), ``rgb_linear/{i:04d}.exr`` (optional),
    ``depth/{i:04d}.exr`` (z-distance, +inf background), ``normal/{i:04d}.exr`` (world unit normals, 0 on
    background), ``mask/{i:04d}.png`` (uint8 255 where depth is finite, else 0).
    """
    sensors = frozenset(sensors)
    unknown = sensors - CYCLES_SENSORS
    if unknown:
        raise ValueError(f"cycles_render: unsupported sensors {sorted(unknown)}; supported {sorted(CYCLES_SENSORS)}")
    if not ctx.cameras:
        raise ValueError("cycles_render: ctx.cameras is empty")

    import bpy
    from PIL import Image

    from polysense.generator import bpy_scene

    seed = int(cfg.seed) if cfg.seed is not None else int(ctx.rng("cycles").integers(0, 2**31 - 1))
    out_dir = Path(ctx.out_dir)
    need_data = bool(sensors & {"depth", "normal", "mask"})
    subdirs = [s for s in ("rgb", "depth", "normal", "mask") if s in sensors]
    if "rgb" in sensors and cfg.write_linear_exr:
        subdirs.append("rgb_linear")
    for sub in subdirs:
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    view_files: dict[int, dict[str, str]] = {i: {} for i in range(len(ctx.cameras))}
    exposure_scale = 1.0
    t0 = time.perf_counter()
    timings = {"setup_s": 0.0, "beauty_s": 0.0, "data_s": 0.0, "write_s": 0.0}
    with (
        tempfile.TemporaryDirectory(prefix="cycles_", dir=out_dir) as tmp,
        bpy_scene.object_scene(ctx.asset, ctx.lights, cfg.template) as handles,
    ):
        scene = handles.scene
        scene.cycles.use_denoising = False
        timings["setup_s"] = time.perf_counter() - t0
        if "rgb" in sensors:
            studio_template.configure_render(
                scene,
                samples=cfg.samples,
                threads=cfg.threads,
                seed=seed,
                filter_width_px=cfg.filter_width_px,
                max_bounces=cfg.max_bounces,
                persistent_data=cfg.persistent_data,
            )
            scene.cycles.use_denoising = bool(cfg.denoise)
            studio_template.configure_diffuse_passes(bpy.context.view_layer, cfg.exposure == "highlight_cap")
            limits = []  # per view: the largest exposure factor that keeps it within max_clipped_fraction
            for i, cam in enumerate(ctx.cameras):
                t = time.perf_counter()
                bpy_scene.set_camera(scene, handles.camera_object, cam)
                path = Path(tmp) / f"beauty_{i:04d}.exr"
                chans = _render_to_exr(bpy, scene, path)
                timings["beauty_s"] += time.perf_counter() - t
                t = time.perf_counter()
                if cfg.exposure == "highlight_cap":
                    rgba = np.stack([_pass(chans, f"Combined.{c}", path) for c in "RGBA"], axis=-1)
                    straight, fg = exposure.straight_rgb_and_foreground(rgba)
                    diffuse = [
                        (_pass(chans, f"Diffuse Direct.{c}", path) + _pass(chans, f"Diffuse Indirect.{c}", path))
                        * _pass(chans, f"Diffuse Color.{c}", path)
                        for c in "RGB"
                    ]
                    # Light and colour passes are each weighted by coverage: their product by coverage squared.
                    diffuse_premult = np.stack(diffuse, axis=-1) / np.maximum(rgba[..., 3:4], 1e-6)
                    counted = exposure.diffuse_lit(rgba[..., :3], diffuse_premult, fg)
                    limits.append(exposure.view_exposure_limit(straight, fg, cfg.max_clipped_fraction, counted))
                timings["write_s"] += time.perf_counter() - t
            exposure_scale = float(min([1.0, *limits]))
            for i in range(len(ctx.cameras)):
                t = time.perf_counter()
                path = Path(tmp) / f"beauty_{i:04d}.exr"
                chans = exr_io.read_exr(path)
                rgba = np.stack([_pass(chans, f"Combined.{c}", path) for c in "RGBA"], axis=-1)
                if exposure_scale != 1.0:
                    rgba[..., :3] *= np.float32(exposure_scale)
                rel = f"rgb/{i:04d}.png"
                Image.fromarray(premultiplied_to_png_rgba(rgba), mode="RGBA").save(out_dir / rel)
                view_files[i]["rgb"] = rel
                if cfg.write_linear_exr:
                    rel = f"rgb_linear/{i:04d}.exr"
                    exr_io.write_rgb_exr(out_dir / rel, rgba)
                    view_files[i]["rgb_linear"] = rel
                path.unlink()
                timings["write_s"] += time.perf_counter() - t
        if need_data:
            studio_template.configure_render(
                scene,
                samples=1,
                threads=cfg.threads,
                seed=seed,
                filter_width_px=cfg.data_filter_width_px,
                max_bounces=0,
                persistent_data=cfg.persistent_data,
            )
            studio_template.configure_data_passes(bpy.context.view_layer)
            studio_template.configure_diffuse_passes(bpy.context.view_layer, False)
            for i, cam in enumerate(ctx.cameras):
                t = time.perf_counter()
                bpy_scene.set_camera(scene, handles.camera_object, cam)
                path = Path(tmp) / f"data_{i:04d}.exr"
                chans = _render_to_exr(bpy, scene, path)
                timings["data_s"] += time.perf_counter() - t
                t = time.perf_counter()
                depth = cycles_depth_to_depth_z(_pass(chans, "Depth.Z", path))
                fg = np.isfinite(depth)
                if "depth" in sensors:
                    rel = f"depth/{i:04d}.exr"
                    exr_io.write_depth_exr(out_dir / rel, depth)
                    view_files[i]["depth"] = rel
                if "normal" in sensors:
                    normal_pass = np.stack([_pass(chans, f"Normal.{c}", path) for c in "XYZ"], axis=-1)
                    rel = f"normal/{i:04d}.exr"
                    exr_io.write_rgb_exr(out_dir / rel, cycles_normal_to_unit(normal_pass, fg))
                    view_files[i]["normal"] = rel
                if "mask" in sensors:
                    rel = f"mask/{i:04d}.png"
                    Image.fromarray(np.where(fg, 255, 0).astype(np.uint8), mode="L").save(out_dir / rel)
                    view_files[i]["mask"] = rel
                path.unlink()
                timings["write_s"] += time.perf_counter() - t
        template_used = handles.template
    meta = {
        "renderer": "cycles",
        "device": "CPU",
        "blender_version": bpy.app.version_string,
        "template": template_used,
        "samples": int(cfg.samples),
        "data_samples": 1,
        "seed": seed,
        "denoise": bool(cfg.denoise),
        "threads": int(cfg.threads),
        "views": len(ctx.cameras),
        "sensors": sorted(sensors),
        "rgb_encoding": "PNG RGBA8, straight alpha, sRGB OETF (= Standard view transform) of exposure_scale x "
        "linear radiance",
        "exposure": cfg.exposure,
        "exposure_scale": exposure_scale,
        "max_clipped_fraction": float(cfg.max_clipped_fraction),
        "rgb_linear_encoding": "EXR RGBA float32, linear, premultiplied alpha" if cfg.write_linear_exr else None,
        **{k: round(v, 4) for k, v in timings.items()},
        "total_s": round(time.perf_counter() - t0, 4),
    }
    return SensorOutput(view_files=view_files, meta=meta)
