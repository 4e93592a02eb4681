"""The add-on's splat display (addon/gaussian_display.py, ``SPLATS``) against the reference rasterizer.

The same Gaussians (a 3DGS PLY) from the same camera (OpenCV ``world_from_cam`` [4,4] and ``K_px`` [3,3],
core/frames.py): rendered by Cycles in a fresh bpy process (:func:`render_blender`), and by
model/reconstruction/gaussian_render.py (:func:`render_reference`, the project's reference). Both images are
display (sRGB) values in [0, 1], [H, W, 3]; :func:`compare` gives PSNR and SSIM.

Sampling: the Cycles render uses a pixel filter of ``filter_px`` (0.01: every sample at the pixel centre,
as the reference evaluates there) and no denoising; with emission and transparency only it is deterministic,
so one sample suffices. The reference adds 0.3 px^2 to each projected covariance (3DGS's dilation) and
blends in display space, as 3DGS viewers do; Blender blends in linear light. ``render_reference(...,
linear_blend=True)`` blends the same colours in linear light, which separates the two effects: what it
leaves is the geometry (projection, falloff, order), what it removes is the colour space of the blend.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from polysense.core import image_io

_BLENDER_SCRIPT = r"""
import json, sys, time
import numpy as np
import bpy
from mathutils import Matrix
import polysense.addon as addon
from polysense.addon import gaussian_display, ply_operators
from polysense.core import frames
ply, spec_path, out = sys.argv[1:4]
spec = json.load(open(spec_path))
bpy.ops.wm.read_factory_settings(use_empty=True)
addon.register()
scene = bpy.context.scene
t0 = time.perf_counter()
ply_operators.import_gaussian_ply(bpy.context, ply, axes="NONE", display_mode="SPLATS")
import_s = time.perf_counter() - t0
gaussian_display.splat_render_settings(scene, viewer_blend=spec["viewer_blend"])
K, W, H = np.array(spec["K"]), spec["width"], spec["height"]
cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
scene.collection.objects.link(cam)
lens = frames.blender_lens_from_K(K, W, H)
cam.data.lens, cam.data.sensor_width, cam.data.sensor_fit = lens["lens_mm"], lens["sensor_width_mm"], lens["sensor_fit"]
cam.data.shift_x, cam.data.shift_y, cam.data.clip_start = lens["shift_x"], lens["shift_y"], 1e-3
cam.matrix_world = Matrix(frames.world_from_cam_cv_to_gl(np.array(spec["world_from_cam"])).tolist())
scene.camera = cam
scene.world = bpy.data.worlds.new("background")
scene.world.use_nodes = True
bg = spec["background"]
if not spec["viewer_blend"]:
    bg = ((bg + 0.055) / 1.055) ** 2.4  # display value -> linear: the Standard view shows it as given
