"""Voxel visual hulls: ``hull-gt`` (ground-truth masks and poses, the classical oracle) and the carving core the
pose-free ``hull`` (the model's predicted masks and estimated poses, :mod:`.polysense_model`) shares.

Carving (:mod:`polysense.core.visual_hull`, shared with the known-pose hull fill): a voxel survives when it
lands on foreground in every view whose image it lands in. The output is the hull's surface: occupied voxels
with an empty 6-neighbour (the grid's outside counts as empty), as points at their centres.

``hull-gt``'s grid is the bounding cube of the normalized object (largest side 1, centred at the origin) with
a margin of ``margin_voxels``: the oracle knows where the object is.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from polysense.core.visual_hull import carve, cube_grid, surface_voxels
from polysense.model.evaluation.baselines.interface import BaselineInput, BaselineOutput


@dataclasses.dataclass(frozen=True)
class HullConfig:
    """Visual-hull grid and carving options."""

    resolution: int = 128
    """Voxels along each side of the cube (128: a voxel is 1/128 of the object's largest side)."""
    margin_voxels: float = 2.0
    """Padding of the cube beyond the object's (or prediction's) bounds, in voxels."""
    dilate_px: int = 0
    """Grow every mask by this many pixels before carving (0: the masks as given)."""
    max_points: int = 200_000
    """Cap on the returned surface points (a seeded random subset beyond it)."""


def dilate(masks: np.ndarray, pixels: int) -> np.ndarray:
    """Masks [V,H,W] grown by ``pixels`` (square structuring element); 0 returns them as bool."""
    if pixels <= 0:
        return np.asarray(masks, bool)
    from scipy import ndimage

    st = np.ones((2 * pixels + 1, 2 * pixels + 1), bool)
    return np.stack([ndimage.binary_dilation(m, structure=st) for m in np.asarray(masks, bool)])


def hull_points(
    masks: np.ndarray,
    K_px: np.ndarray,
    world_from_cam: np.ndarray,
    centre: np.ndarray,
    side: float,
    cfg: HullConfig = HullConfig(),
    seed: int = 0,
) -> tuple[np.ndarray, dict]:
    """Surface points [N,3] of the visual hull in a cube (``centre`` [3], ``side``) and numbers about it."""
    res = int(cfg.resolution)
    side_padded = float(side) * res / max(res - 2 * cfg.margin_voxels, 1.0)
    origin, voxel, dims = cube_grid(centre, side_padded, res)
    occ = carve(dilate(masks, cfg.dilate_px), K_px, world_from_cam, origin, voxel, dims)
    surf = surface_voxels(occ)
    pts = origin + voxel * np.argwhere(surf).astype(np.float64)
    if len(pts) > cfg.max_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), cfg.max_points, replace=False)]
    touches = bool(occ[[0, -1]].any() or occ[:, [0, -1]].any() or occ[:, :, [0, -1]].any())
    return pts, {
        "voxel": voxel,
        "occupied_voxels": int(occ.sum()),
        "surface_voxels": int(surf.sum()),
        "touches_grid_boundary": touches,
    }


def run_gt(views: BaselineInput, cfg: HullConfig = HullConfig()) -> BaselineOutput:
    """``hull-gt``: the visual hull of the ground-truth masks with the ground-truth poses, in the world frame,
    over the normalized object's bounding cube (side 1 about the origin)."""
    views.require("masks", "world_from_cam")
    pts, info = hull_points(views.masks, views.K_px, views.world_from_cam, np.zeros(3), 1.0, cfg, views.seed)
    return BaselineOutput(pts, "world", extra=info)
