"""pyrender geometry path: against its ray-cast reference twin, against the mesh, and against Cycles."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import require

from polysense.core import exr_io, frames
from polysense.core.cameras import Camera, CameraConfig, sample_cameras
from polysense.generator.asset import Material, ObjectAsset, Part, normalization_transform
from polysense.generator.lights import LightConfig, sample_light_rig
from polysense.generator.sensor_api import SensorContext

GEOM = frozenset({"depth", "normal", "mask"})


def box_torus_asset(uid: str = "box_torus") -> ObjectAsset:
    """A box and a torus with sub-pixel triangles (~1.1k faces), normalized into the unit box."""
    import trimesh

    box = trimesh.creation.box((0.6, 0.5, 0.4))
    box.apply_translation((-0.2, 0.0, 0.0))
    torus = trimesh.creation.torus(0.25, 0.08, major_sections=32, minor_sections=16)
    torus.apply_translation((0.25, 0.0, 0.1))
    norm = normalization_transform(
        np.minimum(box.bounds[0], torus.bounds[0]), np.maximum(box.bounds[1], torus.bounds[1])
    )
    box.apply_transform(norm)
    torus.apply_transform(norm)
    return ObjectAsset(
        uid,
        "procedural",
        (
            Part(
                np.asarray(box.vertices), np.asarray(box.faces, np.int64), Material("glossy_plastic", (0.8, 0.2, 0.2))
            ),
            Part(np.asarray(torus.vertices), np.asarray(torus.faces, np.int64), Material("metal", metallic=1.0)),
        ),
    )


def make_ctx(asset: ObjectAsset, out_dir: Path, views: int = 3, size: tuple[int, int] = (48, 40), seed: int = 7):
    rng = np.random.default_rng(seed)
    cams = tuple(sample_cameras(CameraConfig(views=views, width=size[0], height=size[1]), rng))
    return SensorContext(asset, cams, sample_light_rig(LightConfig(), rng), out_dir, dataset_seed=seed)


def _require_pyrender():
    import os

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    pr = require("pyrender")
    try:
        pr.OffscreenRenderer(8, 8).delete()
    except Exception as exc:  # no EGL device
        require(f"pyrender_egl_unavailable_{type(exc).__name__}")
    return pr


def test_face_id_encoding_round_trips():
    from polysense.generator.geometry_render import _decode_face_ids, _encode_face_ids

    rgb = np.round(_encode_face_ids(70000) * 255).astype(np.uint8)
    np.testing.assert_array_equal(_decode_face_ids(rgb[None])[0], np.arange(70000))
    assert _decode_face_ids(np.zeros((1, 1, 3), np.uint8))[0, 0] == -1


@pytest.mark.pyrender
def test_pyrender_matches_raycast_reference(tmp_path):
    _require_pyrender()
    from polysense.generator import geometry_render as gr

    ctx = make_ctx(box_torus_asset(), tmp_path, size=(64, 48))
    mesh = ctx.asset.to_trimesh()
    fast = gr.render_views(mesh, ctx.cameras, gr.GeometryRenderConfig())
    for cam, v in zip(ctx.cameras, fast):
        ref = gr.raycast_view(mesh, cam)
        a, b = np.isfinite(v.depth_z), np.isfinite(ref.depth_z)
        iou = (a & b).sum() / (a | b).sum()
        assert iou >= 0.995, iou
        both = a & b
        assert np.abs(v.depth_z[both] - ref.depth_z[both]).max() < 1e-3
        same_normal = np.abs(v.normal_world - ref.normal_world)[both].max(-1) < 1e-4
        assert same_normal.mean() >= 0.99, same_normal.mean()
        # Sub-pixel torus triangles: the single-sample id render must need (almost) no fallback.
        assert v.fallback_pixels <= 0.01 * a.sum(), (v.fallback_pixels, a.sum())


@pytest.mark.pyrender
def test_geometry_files_lie_on_mesh(tmp_path):
    _require_pyrender()
    import trimesh
    from PIL import Image

    from polysense.generator import geometry_render as gr

    ctx = make_ctx(box_torus_asset(), tmp_path)
    res = gr.render(ctx, gr.GeometryRenderConfig(), GEOM)
    mesh = ctx.asset.to_trimesh()
    size = float((mesh.bounds[1] - mesh.bounds[0]).max())
    for i, cam in enumerate(ctx.cameras):
        assert res.view_files[i] == {
            "depth": f"depth/{i:04d}.exr",
            "normal": f"normal/{i:04d}.exr",
            "mask": f"mask/{i:04d}.png",
        }
        depth = exr_io.read_depth_exr(tmp_path / res.view_files[i]["depth"])
        normal = exr_io.read_rgb_exr(tmp_path / res.view_files[i]["normal"])
        mask = np.array(Image.open(tmp_path / res.view_files[i]["mask"]))
        fg = np.isfinite(depth)
        assert fg.sum() > 0.05 * fg.size
        np.testing.assert_array_equal(mask == 255, fg)
        np.testing.assert_array_equal(normal[~fg], 0.0)
        pts = frames.depth_z_to_points_world(np.where(fg, depth, 0.0), cam.K_px, cam.world_from_cam)[fg]
        _, dist, tri = trimesh.proximity.closest_point(mesh, pts)
        assert np.mean(dist <= 0.005 * size) >= 0.99
        ang = np.degrees(np.arccos(np.clip((normal[fg] * mesh.face_normals[tri]).sum(1), -1, 1)))
        assert np.median(ang) < 2.0


@pytest.mark.pyrender
def test_off_centre_principal_point_matches_raycast(tmp_path):
    """cx, cy away from the centre and a non-square image: checks the pixel-centre convention."""
    _require_pyrender()
    from polysense.generator import geometry_render as gr

    mesh = box_torus_asset().to_trimesh()
    K = frames.K_from_fov(math.radians(50.0), 40, 30)
    K[0, 2] += 3.25
    K[1, 2] -= 2.5
    cam = Camera(K, frames.look_at_world_from_cam_cv((1.4, -0.9, 0.8), (0.0, 0.0, 0.0)), 40, 30)
    v = gr.render_views(mesh, (cam,), gr.GeometryRenderConfig())[0]
    ref = gr.raycast_view(mesh, cam)
    a, b = np.isfinite(v.depth_z), np.isfinite(ref.depth_z)
    assert (a & b).sum() / (a | b).sum() >= 0.995
    assert np.abs(v.depth_z[a & b] - ref.depth_z[a & b]).max() < 1e-3


@pytest.mark.pyrender
@pytest.mark.blender
def test_pyrender_agrees_with_cycles(tmp_path):
    _require_pyrender()
    require("bpy")
    from polysense.generator import cycles_render
    from polysense.generator import geometry_render as gr

    ctx = make_ctx(box_torus_asset(), tmp_path / "cycles", views=2)
    rc = cycles_render.render(ctx, cycles_render.CyclesConfig(samples=1), GEOM)
    ctx_g = SensorContext(ctx.asset, ctx.cameras, ctx.lights, tmp_path / "pyrender", ctx.dataset_seed)
    rg = gr.render(ctx_g, gr.GeometryRenderConfig(), GEOM)
    for i in range(len(ctx.cameras)):
        dc = exr_io.read_depth_exr(ctx.out_dir / rc.view_files[i]["depth"])
        dg = exr_io.read_depth_exr(ctx_g.out_dir / rg.view_files[i]["depth"])
        a, b = np.isfinite(dc), np.isfinite(dg)
        assert (a & b).sum() / (a | b).sum() >= 0.98
        both = a & b
        assert np.median(np.abs(dc[both] - dg[both])) < 1e-4 and np.percentile(np.abs(dc[both] - dg[both]), 99) < 5e-3
        nc = exr_io.read_rgb_exr(ctx.out_dir / rc.view_files[i]["normal"])[both]
        ng = exr_io.read_rgb_exr(ctx_g.out_dir / rg.view_files[i]["normal"])[both]
        ang = np.degrees(np.arccos(np.clip((nc * ng).sum(-1), -1, 1)))
        assert np.median(ang) < 0.5


@pytest.mark.pyrender
def test_geometry_render_is_deterministic(tmp_path):
    _require_pyrender()
    from polysense.generator import geometry_render as gr

    mesh = box_torus_asset().to_trimesh()
    cams = tuple(sample_cameras(CameraConfig(views=1, width=32, height=32), np.random.default_rng(3)))
    a = gr.render_views(mesh, cams, gr.GeometryRenderConfig())[0]
    b = gr.render_views(mesh, cams, gr.GeometryRenderConfig())[0]
    np.testing.assert_array_equal(a.depth_z, b.depth_z)
    np.testing.assert_array_equal(a.normal_world, b.normal_world)


def test_geometry_render_rejects_rgb(tmp_path):
    from polysense.generator import geometry_render as gr

    with pytest.raises(ValueError, match="rgb"):
        gr.render(make_ctx(box_torus_asset(), tmp_path), gr.GeometryRenderConfig(), frozenset({"rgb"}))
