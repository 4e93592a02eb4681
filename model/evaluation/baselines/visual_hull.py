"""Voxel visual hulls: ``hull-gt`` (ground-truth masks and poses, the classical oracle) and the carving core the
pose-free ``hull`` (the model's predicted masks and estimated poses, :mod:`.polysense_model`) shares.

Carving: a voxel (its centre) survives when it projects onto foreground in every view whose image it lands
in; a view whose image it does not land in (behind the camera or outside the frame) casts no vote, so an
object cut by the frame is not cut by the hull; a voxel no view sees is removed. The output is the hull's
surface: occupied voxels with an empty 6-neighbour (the grid's outside counts as empty), as points at their
centres. Pixel lookup as in :mod:`polysense.model.reconstruction.silhouette`: a point lands on pixel
``(floor(u), floor(v))`` with ``u = fx x / z + s y / z + cx``, ``v = fy y / z + cy``.

``hull-gt``'s grid is the bounding cube of the normalized object (largest side 1, centred at the origin) with
a margin of ``margin_voxels``: the oracle knows where the object is. :func:`carve` is vectorized over
voxels; :func:`carve_reference` is its slow twin (one voxel and one view at a time) for the tests.
"""

from __future__ import annotations

import dataclasses

import numpy as np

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


def cube_grid(centre: np.ndarray, side: float, resolution: int) -> tuple[np.ndarray, float, tuple[int, int, int]]:
    """(origin [3] = centre of voxel (0,0,0), voxel edge, dims) of a cube of ``side`` about ``centre``."""
    voxel = float(side) / int(resolution)
    origin = np.asarray(centre, np.float64) - 0.5 * float(side) + 0.5 * voxel
    return origin, voxel, (int(resolution),) * 3


def voxel_centres(origin: np.ndarray, voxel: float, dims: tuple[int, int, int]) -> np.ndarray:
    """Centres [X*Y*Z, 3] (C order: x slowest) of the grid's voxels."""
    axes = [np.asarray(origin[i], np.float64) + voxel * np.arange(dims[i]) for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    return g.reshape(-1, 3)


def _check(masks: np.ndarray, K_px: np.ndarray, world_from_cam: np.ndarray) -> None:
    v = len(masks)
    if np.ndim(masks) != 3 or np.shape(K_px) != (v, 3, 3) or np.shape(world_from_cam) != (v, 4, 4):
        raise ValueError(
            f"visual_hull.py: need masks [V,H,W], K_px [V,3,3], world_from_cam [V,4,4]; got "
            f"{np.shape(masks)}, {np.shape(K_px)}, {np.shape(world_from_cam)}"
        )


def carve(
    masks: np.ndarray,
    K_px: np.ndarray,
    world_from_cam: np.ndarray,
    origin: np.ndarray,
    voxel: float,
    dims: tuple[int, int, int],
    chunk: int = 1 << 20,
) -> np.ndarray:
    """Occupancy [X,Y,Z] bool of the visual hull of ``masks`` [V,H,W] bool seen by cameras ``world_from_cam``
    [V,4,4] (OpenCV; "world" is whatever frame the grid is in) with ``K_px`` [V,3,3]."""
    _check(masks, K_px, world_from_cam)
    masks = np.asarray(masks, bool)
    H, W = masks.shape[1:]
    centres = voxel_centres(origin, voxel, dims)
    occ = np.ones(len(centres), bool)
    seen = np.zeros(len(centres), bool)
    cam_from_world = np.linalg.inv(np.asarray(world_from_cam, np.float64))
    for s in range(0, len(centres), chunk):
        c = centres[s : s + chunk]
        o, sn = occ[s : s + chunk], seen[s : s + chunk]
        for m, K, T in zip(masks, np.asarray(K_px, np.float64), cam_from_world):
            p = c @ T[:3, :3].T + T[:3, 3]
            z = p[:, 2]
            front = z > 1e-9
            zs = np.where(front, z, 1.0)
            col = np.floor(K[0, 0] * p[:, 0] / zs + K[0, 1] * p[:, 1] / zs + K[0, 2]).astype(np.int64)
            row = np.floor(K[1, 1] * p[:, 1] / zs + K[1, 2]).astype(np.int64)
            inside = front & (col >= 0) & (col < W) & (row >= 0) & (row < H)
            on = np.zeros(len(c), bool)
            on[inside] = m[row[inside], col[inside]]
            o &= on | ~inside
            sn |= inside
    return (occ & seen).reshape(dims)


def carve_reference(
    masks: np.ndarray,
    K_px: np.ndarray,
    world_from_cam: np.ndarray,
    origin: np.ndarray,
    voxel: float,
    dims: tuple[int, int, int],
) -> np.ndarray:
    """Slow twin of :func:`carve`: one voxel and one view at a time, explicit homogeneous projection."""
    _check(masks, K_px, world_from_cam)
    H, W = np.shape(masks)[1:]
    occ = np.zeros(dims, bool)
    for i in range(dims[0]):
        for j in range(dims[1]):
            for k in range(dims[2]):
                x = np.append(np.asarray(origin, np.float64) + voxel * np.array([i, j, k]), 1.0)
                keep, seen = True, False
                for m, K, T in zip(masks, K_px, world_from_cam):
                    p = (np.linalg.inv(T) @ x)[:3]
                    if p[2] <= 1e-9:
                        continue
                    uvw = np.asarray(K, np.float64) @ p
                    col, row = int(np.floor(uvw[0] / uvw[2])), int(np.floor(uvw[1] / uvw[2]))
                    if 0 <= col < W and 0 <= row < H:
                        seen = True
                        keep = keep and bool(m[row, col])
                occ[i, j, k] = keep and seen
    return occ


def surface_voxels(occ: np.ndarray) -> np.ndarray:
    """Bool [X,Y,Z]: occupied voxels with at least one empty 6-neighbour (outside the grid is empty)."""
    p = np.pad(np.asarray(occ, bool), 1, constant_values=False)
    interior = p[1:-1, 1:-1, 1:-1].copy()
    for axis in range(3):
        for shift in (-1, 1):
            interior &= np.roll(p, shift, axis)[1:-1, 1:-1, 1:-1]
    return np.asarray(occ, bool) & ~interior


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
