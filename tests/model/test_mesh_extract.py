"""TSDF fusion / Gaussian meshing from exact ray-cast depth, watertight option, incremental TSDF, writers."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require

from polysense.bench import synthetic_scene as B
from polysense.core import frames
from polysense.model.evaluation import metrics as M
from polysense.model.reconstruction.merge import merge_gaussians
from polysense.model.reconstruction.mesh_extract import (
    MeshConfig,
    TSDFVolume,
    extract_mesh,
    foreground_points_cam0,
    largest_component,
    largest_component_reference,
    write_mesh,
)

RES = 64


@pytest.fixture(scope="module")
def scene():
    require("skimage")
    mesh = B.bumpy_sphere_mesh()
    K, wfc = B.orbit_cameras(8, RES)
    views = B.raycast_views(mesh, K, wfc, RES)
    gt, _ = M.sample_mesh_points(mesh, 16384, np.random.default_rng(5))
    return mesh, views, frames.transform_points(frames.invert_rigid(wfc[0]), gt)


def _scores(mesh, gt):
    pts, _ = M.sample_mesh_points(mesh, 16384, np.random.default_rng(0))
    return M.chamfer_fscore(pts, gt)


@pytest.mark.slow
def test_tsdf_mesh_from_exact_depth_scores_high(scene):
    _, v, gt = scene
    m = extract_mesh(v.depth_z, v.K_px, v.cam0_from_cam, v.foreground, v.colors_rgb, MeshConfig(resolution=64))
    s = _scores(m, gt)
    assert s["fscore@0.02"] > 0.75 and s["fscore@0.05"] > 0.95, s
    # vertex colours come from the views' colours (a smooth gradient in [0.4, 0.6])
    rgb = m.visual.vertex_colors[:, :3] / 255.0
    assert 0.3 < rgb.mean() < 0.7 and rgb.std() > 0.005


def test_watertight_option(scene):
    _, v, gt = scene
    m = extract_mesh(
        v.depth_z, v.K_px, v.cam0_from_cam, v.foreground, v.colors_rgb, MeshConfig(resolution=48, watertight=True)
    )
    assert m.is_watertight
    assert m.volume > 0  # outward winding
    assert _scores(m, gt)["fscore@0.05"] > 0.95


def test_incremental_tsdf_equals_batch(scene):
    _, v, _ = scene
    cfg = MeshConfig(resolution=40)
    batch = TSDFVolume.from_points(np.array([[-0.6, -0.6, 1.3], [0.6, 0.6, 2.6]]), cfg)
    inc = TSDFVolume(batch.origin, batch.voxel, batch.dims, cfg)
    for i in range(4):
        batch.integrate(v.depth_z[i], v.K_px[i], v.cam0_from_cam[i], v.foreground[i], v.colors_rgb[i])
    for i in range(2):
        inc.integrate(v.depth_z[i], v.K_px[i], v.cam0_from_cam[i], v.foreground[i], v.colors_rgb[i])
    m2 = inc.extract()
    for i in range(2, 4):
        inc.integrate(v.depth_z[i], v.K_px[i], v.cam0_from_cam[i], v.foreground[i], v.colors_rgb[i])
    np.testing.assert_allclose(inc.tsdf, batch.tsdf, atol=1e-6)
    np.testing.assert_array_equal(inc.carved, batch.carved)
    m4 = inc.extract()
    assert inc.num_views == 4 and len(m4.faces) != len(m2.faces)


def test_single_view_tsdf_is_in_view0_frame(scene):
    _, v, _ = scene
    m = extract_mesh(v.depth_z[:1], v.K_px[:1], v.cam0_from_cam[:1], v.foreground[:1], None, MeshConfig(resolution=40))
    pts = B.pixel_gaussians_from_views(v, [0]).means.numpy()
    d, _ = M.nearest_distances(pts, m.vertices)
    assert np.median(d) < 0.02


def test_write_mesh_frames(scene, tmp_path):
    import trimesh

    _, v, _ = scene
    m = extract_mesh(v.depth_z, v.K_px, v.cam0_from_cam, v.foreground, v.colors_rgb, MeshConfig(resolution=32))
    paths = write_mesh(m, tmp_path)
    ply = trimesh.load(paths["ply"], process=False)
    np.testing.assert_allclose(ply.vertices, m.vertices, atol=1e-5)
    assert ply.visual.vertex_colors.shape[0] == len(m.vertices)
    glb = trimesh.load(paths["glb"], force="mesh", process=False)
    # GLB holds the first camera's OpenGL frame: CV_FROM_GL maps it back onto the PLY
    back = frames.transform_points(frames.CV_FROM_GL, glb.vertices)
    d, _ = M.nearest_distances(back, m.vertices)
    assert d.max() < 1e-4
    assert glb.visual.kind == "vertex"


def test_bad_input_errors():
    with pytest.raises(ValueError, match="mesh_extract.py"):
        extract_mesh(np.ones((2, 8, 8)), np.eye(3)[None], np.eye(4)[None].repeat(2, 0), np.ones((2, 8, 8)), None)
    with pytest.raises(ValueError, match="mesh_extract.py"):
        extract_mesh(np.full((1, 8, 8), np.inf), np.eye(3)[None], np.eye(4)[None], np.ones((1, 8, 8)), None)


def test_completion_gaussians_give_the_unseen_side_a_surface(scene):
    """One real view sees the front; Gaussians on the whole surface (as the merged prediction with its query
    Gaussians is) rendered from the virtual views add the back: recall rises, the mesh stays on the surface."""
    mesh, v, gt = scene
    one = [v.depth_z[:1], v.K_px[:1], v.cam0_from_cam[:1], v.foreground[:1], v.colors_rgb[:1]]
    front = _scores(extract_mesh(*one, MeshConfig(resolution=48)), gt)
    g = merge_gaussians(B.pixel_gaussians_from_views(v))  # the whole surface, first-view frame
    both = _scores(extract_mesh(*one, MeshConfig(resolution=48), completion=g), gt)
    assert both["recall@0.05"] > front["recall@0.05"] + 0.25, (front, both)
    assert both["precision@0.05"] > 0.9 and both["fscore@0.05"] > front["fscore@0.05"] + 0.15
    none = _scores(extract_mesh(*one, MeshConfig(resolution=48, completion_azimuths=0), completion=g), gt)
    assert none["recall@0.05"] == pytest.approx(front["recall@0.05"], abs=0.02)  # 0 disables the virtual views


def test_largest_component_equals_its_split_twin(scene):
    """The fast largest part (only it built) equals trimesh's split-everything twin on a TSDF mesh of noisy depth
    (many fragments) and on parts whose largest has a one-triangle hole (filled by both)."""
    import trimesh

    _, v, _ = scene
    rng = np.random.default_rng(3)
    noisy = v.depth_z * (1 + 0.04 * rng.standard_normal(v.depth_z.shape))
    pts = foreground_points_cam0(v.depth_z, v.K_px, v.cam0_from_cam, v.foreground)
    vol = TSDFVolume.from_points(pts, MeshConfig(resolution=48, keep_largest_component=False))
    for i in range(4):
        vol.integrate(noisy[i], v.K_px[i], v.cam0_from_cam[i], v.foreground[i], v.colors_rgb[i])
    fragments = vol.extract()
    holed = trimesh.creation.icosphere(3)
    holed.update_faces(np.arange(len(holed.faces)) != 7)
    parts = trimesh.util.concatenate([holed, trimesh.creation.box().apply_translation([3, 0, 0])])
    for mesh in (fragments, parts):
        assert len(mesh.split(only_watertight=False)) > 1
        fast, slow = largest_component(mesh), largest_component_reference(mesh)
        assert len(fast.faces) == len(slow.faces) and len(fast.faces) < len(mesh.faces)
        np.testing.assert_allclose(np.sort(fast.vertices, 0), np.sort(slow.vertices, 0))
        np.testing.assert_array_equal(fast.visual.vertex_colors, slow.visual.vertex_colors)
    assert largest_component(parts).is_watertight  # the hole was filled
    one = trimesh.creation.box()
    assert largest_component(one) is one
