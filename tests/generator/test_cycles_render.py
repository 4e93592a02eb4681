"""Cycles sensor: depth/normals/masks against the ground-truth mesh, Blender pass conventions, determinism,
RGB encoding, textures, glass, the .blend template vs the studio in code, and datablock cleanup."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import require

from polysense.core import exr_io, frames
from polysense.core.cameras import Camera, CameraConfig, sample_cameras
from polysense.generator.asset import Material, ObjectAsset, Part, normalization_transform
from polysense.generator.lights import LightConfig, LightRig, sample_light_rig
from polysense.generator.sensor_api import SensorContext

ALL = frozenset({"rgb", "depth", "normal", "mask"})


def box_torus_asset(uid: str = "box_torus", torus_material: Material | None = None) -> ObjectAsset:
    """A box and a torus (~1.1k faces) normalized into the unit box (largest side 1, centred)."""
    import trimesh

    box = trimesh.creation.box((0.6, 0.5, 0.4))
    box.apply_translation((-0.2, 0.0, 0.0))
    torus = trimesh.creation.torus(0.25, 0.08, major_sections=32, minor_sections=16)
    torus.apply_translation((0.25, 0.0, 0.1))
    lo = np.minimum(box.bounds[0], torus.bounds[0])
    hi = np.maximum(box.bounds[1], torus.bounds[1])
    norm = normalization_transform(lo, hi)
    box.apply_transform(norm)
    torus.apply_transform(norm)
    torus_material = torus_material or Material("metal", (0.9, 0.9, 0.9), roughness=0.3, metallic=1.0)
    parts = (
        Part(np.asarray(box.vertices), np.asarray(box.faces, np.int64), Material("glossy_plastic", (0.8, 0.2, 0.2))),
        Part(np.asarray(torus.vertices), np.asarray(torus.faces, np.int64), torus_material),
    )
    return ObjectAsset(uid, "procedural", parts)


def make_ctx(asset: ObjectAsset, out_dir: Path, views: int = 2, size: tuple[int, int] = (48, 40), seed: int = 7):
    rng = np.random.default_rng(seed)
    cams = tuple(sample_cameras(CameraConfig(views=views, width=size[0], height=size[1]), rng))
    return SensorContext(asset, cams, sample_light_rig(LightConfig(), rng), out_dir, dataset_seed=seed)


def check_geometry_against_mesh(ctx: SensorContext, view_files: dict, root: Path) -> None:
    """≥99 % of foreground pixels within 0.5 % of the object size; normals median < 2°; mask == finite depth."""
    import trimesh
    from PIL import Image

    mesh = ctx.asset.to_trimesh()
    size = float((mesh.bounds[1] - mesh.bounds[0]).max())
    for i, cam in enumerate(ctx.cameras):
        depth = exr_io.read_depth_exr(root / view_files[i]["depth"])
        normal = exr_io.read_rgb_exr(root / view_files[i]["normal"])
        mask = np.array(Image.open(root / view_files[i]["mask"]))
        fg = np.isfinite(depth)
        assert depth.shape == (cam.height, cam.width) and depth.dtype == np.float32
        assert fg.sum() > 0.05 * fg.size, "object should cover part of the image"
        assert set(np.unique(mask)) <= {0, 255}
        np.testing.assert_array_equal(mask == 255, fg)
        np.testing.assert_array_equal(normal[~fg], 0.0)
        pts = frames.depth_z_to_points_world(np.where(fg, depth, 0.0), cam.K_px, cam.world_from_cam)[fg]
        _, dist, tri = trimesh.proximity.closest_point(mesh, pts)
        assert np.mean(dist <= 0.005 * size) >= 0.99, np.percentile(dist, [50, 99, 100])
        n = normal[fg].astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
        ang = np.degrees(np.arccos(np.clip((n * mesh.face_normals[tri]).sum(1), -1.0, 1.0)))
        assert np.median(ang) < 2.0, np.median(ang)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    require("bpy")
    from polysense.generator import cycles_render

    out = tmp_path_factory.mktemp("cycles")
    ctx = make_ctx(box_torus_asset(), out)
    res = cycles_render.render(ctx, cycles_render.CyclesConfig(samples=8, write_linear_exr=True), ALL)
    return ctx, res, out


@pytest.mark.blender
def test_files_and_meta(rendered):
    ctx, res, out = rendered
    for i in range(len(ctx.cameras)):
        assert res.view_files[i] == {
            "rgb": f"rgb/{i:04d}.png",
            "rgb_linear": f"rgb_linear/{i:04d}.exr",
            "depth": f"depth/{i:04d}.exr",
            "normal": f"normal/{i:04d}.exr",
            "mask": f"mask/{i:04d}.png",
        }
        for rel in res.view_files[i].values():
            assert (out / rel).is_file()
    assert res.meta["samples"] == 8 and res.meta["blender_version"].startswith("5.")
    assert res.meta["template"] == "code" or res.meta["template"].startswith("blend:")
    assert not [p for p in out.iterdir() if p.name.startswith("cycles_")], "temporary EXRs left behind"


@pytest.mark.blender
def test_depth_and_normals_lie_on_mesh(rendered):
    ctx, res, out = rendered
    check_geometry_against_mesh(ctx, res.view_files, out)


@pytest.mark.blender
def test_rgb_is_nontrivial_with_transparent_background(rendered):
    from PIL import Image

    ctx, res, out = rendered
    for i in range(len(ctx.cameras)):
        rgba = np.array(Image.open(out / res.view_files[i]["rgb"]))
        assert rgba.shape == (ctx.cameras[i].height, ctx.cameras[i].width, 4) and rgba.dtype == np.uint8
        fg = np.isfinite(exr_io.read_depth_exr(out / res.view_files[i]["depth"]))
        alpha = rgba[..., 3]
        # Background (far from the silhouette) is fully transparent, the object's interior opaque.
        from scipy.ndimage import binary_dilation, binary_erosion

        assert (alpha[~binary_dilation(fg, iterations=2)] == 0).all()
        assert (alpha[binary_erosion(fg, iterations=2)] == 255).all()
        assert rgba[..., :3][alpha == 255].std() > 5.0
        linear = exr_io.read_rgb_exr(out / res.view_files[i]["rgb_linear"])
        assert linear.shape[-1] == 4 and np.isfinite(linear).all()


@pytest.mark.blender
def test_blender_z_pass_is_planar_depth_and_background_is_inf(tmp_path):
    """A wide camera facing a large plane head-on: planar depth is constant, ray length is not."""
    require("bpy")
    from polysense.generator import cycles_render

    d = 1.7
    plane_v = np.array([[-5.0, -5.0, 0.0], [5.0, -5.0, 0.0], [5.0, 5.0, 0.0], [-5.0, 5.0, 0.0]])
    plane = Part(plane_v, np.array([[0, 1, 2], [0, 2, 3]]), Material("textureless"))
    asset = ObjectAsset("plane", "procedural", (plane,))
    K = frames.K_from_fov(math.radians(90.0), 40, 32)
    cam = Camera(K, frames.look_at_world_from_cam_cv((0.0, 0.0, d), (0.0, 0.0, 0.0)), 40, 32)
    # Second view sees only the plane's edge region: part of it is background.
    cam2 = Camera(K, frames.look_at_world_from_cam_cv((4.0, 0.0, d), (6.0, 0.0, 0.0)), 40, 32)
    ctx = SensorContext(asset, (cam, cam2), LightRig((), (0.5, 0.5, 0.5)), tmp_path, 0)
    res = cycles_render.render(ctx, cycles_render.CyclesConfig(), frozenset({"depth", "normal"}))
    depth = exr_io.read_depth_exr(tmp_path / res.view_files[0]["depth"])
    np.testing.assert_allclose(depth, d, rtol=1e-5)  # ray length would reach d * sqrt(1 + 1 + 0.64) at corners
    normal = exr_io.read_rgb_exr(tmp_path / res.view_files[0]["normal"])
    np.testing.assert_allclose(normal.reshape(-1, 3), np.tile([0.0, 0.0, 1.0], (40 * 32, 1)), atol=1e-5)  # world
    depth2 = exr_io.read_depth_exr(tmp_path / res.view_files[1]["depth"])
    assert np.isposinf(depth2).any() and np.isfinite(depth2).any()
    assert not ((depth2 > 1e6) & np.isfinite(depth2)).any()


@pytest.mark.blender
def test_same_seed_same_uid_is_deterministic(tmp_path):
    require("bpy")
    from PIL import Image

    from polysense.generator import cycles_render

    cfg = cycles_render.CyclesConfig(samples=4)
    outs = []
    for k in range(2):
        ctx = make_ctx(box_torus_asset(), tmp_path / f"run{k}", views=1, size=(32, 32))
        outs.append((ctx.out_dir, cycles_render.render(ctx, cfg, ALL)))
    (a, ra), (b, rb) = outs
    assert ra.meta["seed"] == rb.meta["seed"]
    for key in ("depth", "normal"):
        np.testing.assert_array_equal(
            exr_io.read_exr(a / ra.view_files[0][key])[("Z" if key == "depth" else "R")],
            exr_io.read_exr(b / rb.view_files[0][key])[("Z" if key == "depth" else "R")],
        )
    np.testing.assert_array_equal(
        exr_io.read_rgb_exr(a / ra.view_files[0]["normal"]), exr_io.read_rgb_exr(b / rb.view_files[0]["normal"])
    )
    np.testing.assert_array_equal(
        np.array(Image.open(a / ra.view_files[0]["mask"])), np.array(Image.open(b / rb.view_files[0]["mask"]))
    )
    rgb_a = np.array(Image.open(a / ra.view_files[0]["rgb"])).astype(int)
    rgb_b = np.array(Image.open(b / rb.view_files[0]["rgb"])).astype(int)
    assert np.abs(rgb_a - rgb_b).mean() < 1.0  # identical in practice; Cycles noise at most


@pytest.mark.blender
def test_different_uid_changes_the_noise_seed(tmp_path):
    require("bpy")
    a = make_ctx(box_torus_asset("a"), tmp_path)
    b = make_ctx(box_torus_asset("b"), tmp_path)
    assert int(a.rng("cycles").integers(0, 2**31 - 1)) != int(b.rng("cycles").integers(0, 2**31 - 1))


@pytest.mark.blender
def test_textured_material_shows_its_texture(tmp_path):
    require("bpy")
    from PIL import Image

    from polysense.generator import cycles_render

    quad_v = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    checker = ((np.indices((64, 64)).sum(0) // 8) % 2 * 255).astype(np.uint8)
    tex = np.repeat(checker[..., None], 3, axis=2)
    K = frames.K_from_fov(math.radians(40.0), 32, 32)
    cam = Camera(K, frames.look_at_world_from_cam_cv((0.0, 0.0, 1.2), (0.0, 0.0, 0.0)), 32, 32)
    rig = LightRig((), (1.0, 1.0, 1.0))
    stds = {}
    for name, t in (("textured", tex), ("plain", None)):
        mat = Material("textured_diffuse" if t is not None else "textureless", (1.0, 1.0, 1.0), texture_rgb=t)
        asset = ObjectAsset(name, "procedural", (Part(quad_v, faces, mat, uv=uv),))
        ctx = SensorContext(asset, (cam,), rig, tmp_path / name, 0)
        res = cycles_render.render(ctx, cycles_render.CyclesConfig(samples=8), frozenset({"rgb"}))
        rgba = np.array(Image.open(tmp_path / name / res.view_files[0]["rgb"])).astype(float)
        stds[name] = rgba[..., 0][rgba[..., 3] == 255].std()
    assert stds["textured"] > 40.0 > 10.0 > stds["plain"], stds


@pytest.mark.blender
def test_glass_renders(tmp_path):
    require("bpy")
    from PIL import Image

    from polysense.generator import cycles_render

    glass = Material("glass", (1.0, 1.0, 1.0), roughness=0.0, ior=1.45, transmission=1.0)
    ctx = make_ctx(box_torus_asset("glass", torus_material=glass), tmp_path, views=1, size=(32, 32))
    res = cycles_render.render(ctx, cycles_render.CyclesConfig(samples=4), ALL)
    rgba = np.array(Image.open(tmp_path / res.view_files[0]["rgb"]))
    assert rgba[..., 3].max() > 0
    check_geometry_against_mesh(ctx, res.view_files, tmp_path)  # depth hits the glass surface itself


@pytest.mark.blender
def test_blend_template_matches_studio_in_code_and_nothing_leaks(tmp_path):
    require("bpy")
    from polysense.generator import bpy_scene, cycles_render

    if bpy_scene.find_studio_template() is None:
        pytest.skip("blend_templates/studio.blend not built (run blend_templates/build_templates.py)")
    depths, counts = {}, []
    for template in ("blend", "code", "blend"):
        ctx = make_ctx(box_torus_asset(), tmp_path / template, views=1, size=(32, 32))
        res = cycles_render.render(
            ctx, cycles_render.CyclesConfig(samples=1, template=template), frozenset({"depth", "rgb"})
        )
        assert res.meta["template"].split(":")[0] == template
        depths[template] = exr_io.read_depth_exr(ctx.out_dir / res.view_files[0]["depth"])
        counts.append(bpy_scene.datablock_counts())
    np.testing.assert_array_equal(depths["blend"], depths["code"])
    # After a render the scene holds only the studio: no meshes, materials, images or lights of the object.
    for c in counts:
        assert c["meshes"] == 0 and c["materials"] == 0 and c["images"] <= 1 and c["lights"] == 0, c
        assert c["objects"] == 1 and c["cameras"] == 1, c


def test_srgb_encoding_matches_reference_formula():
    from polysense.core.image_io import linear_to_srgb as srgb_of
    from polysense.generator.cycles_render import premultiplied_to_png_rgba

    def linear_to_srgb(x):
        return srgb_of(x, np.float64)  # the encoder the Cycles sensor uses

    x = np.linspace(-0.1, 1.2, 27)
    ref = np.array(
        [
            0.0 if v <= 0 else 1.0 if v >= 1 else (12.92 * v if v <= 0.0031308 else 1.055 * v ** (1 / 2.4) - 0.055)
            for v in x
        ]
    )
    np.testing.assert_allclose(linear_to_srgb(x), ref, atol=1e-12)
    rgba = np.array([[[0.25, 0.1, 0.0, 0.5], [0.0, 0.0, 0.0, 0.0], [0.2140, 0.2140, 0.2140, 1.0]]])
    png = premultiplied_to_png_rgba(rgba)
    assert png[0, 0, 3] == 128 and png[0, 1].tolist() == [0, 0, 0, 0]
    assert png[0, 0, 0] == round(255 * linear_to_srgb(np.array(0.5))[()])  # un-premultiplied before encoding
    assert abs(int(png[0, 2, 0]) - 128) <= 1  # linear 0.214 is sRGB mid-grey


def test_cycles_depth_background_becomes_inf():
    from polysense.generator.cycles_render import cycles_depth_to_depth_z

    d = cycles_depth_to_depth_z(np.array([[1.5, 1e10], [np.inf, 0.0]], np.float32))
    assert d[0, 0] == np.float32(1.5) and np.isposinf(d[0, 1]) and np.isposinf(d[1, 0]) and np.isposinf(d[1, 1])


def test_cycles_render_rejects_unknown_sensor(tmp_path):
    from polysense.generator import cycles_render

    ctx = make_ctx(box_torus_asset(), tmp_path, views=1)
    with pytest.raises(ValueError, match="lidar"):
        cycles_render.render(ctx, cycles_render.CyclesConfig(), frozenset({"rgb", "lidar"}))


@pytest.mark.blender
def test_vertex_colors_multiply_base_color(tmp_path):
    require("bpy")
    from PIL import Image

    from polysense.generator import cycles_render

    quad_v = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
    colors = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])  # red at y<0, green y>0
    part = Part(
        quad_v, np.array([[0, 1, 2], [0, 2, 3]]), Material("textureless", (1.0, 1.0, 1.0)), vertex_colors_rgb=colors
    )
    K = frames.K_from_fov(math.radians(40.0), 32, 32)
    cam = Camera(K, frames.look_at_world_from_cam_cv((0.0, 0.0, 1.2), (0.0, 0.0, 0.0)), 32, 32)
    ctx = SensorContext(ObjectAsset("vc", "procedural", (part,)), (cam,), LightRig((), (1.0, 1.0, 1.0)), tmp_path, 0)
    res = cycles_render.render(ctx, cycles_render.CyclesConfig(samples=4), frozenset({"rgb"}))
    rgba = np.array(Image.open(tmp_path / res.view_files[0]["rgb"])).astype(int)
    # Looking down -Z with world +Y as image "up": world y > 0 (green) is the top rows of the image.
    top, bottom = rgba[4:10, 10:22], rgba[22:28, 10:22]
    assert (top[..., 1] > top[..., 0] + 50).all() and (bottom[..., 0] > bottom[..., 1] + 50).all()
