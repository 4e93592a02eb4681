"""Metric functions on known cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from polysense.bench import synthetic_scene as B
from polysense.model.evaluation import metrics as M
from polysense.model.gaussians import GaussianSet


def _similarity(rng, scale=1.7):
    sim = np.eye(4)
    sim[:3, :3] = scale * Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    sim[:3, 3] = rng.normal(size=3)
    return sim


def test_identical_clouds(rng):
    p = rng.uniform(-0.5, 0.5, (2000, 3))
    s = M.chamfer_fscore(p, p)
    assert s["chamfer"] == 0.0
    assert all(s[f"fscore@{t:g}"] == 1.0 for t in M.DEFAULT_TAUS)


def test_fscore_known_offset(rng):
    p = rng.uniform(-0.5, 0.5, (500, 3))
    q = p + np.array([0.015, 0.0, 0.0])  # every point 0.015 away from its twin
    s = M.chamfer_fscore(q, p)
    assert s["fscore@0.02"] == 1.0 and s["fscore@0.05"] == 1.0
    assert s["chamfer"] <= 0.015 + 1e-9


def test_nearest_matches_reference(rng):
    a, b = rng.normal(size=(200, 3)), rng.normal(size=(300, 3))
    np.testing.assert_allclose(M.nearest_distances(a, b)[0], M.nearest_distances_reference(a, b), atol=1e-12)


def test_umeyama_recovers_similarity(rng):
    src = rng.normal(size=(100, 3))
    sim = _similarity(rng)
    est = M.umeyama(src, M.apply_similarity(sim, src))
    np.testing.assert_allclose(est, sim, atol=1e-9)
    assert M.similarity_scale(est) == pytest.approx(1.7)


def test_align_prediction_with_icp_on_noisy_correspondences(rng):
    mesh = B.bumpy_sphere_mesh(subdivisions=4)
    gt, _ = M.sample_mesh_points(mesh, 4000, rng)
    sim = _similarity(rng, 0.6)
    pred = M.apply_similarity(np.linalg.inv(sim), gt)  # prediction frame
    noisy_pred_corr = pred[:300] + 0.01 * rng.normal(size=(300, 3))
    est = M.align_prediction(noisy_pred_corr, gt[:300], pred, gt, icp_iters=5)
    aligned = M.apply_similarity(est, pred)
    assert np.abs(aligned - gt).max() < 0.02


@pytest.mark.slow
def test_align_without_correspondences(rng):
    import trimesh

    arm = trimesh.creation.box(extents=(0.3, 0.6, 0.3))
    arm.apply_translation([0.35, 0.45, 0.0])
    mesh = trimesh.util.concatenate([trimesh.creation.box(extents=(1.0, 0.3, 0.4)), arm])  # an asymmetric L
    gt, _ = M.sample_mesh_points(mesh, 3000, rng)
    sim = np.eye(4)
    sim[:3, :3] = 2.0 * Rotation.from_euler("z", 12, degrees=True).as_matrix()
    sim[:3, 3] = [0.3, -1.0, 2.0]
    pred = M.apply_similarity(sim, gt)
    est = M.align_without_correspondences(pred, gt, icp_iters=15)
    assert M.chamfer_distance(M.apply_similarity(est, pred), gt) < 0.01


def test_normals():
    n = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 1.0, 0]])
    m = np.array([[0, 0, 1.0], [0, 0, -1.0], [0, 1.0, 1.0]])
    np.testing.assert_allclose(M.normal_angle_errors_deg(n, m), [0, 180, 45], atol=1e-9)
    np.testing.assert_allclose(M.normal_angle_errors_deg(n, m, oriented=False), [0, 0, 45], atol=1e-9)
    s = M.normal_stats(np.array([5.0, 15.0, 25.0, 40.0]))
    assert s["normal_mean_deg"] == 21.25 and s["normal_median_deg"] == 20.0
    assert s["normal_pct_11.25"] == 25 and s["normal_pct_22.5"] == 50 and s["normal_pct_30"] == 75


def test_depth_metrics(rng):
    gt = rng.uniform(1, 3, (16, 16))
    d = M.depth_metrics(0.5 * gt, gt)  # scale-only error is aligned away
    assert d["abs_rel"] == pytest.approx(0.0, abs=1e-12) and d["delta_1.25"] == 1.0
    d = M.depth_metrics(gt * 1.3, gt, align="none")
    assert d["abs_rel"] == pytest.approx(0.3) and d["delta_1.25"] == 0.0 and d["delta_1.25^2"] == 1.0
    gt[0, 0] = np.inf
    assert np.isfinite(M.depth_metrics(gt, gt)["rmse"])


def test_camera_errors():
    _, wfc = B.orbit_cameras(4, 32)
    cam0_from_cam = np.linalg.inv(wfc[0])[None] @ wfc
    same = M.camera_errors(cam0_from_cam, cam0_from_cam)
    assert same["rotation_error_deg_mean"] < 1e-5 and same["translation_error_mean"] < 1e-9 and same["auc@30"] == 1.0
    pred = cam0_from_cam.copy()
    pred[:, :3, 3] *= 0.5  # scale ambiguity only
    assert M.camera_errors(pred, cam0_from_cam)["translation_error_mean"] < 1e-9
    pred[2, :3, :3] = Rotation.from_euler("x", 10, degrees=True).as_matrix() @ pred[2, :3, :3]
    e = M.camera_errors(pred, cam0_from_cam, scale=2.0)
    assert e["rotation_error_deg"][1] == pytest.approx(10.0, abs=1e-6)
    assert e["rotation_error_deg"][0] < 1e-5


def test_gaussian_sampling_protocol():
    rng = np.random.default_rng(0)
    g = GaussianSet(
        means=torch.tensor([[0.0, 0, 0], [5.0, 0, 0]]),
        quats_wxyz=torch.tensor([[1.0, 0, 0, 0], [1.0, 0, 0, 0]]),
        scales=torch.tensor([[0.1, 0.1, 0.001], [0.1, 0.1, 0.001]]),
        opacities=torch.tensor([0.9, 0.3]),
        colors_rgb=torch.zeros(2, 3),
        confidence=torch.ones(2),
        view_index=torch.zeros(2, dtype=torch.long),
        footprint=torch.ones(2),
    )
    pts, nrm = M.sample_gaussian_points(g, 20000, rng)
    assert (pts[:, 0] < 2.5).mean() == pytest.approx(0.75, abs=0.02)  # opacity-weighted
    first = pts[pts[:, 0] < 2.5]
    assert np.abs(first[:, :2]).max() <= np.sqrt(3) * 0.1 + 1e-9 and np.abs(first[:, 2]).max() <= 0.002
    np.testing.assert_allclose(np.abs(nrm[:, 2]), 1.0)
    means, _ = M.sample_gaussian_points(g, 100, rng, mode="means")
    assert set(np.unique(means[:, 0])) <= {0.0, 5.0}
    with pytest.raises(ValueError, match="metrics.py"):
        M.sample_gaussian_points(g, 10, rng, mode="bogus")
