"""The strict score: the truth itself scores 1; a translated or rotated copy cannot be aligned away (ICP could)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from polysense.core import frames
from polysense.model.evaluation import metrics as M
from polysense.model.evaluation import strict_score as SS
from polysense.model.evaluation.baselines import BaselineOutput

S = 48  # reference view's pixel grid


def _raycast(mesh, K, world_from_cam, size):
    rays = frames.pixel_rays_cam_cv(K, size, size).reshape(-1, 3)
    d = frames.transform_directions(world_from_cam, rays)
    du = d / np.linalg.norm(d, axis=1, keepdims=True)
    o = np.repeat(world_from_cam[:3, 3][None], len(du), 0)
    loc, ray, _ = mesh.ray.intersects_location(o, du, multiple_hits=False)
    depth = np.full(size * size, np.inf)
    depth[ray] = frames.transform_points(frames.invert_rigid(world_from_cam), loc)[:, 2]
    return depth.reshape(size, size)


@pytest.fixture(scope="module")
def truth():
    """An elongated box (1 x 0.6 x 0.4) seen by two cameras; its GT in the protocol's form."""
    mesh = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
    K = frames.K_from_fov(np.radians(49.1), S, S)
    W = np.stack(
        [
            frames.look_at_world_from_cam_cv(frames.orbit_eye_world(1.8, np.radians(e), np.radians(a)), np.zeros(3))
            for e, a in [(25, 30), (10, 140)]
        ]
    )
    D = np.stack([_raycast(mesh, K, w, S) for w in W])
    pts, _ = M.sample_mesh_points(mesh, 16384, np.random.default_rng(0))
    return SS.GroundTruth(pts, W, np.stack([K, K]), D, object_size=1.0), mesh


def _pixel_points_cam(gt: SS.GroundTruth, view: int = 0) -> np.ndarray:
    """The true point of every pixel of a view, in that camera's frame [S,S,3] (nan off the object)."""
    d = gt.depth_z[view]
    p = frames.depth_z_to_points_cam_cv(np.where(np.isfinite(d), d, 0.0), gt.K_px[view])
    return np.where(np.isfinite(d)[..., None], p, np.nan)


def _in_cam(gt: SS.GroundTruth, pts_world: np.ndarray, view: int = 0) -> np.ndarray:
    return frames.transform_points(frames.invert_rigid(gt.world_from_cam[view]), pts_world)


def test_the_truth_scores_one_in_every_frame(truth):
    gt, _ = truth
    rng = np.random.default_rng(1)
    world = BaselineOutput(gt.points, "world")
    cam = BaselineOutput(_in_cam(gt, gt.points), "reference_camera")
    pix = BaselineOutput(_in_cam(gt, gt.points), "reference_camera", reference_pixel_points=_pixel_points_cam(gt))
    for out, method in ((world, "identity"), (cam, "reference_camera"), (pix, "pixels")):
        rec = SS.evaluate_output(out, gt, rng)
        assert rec["alignment"]["method"] == method
        assert rec["strict"]["fscore@0.05"] == pytest.approx(1.0)
        assert rec["strict"]["fscore@0.02"] == pytest.approx(1.0)
        assert rec["strict"]["chamfer"] == pytest.approx(0.0, abs=1e-6)


def test_pixel_alignment_recovers_scale_and_frame(truth):
    """A prediction at another scale in its own camera frame: Umeyama on the reference pixels fixes it."""
    gt, _ = truth
    out = BaselineOutput(
        2.5 * _in_cam(gt, gt.points), "reference_camera", reference_pixel_points=2.5 * _pixel_points_cam(gt)
    )
    rec = SS.evaluate_output(out, gt, np.random.default_rng(1))
    assert rec["alignment"]["scale"] == pytest.approx(0.4)
    assert rec["strict"]["fscore@0.05"] == pytest.approx(1.0)


