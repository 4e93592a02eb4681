"""Voxel visual hulls: carving a grid against silhouettes, and the hull's surface voxels.

Carving: a voxel (its centre) survives when it projects onto foreground in every view whose image it lands
in; a view whose image it does not land in (behind the camera or outside the frame) casts no vote, so an
object cut by the frame is not cut by the hull; a voxel no view sees is removed. Pixel lookup as in
:mod:`polysense.model.reconstruction.silhouette`: a point lands on pixel ``(floor(u), floor(v))`` with
``u = fx x / z + s y / z + cx``, ``v = fy y / z + cy``. :func:`carve` is vectorized over voxels;
:func:`carve_reference` is its slow twin (one voxel and one view at a time) for the tests.

Shared by the ``hull-gt`` / ``hull`` baselines (model/evaluation/baselines/visual_hull.py) and the known-pose
hull fill (model/reconstruction/hull_fill.py). "world" below is whatever frame the grid and the cameras share.
numpy only.
"""

from __future__ import annotations

import numpy as np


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
            f"core/visual_hull.py: need masks [V,H,W], K_px [V,3,3], world_from_cam [V,4,4]; got "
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
