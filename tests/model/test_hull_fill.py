"""Hull fill: Gaussians on the visual hull's surface where no fused Gaussian lies (known poses)."""

from __future__ import annotations

import numpy as np
import pytest

from polysense.core import frames
from polysense.core import visual_hull as vh
from polysense.model.reconstruction import hull_fill as hfill

R = 0.4  # sphere radius
EYES = [2.0 * np.array(v, float) for v in [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]]


@pytest.fixture(scope="module")
def sphere():
    """Exact silhouettes of the sphere |x| = R from the six axis views (the frame of the first camera is not
    needed: any shared frame does): K [V,3,3], world_from_cam [V,4,4], masks [V,S,S]."""
    size = 64
    K = frames.K_from_fov(np.radians(49.1), size, size)
    Ws, Ms = [], []
    for e in EYES:
        w = frames.look_at_world_from_cam_cv(e, np.zeros(3))
        d = frames.transform_directions(w, frames.pixel_rays_cam_cv(K, size, size).reshape(-1, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = w[:3, 3]
        b = d @ o
        Ws.append(w)
        Ms.append((b * b - (o @ o - R * R) > 0).reshape(size, size))
    return np.stack([K] * len(EYES)), np.stack(Ws), np.stack(Ms)


def _cap(n: int = 4000, seed: int = 0) -> np.ndarray:
    """Points of the sphere's +x half (what the first view sees)."""
    p = np.random.default_rng(seed).normal(size=(n, 3))
    p = R * p / np.linalg.norm(p, axis=1, keepdims=True)
    return p[p[:, 0] > 0]


def test_fill_lies_on_the_hull_away_from_the_fused_surface(sphere):
    K, W, masks = sphere
    fused = _cap()
    rgb = np.tile([1.0, 0.0, 0.0], (len(fused), 1))
    cfg = hfill.HullFillConfig(resolution=48, min_gap_voxels=1.5, max_gap_voxels=1e9)
    fill = hfill.hull_fill(fused, rgb, W, K, masks, cfg)
    assert len(fill.means) > 100
    r = np.linalg.norm(fill.means, axis=1)
    # the hull's surface voxels: from the sphere (R) to the bulge of six tangent cones (~0.036 at 2 m); a
    # surface voxel's centre is at most one voxel inside (its empty neighbour is one edge away), give or take
    # a mask pixel's footprint
    tol = fill.voxel + 2 * R / K[0, 0, 0]
    assert r.min() > R - tol and r.max() < R + 0.04 + tol
    # the fill covers the unseen half and stays clear of the fused one
    from scipy.spatial import cKDTree

    d, _ = cKDTree(fused).query(fill.means)
    assert d.min() > cfg.min_gap_voxels * fill.voxel
    assert (fill.means[:, 0] < 0).mean() > 0.9
    radial = fill.means / r[:, None]
    assert np.median((fill.normals * radial).sum(1)) > 0.95 and ((fill.normals * radial).sum(1) > 0.5).all()
    np.testing.assert_array_equal(fill.colors_rgb, np.tile([1.0, 0.0, 0.0], (len(fill.means), 1)))


def test_max_gap_leaves_loose_hull_unfilled(sphere):
    K, W, masks = sphere
    fused = _cap()
    rgb = np.zeros_like(fused)
    near = hfill.hull_fill(fused, rgb, W, K, masks, hfill.HullFillConfig(resolution=48, max_gap_voxels=3))
    every = hfill.hull_fill(fused, rgb, W, K, masks, hfill.HullFillConfig(resolution=48, max_gap_voxels=1e9))
    from scipy.spatial import cKDTree

    d, _ = cKDTree(fused).query(near.means)
    assert 0 < len(near.means) < len(every.means)
    assert d.max() <= 3 * near.voxel + 1e-9


def test_nothing_to_fill_from_one_mask_or_no_points(sphere):
    K, W, masks = sphere
    fused = _cap()
    assert len(hfill.hull_fill(fused, fused, W[:1], K[:1], masks[:1]).means) == 0
    assert len(hfill.hull_fill(np.zeros((0, 3)), np.zeros((0, 3)), W, K, masks).means) == 0


def test_outward_normals_of_a_ball_are_radial():
    origin, voxel, dims = vh.cube_grid(np.zeros(3), 1.0, 32)
    c = vh.voxel_centres(origin, voxel, dims).reshape(*dims, 3)
    occ = np.linalg.norm(c, axis=-1) < 0.35
    idx = np.argwhere(vh.surface_voxels(occ))
    n = hfill.outward_normals(occ, idx)
    radial = c[idx[:, 0], idx[:, 1], idx[:, 2]]
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    assert ((n * radial).sum(1) > 0.9).all()


def test_surfel_rotations_put_the_normal_third():
    n = np.random.default_rng(1).normal(size=(50, 3))
    n = np.concatenate([n, [[1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    rot = hfill.surfel_rotations(n)
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    np.testing.assert_allclose(rot[:, :, 2], n, atol=1e-12)
    fill = hfill.HullFill(np.zeros((len(n), 3)), n, np.zeros((len(n), 3)), 0.02)
    q, s = hfill.fill_quats_scales(fill)
    np.testing.assert_allclose(frames.quat_wxyz_to_matrix(q)[:, :, 2], n, atol=1e-9)
    assert (s[:, 2] < s[:, 0]).all()