def test_pixel_grids_of_different_sizes_are_resampled(truth):
    """A prediction on a coarser grid (24^2 against the ground truth's 48^2) is aligned through nearest-centre GT
    pixels (the model's data rule, as ``polysense eval``): right up to that rule's half-source-pixel offset."""
    gt, mesh = truth
    K24 = frames.scale_K(gt.K_px[0], 0.5, 0.5)
    d24 = _raycast(mesh, K24, gt.world_from_cam[0], S // 2)
    p24 = np.where(
        np.isfinite(d24)[..., None], frames.depth_z_to_points_cam_cv(np.where(np.isfinite(d24), d24, 0.0), K24), np.nan
    )
    sim, n = SS.similarity_from_pixels(p24, gt.depth_z[0], gt.K_px[0], gt.world_from_cam[0])
    assert n > 100
    assert M.similarity_scale(sim) == pytest.approx(1.0, abs=0.03)
    np.testing.assert_allclose(sim, gt.world_from_cam[0], atol=0.1)
    out = BaselineOutput(_in_cam(gt, gt.points), "reference_camera", reference_pixel_points=p24)
    assert SS.evaluate_output(out, gt, np.random.default_rng(1))["strict"]["fscore@0.05"] > 0.99
    with pytest.raises(ValueError, match="square"):
        SS.similarity_from_pixels(p24[:, :20], gt.depth_z[0], gt.K_px[0], gt.world_from_cam[0])


def _case(gt: SS.GroundTruth, moved_world: np.ndarray, frame: str) -> BaselineOutput:
    """The prediction ``moved_world`` stated in ``frame``; with "pixels" the reference view's own pixels are
    right and only the rest of the prediction is moved (a wrong shape or another view's wrong pose)."""
    if frame == "world":
        return BaselineOutput(moved_world, "world")
    if frame == "reference_camera":
        return BaselineOutput(_in_cam(gt, moved_world), "reference_camera")
    return BaselineOutput(_in_cam(gt, moved_world), "reference_camera", reference_pixel_points=_pixel_points_cam(gt))


@pytest.mark.parametrize("frame", ["world", "reference_camera", "pixels"])
def test_a_translated_copy_fails_strict_but_not_icp(truth, frame):
    gt, _ = truth
    rec = SS.evaluate_output(_case(gt, gt.points + [0.12, -0.06, 0.06], frame), gt, np.random.default_rng(1))
    assert rec["strict"]["fscore@0.05"] < 0.3
    assert rec["icp"]["fscore@0.05"] > rec["strict"]["fscore@0.05"] + 0.4  # what ICP alignment forgives


@pytest.mark.parametrize("frame", ["world", "reference_camera", "pixels"])
def test_a_copy_rotated_in_the_reference_frame_fails_strict(truth, frame):
    """10 deg about the reference camera (the reference frame's origin, 1.8 from the object): a pose error."""
    gt, _ = truth
    cam0 = gt.world_from_cam[0]
    T = cam0 @ trimesh.transformations.rotation_matrix(np.radians(10), [0.2, 1.0, 0.1]) @ frames.invert_rigid(cam0)
    rec = SS.evaluate_output(_case(gt, frames.transform_points(T, gt.points), frame), gt, np.random.default_rng(1))
    assert rec["strict"]["fscore@0.05"] < 0.3


def test_camera_alignment_of_an_arbitrary_frame(truth):
    """SfM-style output: an unknown similarity of the world; view 0 registered -> exact; not -> strict fails."""
    gt, _ = truth
    A = trimesh.transformations.rotation_matrix(np.radians(70), [1, 2, 3], [0.1, 0.2, 0.3])
    A[:3, :3] *= 3.0
    A[:3, 3] += [5.0, -2.0, 1.0]  # pred_from_world, a similarity
    pts = frames.transform_points(A, gt.points)
    cams = np.stack([A @ w for w in gt.world_from_cam])
    cams[:, :3, :3] /= 3.0  # a camera pose stays rigid: rotation part orthonormal, centre scaled
    out = BaselineOutput(pts, "arbitrary", cameras_world_from_cam=cams, registered=np.array([True, True]))
    rec = SS.evaluate_output(out, gt, np.random.default_rng(1))
    assert rec["alignment"]["method"] == "cameras"
    assert rec["alignment"]["scale"] == pytest.approx(1 / 3.0)
    assert rec["strict"]["fscore@0.05"] == pytest.approx(1.0)
    out0 = BaselineOutput(pts, "arbitrary", cameras_world_from_cam=cams, registered=np.array([False, True]))
    rec0 = SS.evaluate_output(out0, gt, np.random.default_rng(1))
    assert rec0["strict"] is None and "not registered" in rec0["alignment"]["detail"]
    assert SS.is_failure("ok", rec0["strict"])
    alone = BaselineOutput(pts, "arbitrary", cameras_world_from_cam=cams, registered=np.array([True, False]))
    assert "undetermined" in SS.evaluate_output(alone, gt, np.random.default_rng(1))["alignment"]["detail"]


def test_failure_rule():
    assert SS.is_failure("error", None)
    assert SS.is_failure("ok", {"fscore@0.05": 0.29})
    assert SS.is_failure("ok", {"fscore@0.05": float("nan")})
    assert not SS.is_failure("partial", {"fscore@0.05": 0.31})
    rec = SS.evaluate_output(BaselineOutput.failure("failed", "no model"), None, np.random.default_rng(0))
    assert rec["strict"] is None and rec["icp"] is None
