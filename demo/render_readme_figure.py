"""Render imported Gaussians and the mesh of a reconstruct output folder side by side (Cycles, small).

``python demo/render_readme_figure.py RECON_DIR [--out docs/addon_render.png] [--size 256] [--samples 16]``

Imports ``RECON_DIR`` with the add-on's own code path (``reconstruction_import.import_reconstruction``),
renders the Gaussians alone and the mesh alone from the first predicted camera (or, without cameras.json,
a camera placed in front of the Gaussians), and writes the two renders side by side as one PNG.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "docs" / "addon_render.png"


def _setup_scene(scene, size: int, samples: int) -> None:
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.cycles.transparent_max_bounces = 64
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"


def _fallback_camera(scene, gaussians):
    """A camera looking at the Gaussians' bounding box from the reconstruction's -Z_cv side (view 0)."""
    import bpy
    from mathutils import Matrix

    from polysense.core import frames

    n = len(gaussians.data.vertices)
    pos = np.empty(3 * n, np.float32)
    gaussians.data.attributes["position"].data.foreach_get("vector", pos)
    pos = pos.reshape(n, 3).astype(np.float64)
    centre, extent = np.median(pos, 0), np.ptp(pos, 0).max()
    eye = centre - np.array([0.0, 0.0, 2.0 * max(extent, 1e-3)])
    world_from_cam = frames.look_at_world_from_cam_cv(eye, centre, up_world=(0.0, -1.0, 0.0))
    cam = bpy.data.objects.new("Figure Camera", bpy.data.cameras.new("Figure Camera"))
    scene.collection.objects.link(cam)
    cam.parent = gaussians.parent
    cam.matrix_basis = Matrix(frames.world_from_cam_cv_to_gl(world_from_cam).tolist())
    return cam


def render_figure(
    recon_dir: str | os.PathLike, out_png: str | os.PathLike = DEFAULT_OUT, size: int = 256, samples: int = 16
) -> Path:
    """Render ``recon_dir`` (gaussians.ply, optional mesh.ply / cameras.json) to ``out_png``."""
    import bpy

    from polysense.addon import gaussian_display, reconstruction_import

    recon_dir = Path(recon_dir)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    outputs = reconstruction_import.available_outputs(recon_dir, ("gaussians", "mesh", "cameras"))
    if "gaussians" not in outputs:
        raise ValueError(f"{recon_dir}: no gaussians.ply to render")
    coll = reconstruction_import.import_reconstruction(
        bpy.context, recon_dir, outputs=outputs, display_mode="ELLIPSOIDS"
    )
    objs = list(coll.objects)
    gaussians = next(o for o in objs if o.name.startswith("Gaussians"))
    mesh = next((o for o in objs if o.name.startswith("Mesh")), None)
    cams = [o for o in objs if o.type == "CAMERA"]
    scene.camera = cams[0] if cams else _fallback_camera(scene, gaussians)
    gaussian_display.set_display(gaussians, points_only=False)
    _setup_scene(scene, size, samples)
    world = bpy.data.worlds.new("Figure World")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.5
    scene.world = world
    panels = []
    with tempfile.TemporaryDirectory(prefix="polysense_fig_") as tmp:
        for label, show in (("gaussians", gaussians), ("mesh", mesh)):
            if show is None:
                continue
            for o in (gaussians, mesh):
                if o is not None:
                    o.hide_render = o is not show
            scene.render.filepath = str(Path(tmp) / f"{label}.png")
            bpy.ops.render.render(write_still=True)
            img = bpy.data.images.load(scene.render.filepath)
            w, h = img.size
            px = np.empty(w * h * 4, np.float32)
            img.pixels.foreach_get(px)
            panels.append(px.reshape(h, w, 4)[::-1, :, :3])  # Blender images are bottom-up
            bpy.data.images.remove(img)
    figure = np.concatenate(panels, axis=1)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    _save_png(figure, out_png)
    return out_png


def _save_png(rgb: np.ndarray, path: Path) -> None:
    """Save [H, W, 3] floats in [0, 1] with Blender's image API (no PIL needed inside Blender)."""
    import bpy

    h, w = rgb.shape[:2]
    img = bpy.data.images.new("polysense_figure", w, h, alpha=True)
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = np.clip(rgb, 0, 1)
    img.pixels.foreach_set(rgba[::-1].ravel())
    img.filepath_raw, img.file_format = str(path), "PNG"
    img.save()
    bpy.data.images.remove(img)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recon_dir", help="a `polysense reconstruct` output folder")
    ap.add_argument("--out", default=str(DEFAULT_OUT))
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--samples", type=int, default=16)
    args = ap.parse_args(argv)
    print(render_figure(args.recon_dir, args.out, args.size, args.samples))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
