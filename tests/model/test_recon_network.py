"""ReconNet: shapes, size, view-permutation equivariance, finiteness, GaussianSet flattening."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from polysense.core import frames
from polysense.model.network import (
    ModelConfig,
    ReconNet,
    background_difference,
    matrix_to_quat_wxyz,
    pixel_gaussian_set,
    procrustes_cam0_from_cam,
    quat_wxyz_to_matrix,
    surfel_quats_wxyz,
    with_intrinsics,
    with_poses,
)
from polysense.model.training.train import preset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_model(seed: int = 0, **overrides) -> ReconNet:
    torch.manual_seed(seed)
    return ReconNet(dataclasses.replace(preset("tiny").model, **overrides)).eval()


def test_default_model_is_small_enough():
    n = ReconNet(ModelConfig()).num_parameters()
    assert 1_000_000 < n <= 10_000_000


def test_forward_shapes():
    m = tiny_model()
    cfg = m.cfg
    b, v, s = 2, 3, cfg.image_size
    out = m(torch.rand(b, v, 3, s, s))
    assert out.points_cam0.shape == (b, v, s, s, 3)
    assert out.confidence.shape == (b, v, s, s) and bool((out.confidence >= 1).all())
    assert out.normals_cam0.shape == (b, v, s, s, 3)
    torch.testing.assert_close(out.normals_cam0.norm(dim=-1), torch.ones(b, v, s, s))
    assert out.cam0_from_cam.shape == (b, v, 4, 4)
    torch.testing.assert_close(out.cam0_from_cam[:, 0], torch.eye(4).expand(b, 4, 4))
    q = cfg.num_queries * cfg.gaussians_per_query
    assert out.query_means.shape == (b, q, 3) and out.query_opacity.shape == (b, q)
    assert out.focal_frac.shape == (b, v) and bool((out.focal_frac > 0).all())
    g = pixel_gaussian_set(out, 1)
    assert len(g) == v * s * s + q
    assert int((g.view_index == -1).sum()) == q
    assert bool((g.opacities > 0).all() and (g.opacities < 1).all())


def test_rejects_wrong_channels():
    m = tiny_model()
    with pytest.raises(ValueError, match="network.py"):
        m(torch.rand(1, 2, 4, 32, 32))


def test_permuting_other_views_is_equivariant():
    m = tiny_model()
    with torch.no_grad():
        for p in m.parameters():  # non-trivial weights everywhere (the heads start at zero)
            p.add_(torch.randn_like(p) * 0.05)
    x = torch.rand(1, 4, 3, 32, 32)
    perm = [0, 3, 1, 2]
    with torch.no_grad():
        a, b = m(x), m(x[:, perm])
    torch.testing.assert_close(b.points_cam0, a.points_cam0[:, perm], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(b.cam0_from_cam, a.cam0_from_cam[:, perm], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(b.query_means, a.query_means, atol=1e-4, rtol=1e-4)
    # the reference view is identifiable: swapping view 0 changes the output
    c = m(x[:, [1, 0, 2, 3]])
    assert not torch.allclose(c.points_cam0[:, 1], a.points_cam0[:, 0], atol=1e-4)


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("kind", ["black", "white", "noise"])
def test_degenerate_images_give_finite_outputs(kind, shared):
    m = tiny_model(shared_points=shared)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    shape = (1, 2, 3, 32, 32)
    x = {"black": torch.zeros(shape), "white": torch.ones(shape), "noise": torch.rand(shape)}[kind]
    with torch.no_grad():
        out = m(x)
    for name, t in vars(out).items():
        assert t is None or torch.isfinite(t).all(), name
    assert (out.points_shared is not None) == shared


def _procrustes_reference(a: np.ndarray, c: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Slow twin of procrustes_cam0_from_cam for one view: scipy's weighted align_vectors on centred points."""
    from scipy.spatial.transform import Rotation

    ma, mc = (w[:, None] * a).sum(0) / w.sum(), (w[:, None] * c).sum(0) / w.sum()
    R = Rotation.align_vectors(c - mc, a - ma, weights=w)[0].as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, mc - R @ ma
    return T


