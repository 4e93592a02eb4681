"""Each baseline on a tiny case whose answer is known: an analytic sphere (exact masks and depth by ray casting)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require

from polysense.core import frames
from polysense.core import visual_hull as core_hull
from polysense.model.evaluation import strict_score as SS
from polysense.model.evaluation.baselines import (
    BaselineInput,
    BaselineOutput,
    Baselines,
    ball,
    restricted,
    timed_run,
    visual_hull,
)

R = 0.4  # sphere radius (object units)
AXIS_EYES = [2.0 * np.array(v, float) for v in [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]]


def sphere_views(eyes, size: int = 96, fov_deg: float = 49.1, texture: bool = False):
    """Exact views of the sphere |x| = R: K [V,3,3], world_from_cam [V,4,4] (looking at the origin), depth_z
    [V,S,S] (+inf off the sphere), rgb [V,S,S,3] (grey, or a 3-D sinusoid texture)."""
    K = frames.K_from_fov(np.radians(fov_deg), size, size)
    k_tex = np.random.default_rng(3).normal(size=(24, 3)) * 12
    ph = np.random.default_rng(4).uniform(0, 2 * np.pi, 24)
    Ks, W, D, C = [], [], [], []
    for e in eyes:
        w = frames.look_at_world_from_cam_cv(e, np.zeros(3))
        rays = frames.pixel_rays_cam_cv(K, size, size).reshape(-1, 3)  # z = 1
        d = frames.transform_directions(w, rays)
        n = np.linalg.norm(d, axis=1)
        du = d / n[:, None]
        o = w[:3, 3]
        b = du @ o
        disc = b * b - (o @ o - R * R)
        t = -b - np.sqrt(np.maximum(disc, 0))
        hit = disc > 0
        rgb = np.full((len(du), 3), 0.7)
        if texture:
            p = o + t[:, None] * du
            s = np.sin(p[hit] @ k_tex.T + ph).sum(-1)
            rgb[hit] = np.stack([np.sin(1.3 * s), np.sin(0.7 * s + 1), np.cos(2.1 * s)], -1) * 0.5 + 0.5
        Ks.append(K)
        W.append(w)
        D.append(np.where(hit, t / n, np.inf).reshape(size, size))
        C.append(rgb.reshape(size, size, 3))
    return np.stack(Ks), np.stack(W), np.stack(D), np.stack(C).astype(np.float32)


def sphere_truth(K, W, D, n: int = 16384) -> SS.GroundTruth:
    p = np.random.default_rng(0).normal(size=(n, 3))
    return SS.GroundTruth(R * p / np.linalg.norm(p, axis=1, keepdims=True), W, K, D, object_size=2 * R)


def sphere_input(K, W, D, rgb, **kw) -> BaselineInput:
    return BaselineInput(
        rgb=rgb,
        K_px=K,
        alpha=np.isfinite(D).astype(np.float32),
        masks=np.isfinite(D),
        world_from_cam=W,
        depth_z=D,
        camera_distance=float(np.linalg.norm(W[0, :3, 3])),
        **kw,
    )


def cone_margin(points: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Approximate signed distance [N] of points to the exact visual hull of the sphere (intersection of the
    cones tangent to it from each camera centre): > 0 inside every cone."""
    out = np.full(len(points), np.inf)
    for w in W:
        c = w[:3, 3]
        v = points - c
        dist = np.linalg.norm(v, axis=1)
        ang = np.arccos(np.clip((v @ -c) / (dist * np.linalg.norm(c)), -1, 1))
        out = np.minimum(out, (np.arcsin(R / np.linalg.norm(c)) - ang) * dist)
    return out


@pytest.fixture(scope="module")
def axis_views():
    return sphere_views(AXIS_EYES, size=192)


def test_carve_matches_its_slow_twin(axis_views):
    K, W, D, _ = axis_views
    small = K.copy()
    small[:, :2] /= 8  # 24^2 masks keep the slow twin quick
    masks = np.stack([m[4::8, 4::8] for m in np.isfinite(D)])
    origin, voxel, dims = core_hull.cube_grid(np.zeros(3), 1.0, 12)
    fast = core_hull.carve(masks, small, W, origin, voxel, dims)
    slow = core_hull.carve_reference(masks, small, W, origin, voxel, dims)
    np.testing.assert_array_equal(fast, slow)
    assert 0 < fast.sum() < fast.size


def test_hull_of_sphere_from_six_poses_is_the_exact_visual_hull(axis_views):
    """The voxel hull's surface lies within a voxel (+ a mask pixel's footprint) of the exact visual hull (the
    intersection of the six tangent cones) and contains the sphere to the same tolerance. The visual hull of a
    sphere from six views is not the sphere: it bulges between the views (here up to ~0.036 at 2 m)."""
    K, W, D, _ = axis_views
    cfg = visual_hull.HullConfig(resolution=96)
    pts, info = visual_hull.hull_points(np.isfinite(D), K, W, np.zeros(3), 1.0, cfg)
    pixel = (2.0 - R) / K[0, 0, 0]  # footprint of one mask pixel at the sphere's front
    tol = info["voxel"] * np.sqrt(3) / 2 + pixel
    assert info["voxel"] == pytest.approx(1.0 / (96 - 4))
    assert np.abs(cone_margin(pts, W)).max() <= tol + info["voxel"]  # a surface voxel's centre is within a voxel
    r = np.linalg.norm(pts, axis=1)
    assert r.min() >= R - tol  # the hull contains the sphere
    assert r.max() <= R + 0.04 + tol  # the exact hull's bulge between views, no more


