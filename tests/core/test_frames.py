"""Round trips and known values for every convention in polysense.core.frames."""

import math

import numpy as np
import pytest

from polysense.core import frames


def random_rigid(rng):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T


def test_gl_cv_round_trip(rng):
    T = random_rigid(rng)
    assert np.allclose(frames.world_from_cam_gl_to_cv(frames.world_from_cam_cv_to_gl(T)), T)
    assert np.allclose(frames.world_from_cam_mitsuba_to_cv(frames.world_from_cam_cv_to_mitsuba(T)), T)


def test_gl_camera_looks_down_minus_z():
    cv = frames.look_at_world_from_cam_cv([0, -3, 0], [0, 0, 0])
    gl = frames.world_from_cam_cv_to_gl(cv)
    assert np.allclose(cv[:3, 2], [0, 1, 0])  # OpenCV +Z forward points at the target
    assert np.allclose(-gl[:3, 2], [0, 1, 0])  # OpenGL looks down -Z
    assert np.allclose(gl[:3, 1], [0, 0, 1])  # OpenGL +Y is world up
    assert np.allclose(cv[:3, 1], [0, 0, -1])  # OpenCV +Y (image down) is world down


def test_look_at_projects_target_to_principal_point():
    K = frames.K_from_fov(math.radians(50), 64, 48)
    T = frames.look_at_world_from_cam_cv([1.0, 2.0, 0.5], [0, 0, 0])
    p = frames.transform_points(frames.invert_rigid(T), np.zeros((1, 3)))
    assert np.allclose(frames.project_points_cv(p, K), [[32.0, 24.0]])


def test_world_up_appears_up_in_image():
    K = frames.K_from_fov(math.radians(50), 64, 64)
    T = frames.look_at_world_from_cam_cv([2.0, 0, 0], [0, 0, 0])
    uv = frames.project_points_cv(frames.transform_points(frames.invert_rigid(T), [[0, 0, 0.3]]), K)
    assert uv[0, 1] < 32  # a point above the target lands in the upper half (smaller row)


def test_invert_rigid(rng):
    T = random_rigid(rng)
    assert np.allclose(frames.invert_rigid(T) @ T, np.eye(4))


def test_invert_rigid_keeps_torch_tensors(rng):
    torch = pytest.importorskip("torch")
    T = torch.tensor(np.stack([random_rigid(rng), random_rigid(rng)]), requires_grad=True)
    inv = frames.invert_rigid(T)
    assert isinstance(inv, torch.Tensor) and inv.dtype == T.dtype
    np.testing.assert_allclose(inv.detach().numpy(), frames.invert_rigid(T.detach().numpy()), atol=1e-12)
    inv[..., :3, 3].sum().backward()
    assert T.grad is not None and torch.isfinite(T.grad).all()


def test_depth_backprojection_round_trip(rng):
    K = frames.K_from_fov(0.9, 20, 10)
    depth = rng.uniform(1, 3, size=(10, 20))
    pts = frames.depth_z_to_points_cam_cv(depth, K)
    assert np.allclose(pts[..., 2], depth)
    uv = frames.project_points_cv(pts.reshape(-1, 3), K).reshape(10, 20, 2)
    jj, ii = np.mgrid[0:10, 0:20]
    assert np.allclose(uv[..., 0], ii + 0.5) and np.allclose(uv[..., 1], jj + 0.5)  # pixel centres at +0.5


def test_ray_length_to_depth_z():
    K = frames.K_from_fov(1.0, 8, 8)
    rays = frames.pixel_rays_cam_cv(K, 8, 8)
    z = np.full((8, 8), 2.0)
    ray_len = z * np.linalg.norm(rays, axis=-1)
    assert np.allclose(frames.ray_length_to_depth_z(ray_len, K), z)