def test_procrustes_matches_reference_and_recovers_poses(rng):
    from scipy.spatial.transform import Rotation

    b, v, h, w = 2, 3, 6, 5
    own = rng.normal(size=(b, v, h, w, 3))
    R = Rotation.random(b * v, random_state=3).as_matrix().reshape(b, v, 3, 3)
    t = rng.normal(size=(b, v, 3))
    cam0 = np.einsum("bvij,bvhwj->bvhwi", R, own) + t[:, :, None, None]
    weights = rng.uniform(0.0, 1.0, size=(b, v, h, w))
    noisy = cam0 + rng.normal(scale=0.05, size=cam0.shape)
    T = procrustes_cam0_from_cam(*(torch.from_numpy(x) for x in (own, noisy, weights))).numpy()
    for i in range(b):
        np.testing.assert_allclose(T[i, 0], np.eye(4), atol=1e-12)  # view 0 is the shared frame
        for j in range(1, v):
            ref = _procrustes_reference(own[i, j].reshape(-1, 3), noisy[i, j].reshape(-1, 3), weights[i, j].ravel())
            np.testing.assert_allclose(T[i, j], ref, atol=1e-9)
    exact = procrustes_cam0_from_cam(*(torch.from_numpy(x) for x in (own, cam0, weights))).numpy()
    np.testing.assert_allclose(exact[:, 1:, :3, :3], R[:, 1:], atol=1e-9)
    np.testing.assert_allclose(exact[:, 1:, :3, 3], t[:, 1:], atol=1e-9)
    # a mirrored target still gives a rotation (det +1), not the reflection
    mirrored = procrustes_cam0_from_cam(*(torch.from_numpy(x) for x in (own, cam0 * [1, 1, -1], weights))).numpy()
    np.testing.assert_allclose(np.linalg.det(mirrored[..., :3, :3]), 1.0, atol=1e-9)