def test_hull_gt_scores_near_one_on_the_sphere(axis_views):
    K, W, D, rgb = axis_views
    out = Baselines().run("hull-gt", sphere_input(K, W, D, rgb))
    assert out.status == "ok" and out.frame == "world"
    rec = SS.evaluate_output(out, sphere_truth(K, W, D), np.random.default_rng(0))
    assert rec["alignment"]["method"] == "identity"
    assert rec["strict"]["fscore@0.05"] > 0.99
    assert rec["strict"]["fscore@0.02"] > 0.8


def test_tsdf_gt_of_exact_depth_lies_on_the_sphere():
    eyes = [
        frames.orbit_eye_world(1.85, np.radians(e), np.radians(a))
        for e, a in [(10, 0), (30, 60), (-5, 130), (35, 200), (0, 260), (20, 320)]
    ]
    K, W, D, rgb = sphere_views(eyes, size=64)
    views = sphere_input(K, W, D, rgb)
    out = Baselines().run("tsdf-gt", views)
    assert out.status == "ok" and out.frame == "world"
    err = np.abs(np.linalg.norm(out.points, axis=1) - R)
    assert np.percentile(err, 99) < 0.012 and np.median(err) < 0.003
    rec = SS.evaluate_output(out, sphere_truth(K, W, D), np.random.default_rng(0))
    assert rec["strict"]["fscore@0.02"] > 0.95


def test_ball_on_a_sphere_is_the_sphere():
    """The ball is r = 0.4 at the camera distance: on a sphere of r = 0.4 at the origin it is exact."""
    K, W, D, rgb = sphere_views(AXIS_EYES[:1], size=32)
    out = Baselines().run("ball", sphere_input(K, W, D, rgb))
    assert out.frame == "reference_camera" and len(out.points) == 16384
    np.testing.assert_allclose(np.linalg.norm(out.points - [0, 0, 2.0], axis=1), R)
    rec = SS.evaluate_output(out, sphere_truth(K, W, D), np.random.default_rng(0))
    assert rec["alignment"]["method"] == "reference_camera"
    assert rec["strict"]["fscore@0.02"] > 0.99  # two independent 16k samples of the same sphere


def test_ball_without_a_camera_distance_uses_the_default():
    K, W, D, rgb = sphere_views(AXIS_EYES[:1], size=16)
    out = ball.run(BaselineInput(rgb=rgb, K_px=K))
    assert out.extra["distance"] == ball.DEFAULT_DISTANCE


def test_methods_see_only_the_oracle_fields_they_declare():
    K, W, D, rgb = sphere_views(AXIS_EYES[:2], size=16)
    v = sphere_input(K, W, D, rgb)
    blind = restricted(v, ())
    assert blind.masks is None and blind.world_from_cam is None and blind.depth_z is None
    assert blind.alpha is not None  # the image's own alpha is an input, not an oracle
    with pytest.raises(ValueError, match="needs masks"):
        visual_hull.run_gt(blind)


def test_a_crash_is_an_error_output_not_an_exception():
    K, W, D, rgb = sphere_views(AXIS_EYES[:1], size=16)

    def boom(_):
        raise RuntimeError("kaput")

    out = timed_run(boom, BaselineInput(rgb=rgb, K_px=K))
    assert out.status == "error" and "kaput" in out.detail and not out.ok
    empty = timed_run(lambda v: BaselineOutput(np.full((3, 3), np.nan), "world"), BaselineInput(rgb=rgb, K_px=K))
    assert empty.status == "empty" and empty.extra["non_finite_points"] == 3


def test_colmap_registers_a_textured_sphere_or_says_why_not():
    """COLMAP on six 160^2 views 15 deg apart of a textured sphere (pycolmap 4.2.1 registers all six): the
    strict similarity (view 0's camera, scale from the baselines) puts its sparse points on the sphere; a run
    that does not register returns a failure status with a reason, never a crash."""
    require("pycolmap")
    eyes = [frames.orbit_eye_world(1.8, np.radians(20), np.radians(15 * i)) for i in range(6)]
    K, W, D, rgb = sphere_views(eyes, size=160, texture=True)
    out = Baselines().run("colmap", sphere_input(K, W, D, rgb))
    assert out.status in ("ok", "partial", "failed"), out.detail
    assert out.frame == "arbitrary"
    if out.status == "failed":
        assert out.detail
        return
    assert out.registered.sum() >= 2 and len(out.points) > 0
    assert f"{int(out.registered.sum())} of 6 registered" in out.detail
    rec = SS.evaluate_output(out, sphere_truth(K, W, D), np.random.default_rng(0))
    if out.registered[0]:
        assert rec["alignment"]["method"] == "cameras"
        al = SS.fit_strict(out, sphere_truth(K, W, D))
        placed = np.linalg.norm(SS.M.apply_similarity(al.gt_from_pred, out.points), axis=1)
        assert np.median(np.abs(placed - R)) < 0.03
    else:
        assert rec["strict"] is None and "not registered" in rec["alignment"]["detail"]


def test_colmap_with_one_view_fails_cleanly():
    require("pycolmap")
    K, W, D, rgb = sphere_views(AXIS_EYES[:1], size=32)
    out = Baselines().run("colmap", sphere_input(K, W, D, rgb))
    assert out.status == "failed" and "at least 2 views" in out.detail
