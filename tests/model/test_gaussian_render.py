"""The pure-torch Gaussian rasterizer (the reference rasterizer): its loop twin, geometry, occlusion, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from polysense.core import frames
from polysense.model.gaussians import covariances_from_scales_quats
from polysense.model.reconstruction.gaussian_render import RenderConfig, render_gaussians, render_gaussians_reference


def _camera(width: int, height: int, f: float = 20.0) -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]], dtype=torch.float64)
    return torch.eye(4, dtype=torch.float64), K


def _random_scene(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    means = torch.cat(
        [
            torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5,
            1.5 + torch.rand(n, 1, generator=g, dtype=torch.float64),
        ],
        1,
    )
    scales = 0.02 + 0.08 * torch.rand(n, 3, generator=g, dtype=torch.float64)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g, dtype=torch.float64), dim=-1)
    colors = torch.rand(n, 3, generator=g, dtype=torch.float64)
    opac = 0.2 + 0.7 * torch.rand(n, generator=g, dtype=torch.float64)
    return means, covariances_from_scales_quats(scales, quats), colors, opac


def test_matches_loop_twin():
    means, cov, colors, opac = _random_scene(12, 0)
    means[0, 2] = -1.0  # behind the camera: skipped by both
    T, K = _camera(9, 7, f=8.0)
    bg = torch.tensor([0.2, 0.3, 0.4], dtype=torch.float64)
    rgb, acc = render_gaussians(means, cov, colors, opac, T, K, 9, 7, bg)
    rgb_r, acc_r = render_gaussians_reference(means, cov, colors, opac, T, K, 9, 7, bg)
    torch.testing.assert_close(rgb, rgb_r, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(acc, acc_r, rtol=1e-9, atol=1e-12)
    assert float(acc.max()) > 0.5  # the scene is in view


def test_projected_footprint_and_position():
    """An isotropic Gaussian on the optical axis at z = 2: peak at the principal point (pixel-centre
    convention of core/frames.py), 2D sigma = f sigma / z (plus the dilation)."""
    f, z, sigma, op = 40.0, 2.0, 0.1, 0.8
    W = H = 41
    K = torch.tensor([[f, 0, 20.5], [0, f, 20.5], [0, 0, 1.0]], dtype=torch.float64)  # centre of pixel (20, 20)
    means = torch.tensor([[0.0, 0.0, z]], dtype=torch.float64)
    cov = torch.eye(3, dtype=torch.float64)[None] * sigma**2
    _, acc = render_gaussians(
        means,
        cov,
        torch.ones(1, 3, dtype=torch.float64),
        torch.tensor([op], dtype=torch.float64),
        torch.eye(4, dtype=torch.float64),
        K,
        W,
        H,
    )
    assert tuple(int(i) for i in np.unravel_index(int(acc.argmax()), acc.shape)) == (20, 20)
    assert float(acc[20, 20]) == pytest.approx(op, rel=1e-6)
    s2 = (f * sigma / z) ** 2 + RenderConfig().dilation_px2
    assert float(acc[20, 24]) == pytest.approx(op * math.exp(-0.5 * 16 / s2), rel=1e-6)
    uv = frames.project_points_cv(means, K)  # the module's own projection agrees
    assert torch.allclose(uv, torch.tensor([[20.5, 20.5]], dtype=torch.float64))


def test_front_gaussian_occludes_back_one():
    means = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 2.0]], dtype=torch.float64)  # blue behind, red in front
    cov = torch.eye(3, dtype=torch.float64)[None].repeat(2, 1, 1) * 0.3**2
    colors = torch.tensor([[0.0, 0, 1], [1.0, 0, 0]], dtype=torch.float64)
    T, K = _camera(8, 8)
    rgb, acc = render_gaussians(means, cov, colors, torch.tensor([0.99, 0.99], dtype=torch.float64), T, K, 8, 8)
    centre = rgb[4, 4]
    assert float(centre[0]) > 0.95 and float(centre[2]) < 0.05
    assert float(acc[4, 4]) > 0.99


def test_gradients_match_finite_differences():
    means, cov, colors, opac = _random_scene(4, 1)
    T, K = _camera(5, 4, f=5.0)
    inputs = (means.clone().requires_grad_(), cov, colors.clone().requires_grad_(), opac.clone().requires_grad_())

    def fn(m, c, col, o):
        rgb, acc = render_gaussians(m, c, col, o, T, K, 5, 4)
        return rgb.sum() + acc.sum()

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5)


def test_nothing_in_front_gives_background():
    means = torch.tensor([[0.0, 0.0, -2.0]], dtype=torch.float64)
    T, K = _camera(4, 4)
    bg = torch.tensor([0.5, 0.5, 0.5], dtype=torch.float64)
    rgb, acc = render_gaussians(
        means,
        torch.eye(3, dtype=torch.float64)[None],
        torch.ones(1, 3, dtype=torch.float64),
        torch.ones(1, dtype=torch.float64) * 0.9,
        T,
        K,
        4,
        4,
        bg,
    )
    assert torch.all(acc == 0) and torch.allclose(rgb, bg.expand(4, 4, 3))


def test_posed_camera_follows_the_frames_conventions():
    """A camera looking at the origin from (2, 1, 1) (world_from_cam from core/frames.py): the rendered
    peak of a small Gaussian sits where frames.project_points_cv puts its centre, and the twin agrees."""
    wfc = frames.look_at_world_from_cam_cv(np.array([2.0, 1.0, 1.0]), np.zeros(3))
    centre = np.array([[0.1, -0.05, 0.08]])
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    uv = frames.project_points_cv(frames.transform_points(frames.invert_rigid(wfc), centre), K)[0]
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    args = (
        t(centre),
        torch.eye(3, dtype=torch.float64)[None] * 0.01**2,
        torch.ones(1, 3, dtype=torch.float64),
        t([0.9]),
        t(wfc),
        t(K),
        32,
        24,
    )
    _, acc = render_gaussians(*args)
    row, col = np.unravel_index(int(acc.argmax()), acc.shape)
    assert abs(col + 0.5 - uv[0]) <= 0.5 and abs(row + 0.5 - uv[1]) <= 0.5, (row, col, uv)
    torch.testing.assert_close(acc, render_gaussians_reference(*args)[1], rtol=1e-9, atol=1e-12)
