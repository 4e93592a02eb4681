"""Test-time view alignment: registering a view's own-frame points recovers its pose."""

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from polysense.core import frames
from polysense.model.reconstruction import view_alignment as va


def _bunny_like(rng):
    m = trimesh.creation.icosphere(subdivisions=3)
    v = (
        m.vertices
        * (1 + 0.25 * np.sin(3 * m.vertices[:, :1]) + 0.15 * np.cos(5 * m.vertices[:, 1:2]))
        * [0.5, 0.35, 0.3]
    )
    return trimesh.Trimesh(v, m.faces).sample(6000, seed=int(rng.integers(1 << 30)))


def test_kabsch_recovers_rigid_transform(rng):
    src = rng.normal(size=(100, 3))
    T = frames.look_at_world_from_cam_cv([1.0, 2.0, 0.5], [0, 0, 0])
    dst = frames.transform_points(T, src)
    assert np.allclose(va.kabsch(src, dst), T, atol=1e-9)


def test_trimmed_icp_converges_from_nearby_start(rng):
    ref = _bunny_like(rng)
    T_true = np.eye(4)
    T_true[:3, :3] = frames.quat_wxyz_to_matrix([np.cos(0.15), 0, np.sin(0.15), 0])
    T_true[:3, 3] = [0.05, -0.02, 0.03]
    src = frames.transform_points(frames.invert_rigid(T_true), ref[rng.choice(len(ref), 500, replace=False)])
    T, r = va.trimmed_icp(src, cKDTree(ref), ref, np.eye(4), va.AlignConfig(icp_iters=30, trim=0.9))
    assert r < 0.02  # ~ the reference cloud's own sample spacing
    assert np.allclose(T[:3, 3], T_true[:3, 3], atol=0.02)


def test_align_views_beats_a_wrong_network_pose(rng):
    """View 1 sees the object rotated 90 deg about the up axis; the 'network' pose is the identity (wrong)."""
    cloud = _bunny_like(rng)
    H = W = 24
    # view 0: the whole cloud as its reference (own frame = cam0 frame), placed 2 units in front
    cam0_pts = cloud + [0, 0, 2.0]
    T1 = np.eye(4)  # cam0_from_cam1: orbit 90 deg about the object centre (view 0's up axis is -Y)
    R = frames.quat_wxyz_to_matrix([np.cos(-np.pi / 4), 0, np.sin(-np.pi / 4), 0])
    centre = np.array([0, 0, 2.0])
    T1[:3, :3], T1[:3, 3] = R, centre - R @ centre
    own1 = frames.transform_points(frames.invert_rigid(T1), cam0_pts)
    n = H * W
    pts = np.zeros((2, H, W, 3))
    pts[0].reshape(-1, 3)[:] = cam0_pts[:n]
    pts[1].reshape(-1, 3)[:] = own1[n : 2 * n]
    fg = np.ones((2, H, W))
    poses, info = va.align_views(pts, fg, np.repeat(np.eye(4)[None], 2, 0), cam0_pts[2 * n :], rng=rng)
    err_rot = np.degrees(np.arccos(np.clip((np.trace(poses[1][:3, :3].T @ T1[:3, :3]) - 1) / 2, -1, 1)))
    assert err_rot < 10, (err_rot, info)
    assert info[1]["residual"] < info[1]["network_residual"]
