"""Two ways to get a mesh file's materials into Cycles, timed and rendered side by side -> docs/materials_backends.md
and docs/materials_backends.png.

.venv/bin/python docs/probes/import_backends.py [assets dir, default ../shared/assets] [--res 128]
    [--samples 16] [--repeats 3]

* ``fast``: the generator's path: ``sources.load_file_asset`` (trimesh + ``file_materials``) builds an
  ObjectAsset, ``bpy_scene.add_asset`` writes meshes with ``foreach_set`` and builds each material's nodes.
* ``blender``: Blender's own importer (``import_scene.gltf`` / ``wm.obj_import``) into the same studio, its
  objects moved by the same normalization (the importers apply the same Y-up -> Z-up turn as
  ``frames.world_from_source_axes``), the reference a user of Blender sees.

Seconds per object are the median over ``--repeats`` of building the object into a fresh studio scene (file read
included, render excluded), one thread. The picture renders both at the same camera, light rig, samples and seed
through the same Standard view transform; the table gives the mean absolute difference of the 8-bit sRGB
colour over pixels either mask covers (alpha-weighted), and the IoU of the two masks (alpha >= 0.5).

The assets: the real files of the assets dir and three small glTF equivalents of the Khronos samples
(AlphaBlendModeTest's MASK cut-out, NormalTangentMirrorTest's mirrored-UV normal map, an emissive patch),
written by ``tests/generator/gltf_writer.py``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "generator"))

from gltf_writer import quad, write_gltf  # noqa: E402

from polysense.core import exr_io, frames  # noqa: E402
from polysense.core.cameras import Camera  # noqa: E402
from polysense.generator import bpy_scene, cycles_render, studio_template  # noqa: E402
from polysense.generator.lights import Light, LightRig  # noqa: E402
from polysense.generator.sources import load_file_asset  # noqa: E402

REAL = ("BoxTextured.glb", "Duck.glb", "fuze.obj", "monkey.glb", "rabbit.obj")


def synthetic_cases(folder: Path) -> list[Path]:
    tex = np.full((8, 8, 4), 200, np.uint8)
    tex[:, :4, 3] = 0
    nmap = np.full((4, 4, 3), np.round((0.5 + 0.5 * np.array([0.6, 0.0, 0.8])) * 255), np.uint8)
    patch = np.zeros((8, 8, 3), np.uint8)
    patch[2:6, 2:6] = 255
    mask = {"alphaMode": "MASK", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}, "doubleSided": True}
    normal = {"normalTexture": {"index": 0}, "doubleSided": True, "pbrMetallicRoughness": {"metallicFactor": 0.0}}
    emissive = {
        "emissiveTexture": {"index": 0},
        "emissiveFactor": [1, 1, 1],
        "pbrMetallicRoughness": {"baseColorFactor": [0.3, 0.3, 0.3, 1], "metallicFactor": 0.0},
    }
    return [
        write_gltf(folder / "alpha_mask.glb", quad(), mask, [tex]),
        write_gltf(folder / "normal_mirrored.glb", quad(mirror_u=True), normal, [nmap]),
        write_gltf(folder / "emissive.glb", quad(), emissive, [patch]),
    ]


def build_fast(path: Path) -> list:
    import bpy

    asset = load_file_asset(path)
    created: list = []
    bpy_scene.add_asset(bpy, bpy.context.scene, asset, created)
    return created


def build_blender(path: Path) -> list:
    """Blender's importer; every imported root object moved by the generator's normalization."""
    import bpy
    from mathutils import Matrix

    before = set(bpy.data.objects)
    with bpy_scene.quiet_stdout():
        if path.suffix.lower() in (".glb", ".gltf"):
            bpy.ops.import_scene.gltf(filepath=str(path))
        elif path.suffix.lower() == ".obj":
            bpy.ops.wm.obj_import(filepath=str(path))
        else:
            raise ValueError(f"{path}: no Blender importer in this probe")
    new = [ob for ob in bpy.data.objects if ob not in before]
    bpy.context.view_layer.update()
    corners = []
    for ob in new:
        if ob.type == "MESH":
            m = np.array(ob.matrix_world)
            co = np.array([v.co for v in ob.data.vertices])
            corners.append(co @ m[:3, :3].T + m[:3, 3])
    pts = np.concatenate(corners)
    lo, hi = pts.min(0), pts.max(0)
    scale = 1.0 / float((hi - lo).max())
    norm = Matrix.Diagonal((scale, scale, scale, 1.0))
    norm.translation = tuple(-0.5 * (lo + hi) * scale)
    for ob in new:
        if ob.parent is None:
            ob.matrix_world = norm @ ob.matrix_world
    return []


def fresh_studio() -> None:
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy_scene.load_studio("code")


def seconds_per_object(build, path: Path, repeats: int, tmp: Path) -> tuple[float, float]:
    """Median seconds of (building the object, building it and rendering a first 32 px 1-spp frame).

    The second counts what an importer defers: Blender's importers load images when the render needs them."""
    import bpy

    builds, firsts = [], []
    for _ in range(repeats):
        fresh_studio()
        scene = bpy.context.scene
        studio_template.configure_render(scene, samples=1, threads=1, seed=1, max_bounces=8)
        scene.render.resolution_x = scene.render.resolution_y = 32
        scene.render.filepath = str(tmp / "first.exr")
        t = time.perf_counter()
        build(path)
        t_built = time.perf_counter()
        with bpy_scene.quiet_stdout():
            bpy.ops.render.render(write_still=True)
        builds.append(t_built - t)
        firsts.append(time.perf_counter() - t)
    return statistics.median(builds), statistics.median(firsts)


