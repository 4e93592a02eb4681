"""Reference view by shape consensus: the distance's invariances, its slow twin, the medoid rule, and the
reconstructor's bookkeeping (output frame = the chosen view, per-view fields in input order)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from polysense.core import frames
from polysense.model.reconstruction import reference_view as rv


def _box(rng, n=200, dims=(1.0, 0.5, 0.25)):
    """Points on the surface of a box (an anisotropic shape: no rotation maps it onto a sphere)."""
    p = rng.uniform(-0.5, 0.5, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis]) * 0.5
    return p * np.asarray(dims)


def _sphere(rng, n=200):
    v = rng.normal(size=(n, 3))
    return 0.4 * v / np.linalg.norm(v, axis=1, keepdims=True)


def _orbit_view(points_world, elevation_deg, azimuth_deg, radius=2.0):
    """The points in the OpenCV frame of an orbit camera (what a single view predicts, up to scale)."""
    eye = frames.orbit_eye_world(radius, math.radians(elevation_deg), math.radians(azimuth_deg))
    return frames.transform_points(
        frames.invert_rigid(frames.look_at_world_from_cam_cv(eye, np.zeros(3))), points_world
    )


def test_upright_from_cam_maps_the_world_up_axis_to_z():
    for el in (-10.0, 0.0, 25.0, 40.0):
        eye = frames.orbit_eye_world(1.7, math.radians(el), 0.0)
        world_from_cam = frames.look_at_world_from_cam_cv(eye, np.zeros(3))
        up_cam = world_from_cam[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        np.testing.assert_allclose(frames.upright_from_cam_cv(math.radians(el)) @ up_cam, [0, 0, 1], atol=1e-12)


def test_distance_ignores_orbit_pose_position_and_scale_but_not_shape():
    rng = np.random.default_rng(0)
    box = _box(rng)
    a = rv.normalized_cloud(_orbit_view(box, 20.0, 10.0), np.ones(len(box)), 256, rng)
    # the same box seen from another orbit camera (elevation off the hypothesis grid), moved and scaled
    b_raw = 3.0 * _orbit_view(box[rng.permutation(len(box))], 28.0, 137.0) + np.array([0.2, -0.1, 1.0])
    b = rv.normalized_cloud(b_raw, np.ones(len(box)), 256, rng)
    other = rv.normalized_cloud(_orbit_view(_sphere(rng), 20.0, 60.0), np.ones(200), 256, rng)
    same, diff = rv.shape_distance(a, b), rv.shape_distance(a, other)
    assert same < 0.01 and diff > 5 * same, (same, diff)


def test_fast_distance_matches_its_reference_twin():
    rng = np.random.default_rng(1)
    for trial in range(4):
        a = rv.normalized_cloud(
            _box(rng, 120 + 10 * trial) + rng.normal(0, 0.02, (120 + 10 * trial, 3)),
            rng.uniform(0.1, 1.0, 120 + 10 * trial),
            256,
            rng,
        )
        b = rv.normalized_cloud(_orbit_view(_box(rng, 90), 5.0, 40.0 * trial), np.ones(90), 256, rng)
        assert rv.shape_distance(a, b) == pytest.approx(rv.shape_distance_reference(a, b), rel=1e-9, abs=1e-12)


def test_normalized_cloud_is_centred_unit_rms_and_subsampled():
    rng = np.random.default_rng(2)
    p = rng.normal(size=(500, 3)) * 4 + 7
    w = rng.uniform(0.5, 1.0, 500)
    q = rv.normalized_cloud(p, w, 500, rng)
    np.testing.assert_allclose((q * w[:, None]).sum(0) / w.sum(), 0, atol=1e-12)
    assert math.sqrt((w * (q**2).sum(1)).sum() / w.sum()) == pytest.approx(1.0)
    assert len(rv.normalized_cloud(p, w, 100, rng)) == 100
    with pytest.raises(ValueError, match="empty cloud"):
        rv.normalized_cloud(p, np.zeros(500), 100, rng)


def test_medoid_rule_and_its_fallbacks():
    rng = np.random.default_rng(3)
    box = _box(rng)
    views = [
        _orbit_view(box + rng.normal(0, s, box.shape), el, az)
        for s, el, az in ((0.06, 10, 0), (0.005, 30, 100), (0.04, 0, 200), (0.0, 20, 300))
    ]
    views.append(_orbit_view(_sphere(rng), 15, 50))  # one view got the shape wrong
    clouds = [rv.normalized_cloud(v, np.ones(len(v)), 256, rng) for v in views]
    D = rv.distance_matrix(clouds)
    assert np.allclose(D, D.T) and np.all(np.diag(D) == 0)
    fg = np.full(5, 100)
    r = rv.choose_reference(D, fg)
    assert r in (1, 3)  # a clean box, never the sphere nor the noisiest box
    # permuting the views permutes the distances (pairs are measured in a content-defined order)
    perm = np.array([4, 2, 0, 3, 1])
    np.testing.assert_allclose(rv.distance_matrix([clouds[i] for i in perm]), D[np.ix_(perm, perm)], rtol=0, atol=0)
    # two views: more foreground pixels wins, ties go to the earlier view
    assert rv.choose_reference(D[:2, :2], np.array([50, 80])) == 1
    assert rv.choose_reference(D[:2, :2], np.array([80, 80])) == 0
    # a view without foreground or without a cloud is never chosen while another can be
    assert rv.choose_reference(D, np.array([100, 100, 100, 0, 100])) != 3
    D_missing = rv.distance_matrix([clouds[0], None, clouds[2]])
    assert np.isinf(D_missing[1]).sum() == 2 and rv.choose_reference(D_missing, np.array([10, 99, 10])) != 1
    assert rv.choose_reference(np.zeros((1, 1)), np.array([0])) == 0


def test_candidates_are_the_views_with_the_most_foreground():
    cfg = rv.ReferenceConfig(max_candidates=3)
    assert list(rv.candidate_views(np.array([5, 9, 1, 9, 7]), cfg)) == [1, 3, 4]
    assert list(rv.candidate_views(np.array([5, 9]), cfg)) == [0, 1]


def test_mirror_distance_is_zero_for_an_equivariant_prediction_and_scale_free():
    rng = np.random.default_rng(4)
    p = _box(rng) + np.array([0.1, 0.0, 2.0])
    mirrored_back = frames.mirror_left_right_cam_cv(p)  # what the mirrored image's reconstruction holds
    w = np.ones(len(p))
    assert rv.mirror_distance(p, w, mirrored_back) == pytest.approx(0.0, abs=1e-12)
    off = rv.mirror_distance(p, w, mirrored_back + np.array([0.1, 0.0, 0.0]))
    assert off > 0.05 and rv.mirror_distance(3 * p, w, 3 * (mirrored_back + [0.1, 0, 0])) == pytest.approx(off)
    assert rv.mirror_distance(p, w, np.zeros((0, 3))) == np.inf


def test_mirror_distance_decides_between_two_views():
    D = np.array([[0.0, 0.3], [0.3, 0.0]])
    assert rv.choose_reference(D, np.array([10, 90]), np.array([0.1, 0.2])) == 0
    assert rv.choose_reference(D, np.array([10, 90]), np.array([0.2, 0.1])) == 1
    assert rv.choose_reference(D, np.array([10, 90]), np.array([0.1, 0.1])) == 1  # tie: more foreground
    assert rv.choose_reference(D, np.array([10, 90]), np.array([0.1, np.inf])) == 0
