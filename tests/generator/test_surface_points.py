"""Surface samples, inside tests (winding number vs ray vote vs trimesh) and signed distances."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import normalized_asset, require

from polysense.generator import surface_points as sp
from polysense.generator.asset import ObjectAsset
from polysense.generator.lights import LightRig
from polysense.generator.sensor_api import SensorContext

trimesh = require("trimesh")


def _ctx(asset: ObjectAsset, out_dir: Path, seed: int = 3) -> SensorContext:
    return SensorContext(
        asset=asset, cameras=(), lights=LightRig((), (0.1, 0.1, 0.1)), out_dir=out_dir, dataset_seed=seed
    )


def _box_sdf(points: np.ndarray, half: np.ndarray) -> np.ndarray:
    q = np.abs(points) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


@pytest.fixture(scope="module")
def two_part_asset() -> ObjectAsset:
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    ball.apply_translation((0.0, 0.0, 0.5))
    return normalized_asset([(box, "glossy_plastic"), (ball, "metal")], uid="box_ball")


def test_surface_samples_on_mesh_normals_and_area_uniform(two_part_asset, rng):
    mesh = two_part_asset.to_trimesh()
    pts, normals, face = sp.sample_surface(mesh.vertices, mesh.faces, 40000, rng)
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts[:4000])
    assert dist.max() < 1e-9
    np.testing.assert_allclose(normals, mesh.face_normals[face], atol=1e-9)
    # each point lies inside its own face (barycentrics in [0, 1])
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[face], pts)
    assert bary.min() > -1e-9 and bary.max() < 1 + 1e-9
    # area-uniform: the share of points per part matches its share of area (binomial 4-sigma band)
    _, _, part = two_part_asset.merged()
    p_ball = mesh.area_faces[part == 1].sum() / mesh.area
    got = (part[face] == 1).mean()
    assert abs(got - p_ball) < 4 * np.sqrt(p_ball * (1 - p_ball) / len(face))
    # ... and within a face: a large face of the box gets a uniform spread (mean at the centroid)
    f0 = face == np.argmax(mesh.area_faces)
    np.testing.assert_allclose(pts[f0].mean(0), mesh.triangles_center[np.argmax(mesh.area_faces)], atol=0.02)


def test_winding_number_and_ray_vote_match_trimesh_on_watertight(two_part_asset, rng):
    require("embreex")
    for mesh in (trimesh.creation.icosphere(subdivisions=3, radius=0.5), trimesh.creation.box(extents=(1, 0.7, 0.5))):
        assert mesh.is_watertight
        q = rng.uniform(-0.6, 0.6, (3000, 3))
        _, dist, _ = trimesh.proximity.closest_point(mesh, q)
        far = dist > 1e-3
        ref = mesh.contains(q)
        wn = sp.winding_number(mesh.vertices, mesh.faces, q)
        assert np.all(np.abs(wn[far] - np.round(wn[far])) < 1e-6)  # integer away from the surface
        np.testing.assert_array_equal(wn[far] > 0.5, ref[far])
        np.testing.assert_array_equal(sp.inside_ray_vote(mesh, q[far]), ref[far])


def test_inside_robust_to_a_hole():
    require("embreex")
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    top = np.flatnonzero(box.face_normals[:, 2] > 0.9)
    open_box = trimesh.Trimesh(box.vertices, np.delete(box.faces, top, axis=0), process=False)
    assert not open_box.is_watertight
    rng = np.random.default_rng(0)
    q_in = rng.uniform(-0.35, 0.2, (500, 3))  # well inside, below the missing top
    q_out = rng.uniform(-0.35, 0.35, (500, 3)) + np.array([0.0, 0.0, 1.2])  # above the hole
    wn = sp.winding_number(open_box.vertices, open_box.faces, np.concatenate([q_in, q_out]))
    assert np.all(wn[:500] > 0.5) and np.all(wn[500:] < 0.5)
    vote = sp.inside_ray_vote(open_box, np.concatenate([q_in, q_out]))
    assert vote[:500].mean() > 0.98 and not vote[500:].any()


@pytest.mark.parametrize("method", ["winding", "ray_vote"])
def test_signed_distance_sphere_and_box(method, rng):
    require("embreex")
    cfg = sp.PointsConfig(inside_test=method)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    q = rng.uniform(-0.7, 0.7, (1500, 3))
    sdf, inside, used = sp.signed_distance(sphere, q, cfg)
    assert used == method
    truth = np.linalg.norm(q, axis=1) - 0.5
    np.testing.assert_allclose(sdf, truth, atol=2e-3)  # icosphere facets sit at most ~1.5e-3 inside the sphere
    clear = np.abs(truth) > 2e-3
    np.testing.assert_array_equal(np.sign(sdf[clear]), np.sign(truth[clear]))
    np.testing.assert_array_equal(inside, sdf < 0)
    half = np.array([0.5, 0.35, 0.25])
    box = trimesh.creation.box(extents=2 * half)
    sdf, _, _ = sp.signed_distance(box, q, cfg)
    np.testing.assert_allclose(sdf, _box_sdf(q, half), atol=1e-9)


def test_auto_picks_by_budget():
    require("embreex")
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)  # 320 faces
    q = np.zeros((10, 3))
    assert sp.inside_mask(mesh, q, sp.PointsConfig(winding_budget=3200))[1] == "winding"
    assert sp.inside_mask(mesh, q, sp.PointsConfig(winding_budget=3199))[1] == "ray_vote"


def test_render_files_and_determinism(two_part_asset, tmp_path):
    require("embreex")
    cfg = sp.PointsConfig(surface_count=2000, near_surface_count=3000, uniform_count=1000)
    out = sp.render(_ctx(two_part_asset, tmp_path / "a"), cfg)
    sp.render(_ctx(two_part_asset, tmp_path / "b"), cfg)
    sp.render(_ctx(two_part_asset, tmp_path / "c", seed=4), cfg)
    assert out.object_files == {
        "surface_points": "points/surface.npz",
        "near_surface_points": "points/near_surface.npz",
    }
    surf = np.load(tmp_path / "a" / out.object_files["surface_points"])
    near = np.load(tmp_path / "a" / out.object_files["near_surface_points"])
    assert surf["points_world"].shape == (2000, 3) and surf["points_world"].dtype == np.float32
    assert surf["normals_world"].shape == (2000, 3) and surf["face_index"].shape == (2000,)
    assert near["points_world"].shape == (4000, 3) and near["sdf"].shape == (4000,)
    np.testing.assert_array_equal(near["occupancy"] == 1, near["sdf"] < 0)
    assert set(np.unique(near["source"])) == {-1, 0, 1, 2}
    # near-surface points are near: |sdf| of the sigma-0.005 group is small, the sign is correct inside the box
    assert np.abs(near["sdf"][near["source"] == 0]).mean() < 0.01
    mesh = two_part_asset.to_trimesh()
    np.testing.assert_array_equal(near["occupancy"].astype(bool), mesh.contains(near["points_world"]))
    for name in ("surface.npz", "near_surface.npz"):
        a, b, c = (np.load(tmp_path / s / "points" / name) for s in ("a", "b", "c"))
        for key in a.files:  # sampled points bit-exact; sdf through trimesh's closest point to 1e-12
            if key == "sdf":
                np.testing.assert_allclose(a[key], b[key], rtol=0, atol=1e-12)
            else:
                np.testing.assert_array_equal(a[key], b[key])
        assert not np.array_equal(a["points_world"], c["points_world"])
    assert out.meta["inside_method"] == "winding" and out.meta["watertight"] is True  # two closed parts


def test_bad_config_raises():
    with pytest.raises(ValueError, match="sigmas"):
        sp.PointsConfig(near_surface_sigmas=(0.0,))
    with pytest.raises(ValueError, match="ray_votes"):
        sp.PointsConfig(ray_votes=4)
    with pytest.raises(ValueError, match="zero surface area"):
        sp.sample_surface(np.zeros((3, 3)), np.array([[0, 1, 2]]), 5, np.random.default_rng(0))


def test_real_open_mesh_winding_and_ray_vote_agree(real_assets_dir):
    require("embreex")
    mesh = trimesh.load(real_assets_dir / "teapot.stl", force="mesh")
    asset = normalized_asset([(mesh, "glossy_plastic")], uid="teapot")
    mesh = asset.to_trimesh()
    rng = np.random.default_rng(5)
    q, _ = sp.near_surface_points(mesh.vertices, mesh.faces, asset.bounds_world(), sp.PointsConfig(), rng)
    q = q[::10]
    _, dist, _ = trimesh.proximity.closest_point(mesh, q)
    clear = dist > 0.01
    wn = sp.winding_number(mesh.vertices, mesh.faces, q[clear]) > 0.5
    vote = sp.inside_ray_vote(mesh, q[clear])
    assert (wn == vote).mean() > 0.97
    assert 0.05 < wn.mean() < 0.95  # both inside and outside points exist


def test_render_surface_only(two_part_asset, tmp_path):
    cfg = sp.PointsConfig(surface_count=500, near_surface_count=0, uniform_count=0)
    out = sp.render(_ctx(two_part_asset, tmp_path), cfg)
    near = np.load(tmp_path / out.object_files["near_surface_points"])
    assert len(near["points_world"]) == 0 and out.meta["inside_method"] == "none"
    assert len(np.load(tmp_path / out.object_files["surface_points"])["points_world"]) == 500
