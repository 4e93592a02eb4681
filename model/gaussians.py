"""A set of 3D Gaussians in activated form: the currency between the network, merging, meshing and export.

Frame: the first input view's OpenCV camera frame (+X right, +Y down, +Z forward), the model's world.
Conversion to the pre-activation 3DGS PLY layout lives in :mod:`polysense.core.gaussian_ply`.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor


def quat_wxyz_to_matrix(q: Tensor) -> Tensor:
    """Quaternions [..., 4] (w, x, y, z; normalized here) -> rotation matrices [..., 3, 3]."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(*q.shape[:-1], 3, 3)  # fmt: skip


def covariances_from_scales_quats(scales: Tensor, quats_wxyz: Tensor) -> Tensor:
    """Sigmas [..., 3] and quaternions [..., 4] -> covariances [..., 3, 3] R diag(s^2) R^T."""
    R = quat_wxyz_to_matrix(quats_wxyz)
    return R @ torch.diag_embed(scales**2) @ R.transpose(-1, -2)


@dataclasses.dataclass
class GaussianSet:
    means: Tensor  # [N, 3] position, first-view camera frame
    quats_wxyz: Tensor  # [N, 4] unit rotation quaternions (w, x, y, z)
    scales: Tensor  # [N, 3] standard deviations along the rotated axes (> 0)
    opacities: Tensor  # [N] in (0, 1)
    colors_rgb: Tensor  # [N, 3] in [0, 1] (SH degree 0)
    confidence: Tensor  # [N] >= 0, the network's confidence in the position
    view_index: Tensor  # [N] int64 source view; -1 for Gaussians placed by 3D queries (off-surface)
    footprint: Tensor  # [N] world size of the source pixel at its depth (depth / focal); 0 for queries

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        for f in dataclasses.fields(self):
            t = getattr(self, f.name)
            if t.shape[0] != n:
                raise ValueError(f"GaussianSet.{f.name} has {t.shape[0]} rows, means has {n}")

    def __len__(self) -> int:
        return int(self.means.shape[0])

    def index(self, sel: Tensor) -> GaussianSet:
        """Rows selected by a boolean mask [N] or an index tensor [M]."""
        return GaussianSet(**{f.name: getattr(self, f.name)[sel] for f in dataclasses.fields(self)})

    def detach(self) -> GaussianSet:
        return GaussianSet(**{f.name: getattr(self, f.name).detach() for f in dataclasses.fields(self)})

    def to(self, device: torch.device | str) -> GaussianSet:
        return GaussianSet(**{f.name: getattr(self, f.name).to(device) for f in dataclasses.fields(self)})

    @staticmethod
    def cat(sets: list[GaussianSet]) -> GaussianSet:
        if not sets:
            raise ValueError("GaussianSet.cat needs at least one set")
        return GaussianSet(
            **{f.name: torch.cat([getattr(s, f.name) for s in sets], 0) for f in dataclasses.fields(GaussianSet)}
        )

    @staticmethod
    def empty(device: torch.device | str = "cpu") -> GaussianSet:
        z = lambda *s: torch.zeros(*s, device=device)  # noqa: E731
        return GaussianSet(
            z(0, 3), z(0, 4), z(0, 3), z(0), z(0, 3), z(0), torch.zeros(0, dtype=torch.long, device=device), z(0)
        )

    def covariances(self) -> Tensor:
        """[N, 3, 3] covariance R diag(s^2) R^T."""
        return covariances_from_scales_quats(self.scales, self.quats_wxyz)