def render(build, path: Path, res: int, samples: int, tmp: Path) -> np.ndarray:
    """RGBA uint8 [res,res,4] of ``path`` built by ``build`` (camera and rig fixed)."""
    import bpy

    fresh_studio()
    scene = bpy.context.scene
    build(path)
    rig = LightRig(
        (
            Light("area", (2.0, -2.5, 2.0), (1.0, 1.0, 1.0), 250.0, 1.0),
            Light("area", (-2.5, -1.0, 1.0), (1.0, 1.0, 1.0), 80.0, 1.0),
        ),
        (0.25, 0.25, 0.25),
    )
    created: list = []
    bpy_scene.add_lights(bpy, scene, rig, created)
    K = frames.K_from_fov(np.radians(40.0), res, res)
    eye = (1.0, -2.2, 0.8) if path.stem not in ("alpha_mask", "normal_mirrored", "emissive") else (0.0, -2.0, 0.3)
    cam = Camera(K, frames.look_at_world_from_cam_cv(eye, (0.0, 0.0, 0.0)), res, res)
    bpy_scene.set_camera(scene, bpy.data.objects[studio_template.CAMERA_NAME], cam)
    studio_template.configure_render(scene, samples=samples, threads=1, seed=1, max_bounces=8)
    out = tmp / f"{path.stem}.exr"
    scene.render.filepath = str(out)
    with bpy_scene.quiet_stdout():
        bpy.ops.render.render(write_still=True)
    chans = exr_io.read_exr(out)
    rgba = np.stack([next(v for k, v in chans.items() if k.endswith(f"Combined.{c}")) for c in "RGBA"], -1)
    return cycles_render.premultiplied_to_png_rgba(rgba)


def compare(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(mean |sRGB difference| over either mask, alpha-weighted, in 8-bit levels; mask IoU at alpha 0.5)."""
    wa, wb = a[..., 3] / 255.0, b[..., 3] / 255.0
    w = np.maximum(wa, wb)
    diff = np.abs(a[..., :3].astype(float) * wa[..., None] - b[..., :3].astype(float) * wb[..., None]).mean(-1)
    ma, mb = wa >= 0.5, wb >= 0.5
    return float((diff * w).sum() / max(w.sum(), 1e-9)), float((ma & mb).sum() / max((ma | mb).sum(), 1))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("assets", nargs="?", default=str(REPO.parent / "shared" / "assets"))
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import bpy
    from PIL import Image, ImageDraw

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        paths = [Path(args.assets) / n for n in REAL if (Path(args.assets) / n).is_file()] + synthetic_cases(tmp)
        rows, tiles = [], []
        for path in paths:
            t_fast, first_fast = seconds_per_object(build_fast, path, args.repeats, tmp)
            t_blender, first_blender = seconds_per_object(build_blender, path, args.repeats, tmp)
            img_fast = render(build_fast, path, args.res, args.samples, tmp)
            img_blender = render(build_blender, path, args.res, args.samples, tmp)
            mad, iou = compare(img_fast, img_blender)
            rows.append((path.name, t_fast, t_blender, first_fast, first_blender, mad, iou))
            tiles.append((path.name, img_fast, img_blender))
            print(
                f"{path.name:24s} build fast {t_fast:.3f} s blender {t_blender:.3f} s; with a first frame fast "
                f"{first_fast:.3f} s blender {first_blender:.3f} s; diff {mad:.1f}  IoU {iou:.3f}"
            )
    r = args.res
    sheet = Image.new("RGB", (2 * r + 8, len(tiles) * (r + 14) + 14), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    draw.text((4, 1), "fast (foreach_set)", fill=(0, 0, 0))
    draw.text((r + 12, 1), "Blender importer", fill=(0, 0, 0))
    for i, (name, a, b) in enumerate(tiles):
        y = 14 + i * (r + 14)
        for j, img in enumerate((a, b)):
            bg = Image.new("RGBA", (r, r), (128, 128, 128, 255))
            bg.alpha_composite(Image.fromarray(img, "RGBA"))
            sheet.paste(bg.convert("RGB"), (j * (r + 8), y))
        draw.text((4, y + r), name, fill=(0, 0, 0))
    sheet.save(REPO / "docs" / "materials_backends.png")

    def med(k: int) -> float:
        return statistics.median([row[k] for row in rows])

    lines = [
        "# Mesh-file materials: the fast path against Blender's importer",
        "",
        f"Written by `docs/probes/import_backends.py` (Blender {bpy.app.version_string}, median of {args.repeats} "
        f"repeats, one render thread, on a shared 2-core machine). Build = file read + scene objects and materials "
        "in a fresh studio; + first frame = build and a 32 px 1-spp render (Blender's importers load images only "
        f"when a render needs them). Pictures at {args.res} px, {args.samples} spp, same camera, lights and seed: "
        "diff = mean absolute 8-bit sRGB difference over the pixels either render covers, and the IoU of the "
        "two masks (alpha >= 0.5). [materials_backends.png](materials_backends.png): left fast, right Blender's "
        "importer, on grey.",
        "",
        "| asset | fast build (s) | Blender build (s) | fast + first frame (s) | Blender + first frame (s) "
        "| diff (8-bit) | mask IoU |",
        "|---|---:|---:|---:|---:|---:|---:|",
        *(f"| {n} | {a:.3f} | {b:.3f} | {c:.3f} | {d:.3f} | {e:.1f} | {i:.3f} |" for n, a, b, c, d, e, i in rows),
        f"| **median** | {med(1):.3f} | {med(2):.3f} | {med(3):.3f} | {med(4):.3f} | {med(5):.1f} | {med(6):.3f} |",
        "",
    ]
    (REPO / "docs" / "materials_backends.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