def test_shared_points_start_as_the_camera_head_and_load_old_weights():
    """A shared-points network with zero-initialized shared head gives the camera token's poses, and a
    checkpoint without the head loads into it (only ``shared_unpatch`` missing, as --init-from allows)."""
    old, new = tiny_model(seed=1), tiny_model(seed=2, shared_points=True)
    missing, unexpected = new.load_state_dict(old.state_dict(), strict=False)
    assert unexpected == [] and missing and all(k.startswith("shared_unpatch.") for k in missing)
    with torch.no_grad():
        for m in (old, new):
            m.camera_head[-1].bias.copy_(torch.tensor([0.9, 0.3, -0.2, 0.1, 0.2, -0.1, 0.3, 0.0]))
        x = torch.rand(2, 3, 3, 32, 32)
        a, c = old(x), new(x)
    torch.testing.assert_close(c.cam0_from_cam, a.cam0_from_cam, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(c.points_cam0, a.points_cam0, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(c.points_shared[:, 0], c.points_own[:, 0])


def test_quaternion_matrix_matches_frames_reference(rng):
    q = rng.normal(size=(20, 4))
    ours = quat_wxyz_to_matrix(torch.from_numpy(q)).numpy()
    np.testing.assert_allclose(ours, frames.quat_wxyz_to_matrix(q), atol=1e-12)


def test_matrix_to_quat_inverts_quat_to_matrix(rng):
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])  # w >= 0 representative
    R = quat_wxyz_to_matrix(torch.from_numpy(q))
    np.testing.assert_allclose(matrix_to_quat_wxyz(R).numpy(), q, atol=1e-6)
    # half turns (w = 0: views on opposite sides of an orbit), where a branch-free formula loses the signs
    axes = rng.normal(size=(20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    half = np.concatenate([np.zeros((20, 1)), axes], 1)
    Rh = quat_wxyz_to_matrix(torch.from_numpy(half))
    torch.testing.assert_close(quat_wxyz_to_matrix(matrix_to_quat_wxyz(Rh)), Rh, atol=1e-6, rtol=0)


def test_view0_frame_outputs_are_the_own_frame_ones_moved_by_the_pose(rng):
    m = tiny_model()
    s = m.cfg.image_size
    with torch.no_grad():
        out = m(torch.rand(1, 3, 3, s, s))
    torch.testing.assert_close(out.points_cam0[:, 0], out.points_own[:, 0])  # view 0 is the reference frame
    # any other poses: points, normals and Gaussian rotations follow, rigidly
    T = torch.eye(4).repeat(1, 3, 1, 1)
    T[0, 1, :3, :3] = torch.from_numpy(
        frames.quat_wxyz_to_matrix(np.array([0.3, 0.5, -0.2, 0.7]) / np.linalg.norm([0.3, 0.5, -0.2, 0.7]))
    )
    T[0, 1, :3, 3] = torch.tensor([0.4, -0.1, 0.2])
    moved = with_poses(out, T)
    p_own = out.points_own[0, 1].reshape(-1, 3).double().numpy()
    expected = frames.transform_points(T[0, 1].double().numpy(), p_own)
    np.testing.assert_allclose(moved.points_cam0[0, 1].reshape(-1, 3).numpy(), expected, atol=1e-5)
    np.testing.assert_allclose(
        moved.normals_cam0[0, 1].reshape(-1, 3).numpy(),
        out.normals_own[0, 1].reshape(-1, 3).numpy() @ T[0, 1, :3, :3].numpy().T,
        atol=1e-5,
    )
    R_g = quat_wxyz_to_matrix(moved.pixel_quats_wxyz[0, 1].reshape(-1, 4))
    R_own = quat_wxyz_to_matrix(out.pixel_quats_own_wxyz[0, 1].reshape(-1, 4))
    torch.testing.assert_close(R_g, T[0, 1, :3, :3] @ R_own, atol=1e-5, rtol=0)
    torch.testing.assert_close(moved.query_means, out.query_means)  # queries live in view 0's frame


def test_given_intrinsics_keep_each_point_on_its_pixel_and_the_object_its_size():
    """with_intrinsics: the network's own K changes nothing; a K twice as long and shifted keeps every point
    projecting to the same pixel (under the new K) at twice the depth, with the same lateral spacing."""
    m = tiny_model()
    s = m.cfg.image_size
    with torch.no_grad():
        out = m(torch.rand(1, 2, 3, s, s))
    f = out.focal_frac[0] * s  # [V]
    K_own = torch.zeros(1, 2, 3, 3)
    K_own[0, :, 0, 0] = K_own[0, :, 1, 1] = f
    K_own[0, :, 0, 2] = K_own[0, :, 1, 2] = s / 2
    K_own[0, :, 2, 2] = 1
    same = with_intrinsics(out, K_own)
    torch.testing.assert_close(same.points_own, out.points_own, atol=1e-5, rtol=1e-5)
    K_new = K_own.clone()
    K_new[0, :, 0, 0] *= 2
    K_new[0, :, 1, 1] *= 2
    K_new[0, :, 0, 2] += 5.0  # principal point moved (a crop)
    new = with_intrinsics(out, K_new)
    torch.testing.assert_close(new.points_own[..., 2], 2 * out.points_own[..., 2])

    def pixels(points, K):
        return (points[..., :2] / points[..., 2:]) * K[0, :, None, None, [0, 1], [0, 1]] + K[0, :, None, None, :2, 2]

    torch.testing.assert_close(pixels(new.points_own[0], K_new), pixels(out.points_own[0], K_own), atol=1e-3, rtol=0)
    spacing = lambda p: (p[0, :, :, 1:, :2] - p[0, :, :, :-1, :2]).abs().mean()  # noqa: E731
    torch.testing.assert_close(spacing(new.points_own), spacing(out.points_own), atol=1e-5, rtol=1e-4)
    assert new.K_model_px is not None and torch.equal(new.focal_frac, K_new[..., 0, 0] / s)


def test_background_difference_is_zero_on_the_border_colour():
    img = torch.zeros(1, 3, 16, 16)
    img[:, 2] = 0.8  # blue background
    img[:, :, 5:9, 6:12] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]  # red object
    d = background_difference(img)[0, 0]
    assert float(d[0].abs().max()) == 0.0 and float(d[5:9, 6:12].min()) > 0.5
    mask = torch.ones(16, 16, dtype=torch.bool)
    mask[5:9, 6:12] = False
    assert float(d[mask].max()) == 0.0


def test_pixel_gaussians_are_surfels_on_the_predicted_normal(rng):
    """surfel_thickness > 0: each pixel Gaussian's z axis is the predicted normal and its sigma along it is
    the thickness x the smaller in-plane sigma; 0 gives the quaternion head's rotations back."""
    import dataclasses

    m = tiny_model()
    s = m.cfg.image_size
    x = torch.rand(1, 2, 3, s, s)
    with torch.no_grad():
        out = m(x)
    R = quat_wxyz_to_matrix(out.pixel_quats_wxyz.reshape(-1, 4))
    torch.testing.assert_close(R[:, :, 2], out.normals_cam0.reshape(-1, 3), atol=1e-5, rtol=0)
    sc = out.pixel_scales.reshape(-1, 3)
    torch.testing.assert_close(sc[:, 2], m.cfg.surfel_thickness * sc[:, :2].amin(-1))
    assert bool((sc[:, 2] < sc[:, :2].amin(-1)).all())
    torch.manual_seed(0)
    m0 = ReconNet(dataclasses.replace(m.cfg, surfel_thickness=0.0)).eval()
    m0.load_state_dict(m.state_dict())
    with torch.no_grad():
        out0 = m0(x)
    torch.testing.assert_close(out0.points_cam0, out.points_cam0)  # geometry is untouched
    assert not torch.allclose(out0.pixel_quats_own_wxyz, out.pixel_quats_own_wxyz)
    # the helper on random normals: a proper rotation with the normal as third column
    n = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((500, 3))).float(), dim=-1)
    n[0], n[1], n[2] = (
        torch.tensor([0.0, 0.0, -1.0]),
        torch.tensor([0.0, 0.0, 1.0]),
        torch.tensor([1.0, 0.0, 0.0]),
    )  # facing the camera, away, sideways
    Rn = quat_wxyz_to_matrix(surfel_quats_wxyz(n))
    torch.testing.assert_close(Rn[:, :, 2], n, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(Rn), torch.ones(500), atol=1e-5, rtol=0)