scene.world.node_tree.nodes["Background"].inputs["Color"].default_value = (bg, bg, bg, 1.0)
r = scene.render
r.engine, r.resolution_x, r.resolution_y, r.resolution_percentage = "CYCLES", W, H, 100
r.filter_size = spec["filter_px"]
scene.cycles.device, scene.cycles.samples = "CPU", spec["samples"]
scene.cycles.use_denoising = scene.cycles.use_adaptive_sampling = False
scene.view_settings.look = "None"
r.image_settings.file_format, r.image_settings.color_depth, r.image_settings.color_mode = "PNG", "16", "RGB"
r.filepath = out
t0 = time.perf_counter()
bpy.ops.render.render(write_still=True)
print("SPLAT_JSON " + json.dumps({"render_s": time.perf_counter() - t0, "import_s": import_s}))
"""


def read_png(path: str | os.PathLike) -> np.ndarray:
    """An 8 or 16-bit PNG as float [H, W, 3] in [0, 1] (pypng: Pillow reads 16-bit RGB as 8-bit)."""
    import png

    width, height, rows, info = png.Reader(filename=str(path)).asDirect()
    img = np.vstack([np.asarray(row, np.float64) for row in rows]).reshape(height, width, info["planes"])
    return img[..., :3] / (2 ** info["bitdepth"] - 1)


def render_blender(
    ply: str | os.PathLike, K_px: np.ndarray, world_from_cam: np.ndarray, width: int, height: int,
    background: float = 1.0, samples: int = 1, filter_px: float = 0.01, viewer_blend: bool = False,
    timeout_s: float = 1800,
) -> tuple[np.ndarray, dict]:  # fmt: skip
    """Cycles render of ``ply`` in splat mode: (image [H, W, 3] display values, {"render_s", "import_s"}).
    ``viewer_blend``: gaussian_display.splat_render_settings's (Raw view, display-value blending)."""
    with tempfile.TemporaryDirectory(prefix="splat_fidelity_") as tmp:
        spec = {"K": np.asarray(K_px).tolist(), "world_from_cam": np.asarray(world_from_cam).tolist(),
                "width": int(width), "height": int(height), "background": float(background),
                "samples": int(samples), "filter_px": float(filter_px), "viewer_blend": bool(viewer_blend)}  # fmt: skip
        (Path(tmp) / "spec.json").write_text(json.dumps(spec))
        (Path(tmp) / "render.py").write_text(_BLENDER_SCRIPT)
        out = Path(tmp) / "splats.png"
        env = {**os.environ, "BLENDER_USER_RESOURCES": str(Path(tmp) / "user")}
        cmd = [sys.executable, str(Path(tmp) / "render.py"), str(ply), str(Path(tmp) / "spec.json"), str(out)]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout_s)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("SPLAT_JSON ")]
        if proc.returncode != 0 or not lines:
            raise RuntimeError(f"splat render failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
        return read_png(out), json.loads(lines[-1][len("SPLAT_JSON ") :])


def render_reference(
    ply: str | os.PathLike, K_px: np.ndarray, world_from_cam: np.ndarray, width: int, height: int,
    background: float = 1.0, linear_blend: bool = False,
) -> np.ndarray:  # fmt: skip
    """model/reconstruction/gaussian_render.py's image of ``ply`` [H, W, 3] (display values; float64)."""
    import torch

    from polysense.core import frames
    from polysense.core.gaussian_ply import read_gaussian_ply
    from polysense.model.reconstruction.gaussian_render import render_gaussians

    data = read_gaussian_ply(ply)
    R = np.stack([frames.quat_wxyz_to_matrix(q) for q in data.quats_wxyz()])  # [N, 3, 3]
    cov_w = R @ (data.scales()[:, :, None] ** 2 * np.transpose(R, (0, 2, 1)))  # R diag(s^2) R^T
    colors = np.clip(data.colors_rgb(), 0.0, 1.0)
    bg = np.full(3, float(background))
    if linear_blend:
        colors, bg = image_io.srgb_to_linear(colors, np.float64), image_io.srgb_to_linear(bg, np.float64)

    def t(a):
        return torch.as_tensor(np.asarray(a, np.float64))

    rgb, _ = render_gaussians(t(data.positions), t(cov_w), t(colors), t(data.opacities()), t(world_from_cam),
                              t(K_px), int(width), int(height), background=t(bg))  # fmt: skip
    rgb = rgb.numpy()
    return image_io.linear_to_srgb(rgb, np.float64) if linear_blend else rgb


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio (dB) of two images in [0, 1]."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Structural similarity of two [H, W, 3] images in [0, 1] (scikit-image, 7 px window)."""
    from skimage.metrics import structural_similarity

    return float(structural_similarity(a, b, channel_axis=2, data_range=1.0))


def compare(
    ply: str | os.PathLike, K_px: np.ndarray, world_from_cam: np.ndarray, width: int, height: int,
    background: float = 1.0,
) -> dict:  # fmt: skip
    """The splat render in both blend modes against the reference: ``standard`` (the default: linear light,
    Standard view; also its PSNR against the reference's linear-blend twin) and ``viewer_blend``, each with
    ``psnr_db``, ``ssim``, ``render_s`` and its ``image``; ``reference`` the reference image."""
    ref = render_reference(ply, K_px, world_from_cam, width, height, background)
    ref_linear = render_reference(ply, K_px, world_from_cam, width, height, background, linear_blend=True)
    out: dict = {"reference": ref}
    for mode in ("standard", "viewer_blend"):
        image, timing = render_blender(ply, K_px, world_from_cam, width, height, background,
                                       viewer_blend=mode == "viewer_blend")  # fmt: skip
        out[mode] = {
            "psnr_db": psnr(image, ref),
            "ssim": ssim(image, ref),
            "render_s": timing["render_s"],
            "image": image,
        }
    out["standard"]["psnr_linear_blend_db"] = psnr(out["standard"]["image"], ref_linear)
    return out


def random_gaussians(path: str | os.PathLike, n: int, rng: np.random.Generator, spread: float = 1.0,
                     log_scale: float = -4.0) -> Path:  # fmt: skip
    """``n`` random Gaussians (normal centres of std ``spread``, log-normal scales) written as a 3DGS PLY."""
    from polysense.core.gaussian_ply import write_gaussian_ply

    q = rng.normal(size=(n, 4))
    return write_gaussian_ply(
        path, rng.normal(0.0, spread, (n, 3)), np.exp(rng.normal(log_scale, 0.4, (n, 3))),
        q / np.linalg.norm(q, axis=1, keepdims=True), rng.uniform(0.3, 0.95, n), rng.uniform(size=(n, 3)),
    )  # fmt: skip


def orbit_world_from_cam(world_from_cam: np.ndarray, center_world: np.ndarray, angle_rad: float) -> np.ndarray:
    """OpenCV ``world_from_cam`` [4,4] turned by ``angle_rad`` about the camera's own y axis through
    ``center_world`` [3] (a novel view at the same distance, still looking at the centre if it did)."""
    axis = np.asarray(world_from_cam, np.float64)[:3, 1]
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    rot = np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k)  # Rodrigues
    turn = np.eye(4)
    turn[:3, :3], turn[:3, 3] = rot, np.asarray(center_world) - rot @ np.asarray(center_world)
    return turn @ np.asarray(world_from_cam, np.float64)
