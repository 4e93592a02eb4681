"""Known poses: Gaussians on the visual hull's surface where no view's pixels put any.

Hull fusion (model/reconstruction/hull_fusion.py) moves each view's pixel Gaussians along their own rays, so the
fused surface is only what some pixel ray reaches first. The visual hull itself has more surface than that: its
faces cut by one view's silhouette rim are seen edge-on by that view and often by none of the others, and
between the rays of 64² pixels lie gaps at grazing angles. With the ground-truth masks of data/eval and
ground-truth poses, the hull's entry points along every pixel ray of 128² images reach F@0.02 0.508 / 0.721 at
4 / 8 views against the voxel hull's 0.645 / 0.807 at the same precision (0.60 / 0.79): the shortfall is all
recall (0.447 / 0.675 against 0.719 / 0.830; docs/probes/hull_surface_recall.py).

So the hull of the voxel grid is carved from the same predicted masks (:func:`polysense.core.visual_hull.carve`,
the ``hull-gt`` baseline's carving), and every surface voxel farther than ``min_gap_voxels`` from each fused
Gaussian centre becomes a flat Gaussian: centred on the voxel, its normal the outward gradient of the smoothed
occupancy, its colour that of the nearest fused Gaussian. Fill Gaussians are queries to the merge (view_index
-1, footprint 0), so it sizes their cells by their scales. A surface voxel more than ``max_gap_voxels`` from every
fused Gaussian is left alone: there the hull is loose (the bulges between few views), and filling every surface
voxel lost strict F@0.05 at 4 views (0.870 -> 0.797 on 9 data/eval objects).

Measured on data/eval (27 objects, ground-truth poses, paired against the fill off; docs/eval_test8/PROTOCOL.md):
strict F@0.05 +0.015 / +0.011 / +0.013 and F@0.02 +0.051 / +0.043 / +0.026 (± 0.004-0.011) at 2 / 4 / 8 views, with 2.7 / 2.1 / 1.4 x the merged Gaussians
(277 / 332 / 397 -> 747 / 692 / 545). Its cost is in ``polysense bench model``'s known-pose columns.

Conventions: points in the reference (view 0) OpenCV frame; ``cam0_from_cam`` [V,4,4]; ``K_px`` [V,3,3] on the
masks' pixel grid; masks [V,H,W] bool. numpy only.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from polysense.core import frames
from polysense.core.visual_hull import carve, cube_grid, surface_voxels


@dataclasses.dataclass(frozen=True)
class HullFillConfig:
    """Where the hull is sampled and which of its surface voxels are filled."""

    enabled: bool = True
    resolution: int = 64
    """Voxels along the side of the cube about the fused Gaussians."""
    margin_frac: float = 0.1
    """Padding of the cube beyond the fused Gaussians' bounds, as a fraction of their largest side. Where the hull
    reaches the cube's faces it is cut, and the cut is not filled."""
    min_gap_voxels: float = 1.5
    """A surface voxel farther than this (in voxel edges) from every fused Gaussian centre is filled..."""
    max_gap_voxels: float = 3.0
    """...unless it is farther than this: hull surface far from all fused surface is a loose part of the hull."""
    opacity: float = 0.9


@dataclasses.dataclass(frozen=True)
class HullFill:
    """Fill surfels: centres [M,3], outward unit normals [M,3], rgb [M,3], the voxel edge (reference frame units)."""

    means: np.ndarray
    normals: np.ndarray
    colors_rgb: np.ndarray
    voxel: float


def outward_normals(occ: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Unit normals [M,3] (grid axes) at voxels ``idx`` [M,3] of occupancy [X,Y,Z]: minus the gradient of the
    occupancy smoothed by a Gaussian of one voxel (a voxel whose gradient vanishes gets +Z)."""
    from scipy import ndimage

    smooth = ndimage.gaussian_filter(np.asarray(occ, np.float64), 1.0, mode="constant")
    grad = np.stack(np.gradient(smooth), -1)[idx[:, 0], idx[:, 1], idx[:, 2]]
    n = -grad
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    flat = norm[:, 0] < 1e-9
    n = np.where(flat[:, None], [0.0, 0.0, 1.0], n / np.maximum(norm, 1e-12))
    return n


def hull_fill(
    fused_means: np.ndarray,
    fused_rgb: np.ndarray,
    cam0_from_cam: np.ndarray,
    K_px: np.ndarray,
    masks: np.ndarray,
    cfg: HullFillConfig = HullFillConfig(),
) -> HullFill:
    """The fill surfels of the visual hull of ``masks`` about the fused Gaussian centres [N,3] (their colours
    [N,3] give the fill's). Fewer than two masks, or no fused centre: an empty fill."""
    from scipy.spatial import cKDTree

    empty = HullFill(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), 0.0)
    pts = np.asarray(fused_means, np.float64)
    if len(masks) < 2 or len(pts) == 0:
        return empty
    lo, hi = pts.min(0), pts.max(0)
    side = float((hi - lo).max()) * (1.0 + 2.0 * cfg.margin_frac)
    if side <= 0:
        return empty
    origin, voxel, dims = cube_grid(0.5 * (lo + hi), side, cfg.resolution)
    occ = carve(masks, K_px, cam0_from_cam, origin, voxel, dims)
    surf = surface_voxels(occ)
    surf[[0, -1]] = surf[:, [0, -1]] = surf[:, :, [0, -1]] = False  # where the grid cuts the hull: not its surface
    idx = np.argwhere(surf)
    if not len(idx):
        return empty
    centres = origin + voxel * idx.astype(np.float64)
    tree = cKDTree(pts)
    dist, nearest = tree.query(centres, k=1)
    gap = (dist > cfg.min_gap_voxels * voxel) & (dist <= cfg.max_gap_voxels * voxel)
    if not gap.any():
        return empty
    normals = outward_normals(occ, idx[gap])
    return HullFill(centres[gap], normals, np.asarray(fused_rgb, np.float64)[nearest[gap]], voxel)


def surfel_rotations(normals: np.ndarray) -> np.ndarray:
    """Rotations [M,3,3] whose third column is each unit normal [M,3] (the first two span the tangent plane)."""
    n = np.asarray(normals, np.float64)
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return np.stack([t1, t2, n], -1)


def fill_quats_scales(fill: HullFill) -> tuple[np.ndarray, np.ndarray]:
    """(quaternions wxyz [M,4], scales [M,3]) of flat surfels a voxel across, thin along the normal."""
    rot = surfel_rotations(fill.normals)
    quats = frames.matrix_to_quat_wxyz(rot)
    scales = np.tile([0.6 * fill.voxel, 0.6 * fill.voxel, 0.15 * fill.voxel], (len(fill.means), 1))
    return quats, scales
