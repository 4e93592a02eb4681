"""Differentiable 3D Gaussian splatting in pure torch, at low resolution: the reference rasterizer of the project.

Camera: OpenCV axes (x right, y down, z forward), ``K_px`` in pixels, pixel centres at ``(i + 0.5, j + 0.5)``
(core/frames.py; projection through ``frames.project_points_cv``, which takes torch tensors too).

Per Gaussian (EWA splatting, as in 3DGS): 2D mean = the projected centre; 2D covariance = J R_cw Sigma R_cw^T J^T
+ ``dilation_px2`` I, J the Jacobian of the perspective projection at the centre; weight at a pixel
``opacity * exp(-0.5 d^T Sigma2d^-1 d)`` (clamped to 0.99). Gaussians are composited front to back in order of
camera depth: ``C = sum_i c_i a_i prod_{j<i} (1 - a_j) + T_final * background``; the returned alpha is
``1 - T_final``. Gaussians behind ``near`` are skipped.

This is a dense rasterizer: every Gaussian is evaluated at every pixel, O(N x H x W) memory, meant for a few
thousand Gaussians at 32-64 px (the training loss subsamples). :func:`render_gaussians_reference` is its
per-pixel loop twin (tests).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from polysense.core import frames


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Rasterizer constants."""

    near: float = 0.05
    """Gaussians whose centre is closer than this (camera z, scene units) are not drawn."""
    dilation_px2: float = 0.3
    """Added to the 2D covariance (pixels^2), as 3DGS does: every Gaussian covers at least about a pixel."""
    max_alpha: float = 0.99
    """Per-Gaussian opacity at a pixel is clamped to this (keeps the transmittance gradient finite)."""


def _project(means_w: Tensor, cov_w: Tensor, world_from_cam: Tensor, K_px: Tensor, cfg: RenderConfig):
    """Camera-frame depth [N], 2D means [N,2] (px), 2D covariances [N,2,2] and the mask of drawable Gaussians."""
    R_wc, t_wc = world_from_cam[:3, :3], world_from_cam[:3, 3]
    R = R_wc.T  # cam_from_world rotation
    p = (means_w - t_wc) @ R_wc  # R^T (x - t): world -> camera
    z = p[:, 2]
    ok = z > cfg.near
    zs = torch.where(ok, z, torch.ones_like(z))
    mu = frames.project_points_cv(torch.cat([p[:, :2], zs[:, None]], 1), K_px)
    fx, fy = K_px[0, 0], K_px[1, 1]
    zero = torch.zeros_like(zs)
    J = torch.stack(
        [
            torch.stack([fx / zs, zero, -fx * p[:, 0] / zs**2], -1),
            torch.stack([zero, fy / zs, -fy * p[:, 1] / zs**2], -1),
        ],
        1,
    )  # [N, 2, 3]
    cov_c = R @ cov_w @ R.T
    cov2 = J @ cov_c @ J.transpose(1, 2) + cfg.dilation_px2 * torch.eye(2, dtype=means_w.dtype, device=means_w.device)
    return z, mu, cov2, ok


def render_gaussians(
    means_w: Tensor,
    cov_w: Tensor,
    colors: Tensor,
    opacities: Tensor,
    world_from_cam: Tensor,
    K_px: Tensor,
    width: int,
    height: int,
    background: Tensor | None = None,
    cfg: RenderConfig | None = None,
) -> tuple[Tensor, Tensor]:
    """Render Gaussians (world frame ``means_w`` [N,3], ``cov_w`` [N,3,3], ``colors`` [N,3], ``opacities`` [N])
    into a camera (``world_from_cam`` [4,4] OpenCV, the dataset's convention; ``K_px`` [3,3]): (rgb [H,W,3], alpha [H,W]), differentiable
    in every input. ``background`` [3] (default black) fills what the Gaussians leave transparent."""
    cfg = cfg or RenderConfig()
    dtype, dev = means_w.dtype, means_w.device
    bg = torch.zeros(3, dtype=dtype, device=dev) if background is None else background.to(dev, dtype)
    z, mu, cov2, ok = _project(means_w, cov_w, world_from_cam.to(dev, dtype), K_px.to(dev, dtype), cfg)
    if not bool(ok.any()):
        return bg.expand(height, width, 3).clone(), torch.zeros(height, width, dtype=dtype, device=dev)
    idx = torch.nonzero(ok).squeeze(1)
    idx = idx[torch.argsort(z[idx])]  # front to back
    mu, cov2 = mu[idx], cov2[idx]
    a, b, c = cov2[:, 0, 0], cov2[:, 0, 1], cov2[:, 1, 1]
    det = (a * c - b * b).clamp_min(1e-12)
    ia, ib, ic = c / det, -b / det, a / det  # inverse 2D covariance
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=dev) + 0.5,
        torch.arange(width, dtype=dtype, device=dev) + 0.5,
        indexing="ij",
    )
    du = u.reshape(1, -1) - mu[:, 0:1]  # [N, P]
    dv = v.reshape(1, -1) - mu[:, 1:2]
    power = -0.5 * (ia[:, None] * du * du + 2 * ib[:, None] * du * dv + ic[:, None] * dv * dv)
    alpha = (opacities[idx, None] * torch.exp(power.clamp(max=0.0))).clamp(max=cfg.max_alpha)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:1]), 1.0 - alpha[:-1]], 0), 0)  # before each Gaussian
    w = alpha * trans  # [N, P]
    rgb = w.T @ colors[idx]  # [P, 3]
    acc = w.sum(0)
    rgb = rgb + (1.0 - acc)[:, None] * bg
    return rgb.reshape(height, width, 3), acc.reshape(height, width)


def render_gaussians_reference(
    means_w: Tensor,
    cov_w: Tensor,
    colors: Tensor,
    opacities: Tensor,
    world_from_cam: Tensor,
    K_px: Tensor,
    width: int,
    height: int,
    background: Tensor | None = None,
    cfg: RenderConfig | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-pixel, per-Gaussian loop twin of :func:`render_gaussians` (same model; for tests, tiny sizes)."""
    cfg = cfg or RenderConfig()
    dtype = means_w.dtype
    bg = torch.zeros(3, dtype=dtype) if background is None else background.to(dtype)
    z, mu, cov2, ok = _project(means_w, cov_w, world_from_cam.to(dtype), K_px.to(dtype), cfg)
    order = [int(i) for i in torch.argsort(z) if bool(ok[i])]
    rgb = torch.zeros(height, width, 3, dtype=dtype)
    acc = torch.zeros(height, width, dtype=dtype)
    for i in range(height):
        for j in range(width):
            pix = torch.tensor([j + 0.5, i + 0.5], dtype=dtype)
            T, col = 1.0, torch.zeros(3, dtype=dtype)
            for k in order:
                d = pix - mu[k]
                a = min(float(opacities[k]) * float(torch.exp(-0.5 * d @ torch.linalg.inv(cov2[k]) @ d)), cfg.max_alpha)
                col = col + T * a * colors[k]
                T *= 1.0 - a
            rgb[i, j] = col + T * bg
            acc[i, j] = 1.0 - T
    return rgb, acc
