"""ReconNet: shapes, size, view-permutation equivariance, finiteness, GaussianSet flattening."""

from __future__ import annotations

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
    quat_wxyz_to_matrix,
    surfel_quats_wxyz,
    with_poses,
)
from polysense.model.training.train import preset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_model(seed: int = 0) -> ReconNet:
    torch.manual_seed(seed)
    return ReconNet(preset("tiny").model).eval()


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


@pytest.mark.parametrize("kind", ["black", "white", "noise"])
def test_degenerate_images_give_finite_outputs(kind):
    m = tiny_model()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    shape = (1, 2, 3, 32, 32)
    x = {"black": torch.zeros(shape), "white": torch.ones(shape), "noise": torch.rand(shape)}[kind]
    with torch.no_grad():
        out = m(x)
    for name, t in vars(out).items():
        assert torch.isfinite(t).all(), name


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
