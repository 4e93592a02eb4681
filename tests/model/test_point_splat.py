"""Disc splatting of Gaussians into depth images (the mesh's virtual views), against its plain-loop twin."""

import numpy as np

from polysense.model.reconstruction.point_splat import splat_depth, splat_depth_reference


def test_splat_matches_reference_twin(rng):
    pts = np.c_[rng.uniform(-0.5, 0.5, (200, 2)), rng.uniform(1.5, 2.5, 200)]
    sigma = rng.uniform(0.005, 0.05, 200)
    col = rng.uniform(0, 1, (200, 3))
    pts[:3, 2] = -1.0  # behind the camera: ignored
    K = np.array([[30.0, 0, 12], [0, 30.0, 12], [0, 0, 1]])
    d, c = splat_depth(pts, sigma, col, K, 24, 24)
    d_ref, c_ref = splat_depth_reference(pts, sigma, col, K, 24, 24)
    np.testing.assert_array_equal(d, d_ref)
    np.testing.assert_allclose(c, c_ref)
    assert np.isfinite(d).sum() > 50 and (d[np.isfinite(d)] > 0).all()


def test_nearest_disc_wins_and_radius_grows_with_sigma():
    K = np.array([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]])
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0]])
    d, c = splat_depth(pts, np.array([0.01, 0.01]), np.eye(3)[:2], K, 16, 16)
    assert d[8, 8] == 1.0 and np.allclose(c[8, 8], [0, 1, 0])
    small, _ = splat_depth(pts[:1], np.array([0.01]), np.eye(3)[:1], K, 16, 16)
    big, _ = splat_depth(pts[:1], np.array([0.2]), np.eye(3)[:1], K, 16, 16)
    assert np.isfinite(big).sum() > np.isfinite(small).sum() >= 1