def test_K_scale_and_crop_keep_rays():
    K = frames.K_from_fov(1.0, 64, 64)
    K2 = frames.scale_K(K, 0.5, 0.5)
    # Pixel (i, j) of the half-size image covers pixels (2i, 2j)..(2i+1, 2j+1): same ray through its centre.
    r_small = frames.pixel_rays_cam_cv(K2, 32, 32)[3, 5]
    r_big = 0.5 * (frames.pixel_rays_cam_cv(K, 64, 64)[6, 10] + frames.pixel_rays_cam_cv(K, 64, 64)[7, 11])
    assert np.allclose(r_small, r_big)
    K3 = frames.crop_K(K, 10, 4)
    assert np.allclose(frames.pixel_rays_cam_cv(K3, 20, 20)[0, 0], frames.pixel_rays_cam_cv(K, 64, 64)[4, 10])


@pytest.mark.parametrize("w,h,cx,cy", [(64, 64, 32, 32), (80, 60, 37.5, 31.0), (60, 80, 29.0, 44.5)])
def test_blender_lens_round_trip(w, h, cx, cy):
    K = np.array([[70.0, 0, cx], [0, 70.0, cy], [0, 0, 1]])
    p = frames.blender_lens_from_K(K, w, h)
    K2 = frames.K_from_blender_lens(p["lens_mm"], p["sensor_width_mm"], p["shift_x"], p["shift_y"], w, h)
    assert np.allclose(K, K2)


def test_quaternion_round_trip(rng):
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    R = frames.quat_wxyz_to_matrix(q)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(frames.matrix_to_quat_wxyz(R), q)
    assert np.allclose(frames.quat_wxyz_to_matrix([1, 0, 0, 0]), np.eye(3))


def test_gltf_axes():
    # glTF +Y (up) is world +Z; glTF +Z (front) is world -Y.
    assert np.allclose(frames.WORLD_FROM_GLTF[:3, :3] @ [0, 1, 0], [0, 0, 1])
    assert np.allclose(frames.WORLD_FROM_GLTF[:3, :3] @ [0, 0, 1], [0, -1, 0])
    assert np.allclose(frames.GLTF_FROM_WORLD @ frames.WORLD_FROM_GLTF, np.eye(4))


def test_bad_inputs():
    with pytest.raises(ValueError):
        frames.K_from_fov(0.0, 10, 10)
    with pytest.raises(ValueError):
        frames.look_at_world_from_cam_cv([0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError):
        frames.world_from_source_axes("X")


def test_mirror_left_right_matches_a_flipped_image():
    """A point mirrored with the helper projects where the left-right flipped image puts it (centred K)."""
    K = frames.K_from_fov(np.radians(50.0), 64, 48)
    p = np.array([[0.3, -0.2, 2.0], [-0.1, 0.4, 1.5]])
    uv, uv_m = frames.project_points_cv(p, K), frames.project_points_cv(frames.mirror_left_right_cam_cv(p), K)
    np.testing.assert_allclose(uv_m[:, 0], 64 - uv[:, 0])
    np.testing.assert_allclose(uv_m[:, 1], uv[:, 1])


def test_ref_from_cam_is_the_relative_pose(rng):
    """ref_from_cam(world_from_ref, world_from_cam): the reference maps to the identity, a camera's own origin
    lands where the reference sees it, and a stack gives each view's product."""
    eyes = rng.normal(size=(4, 3)) + [0, 0, 2.5]
    W = np.stack([frames.look_at_world_from_cam_cv(e, [0, 0, 0]) for e in eyes])
    T = frames.ref_from_cam(W[0], W)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)
    for i in range(4):
        np.testing.assert_array_equal(T[i], frames.invert_rigid(W[0]) @ W[i])
        np.testing.assert_allclose(T[i, :3, 3], frames.transform_points(frames.invert_rigid(W[0]), eyes[i]), atol=1e-12)
    np.testing.assert_array_equal(frames.ref_from_cam(W[1], W[2]), frames.invert_rigid(W[1]) @ W[2])
