"""Depth (and colour) images of Gaussians seen from a pinhole camera: a z-buffer of discs (point splatting).

Used by the mesh extraction to see the query Gaussians that complete the unseen sides from *virtual* views
(:func:`polysense.model.reconstruction.mesh_extract.extract_mesh`), so the TSDF mesh gets a back side too.

Each Gaussian is a disc facing the camera: centre = its mean projected with ``K_px`` (OpenCV axes, pixel
centres at +0.5), radius = ``radius_sigmas`` x its largest sigma x focal / z pixels, at most
``max_radius_px``; a pixel whose centre lies within the radius of the disc's centre (and always the pixel the
centre falls in) takes the disc's z if nearer than what it has. Frames: ``points_cam`` are in the rendering camera's OpenCV frame.

:func:`splat_depth` is vectorized over discs (one pass per pixel offset); :func:`splat_depth_reference` is its
plain-loop twin for tests.
"""

from __future__ import annotations

import numpy as np

from polysense.core import frames


def _disc_setup(points_cam: np.ndarray, sigma: np.ndarray, K_px: np.ndarray, radius_sigmas: float, max_radius_px: int):
    p = np.asarray(points_cam, np.float64)
    z = p[:, 2]
    ok = z > 1e-6
    zs = np.where(ok, z, 1.0)
    uv = frames.project_points_cv(np.where(ok[:, None], p, [0.0, 0.0, 1.0]), K_px)  # behind: any pixel, ok says
    u, v = uv[:, 0], uv[:, 1]
    r = np.minimum(radius_sigmas * np.asarray(sigma, np.float64) * K_px[0, 0] / zs, max_radius_px)
    return u, v, z, r, ok


def splat_depth(
    points_cam: np.ndarray,
    sigma: np.ndarray,
    colors: np.ndarray,
    K_px: np.ndarray,
    width: int,
    height: int,
    radius_sigmas: float = 1.5,
    max_radius_px: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """(depth_z [H,W] with +inf where nothing lands, colour [H,W,3]) of discs at points [N,3] with sigmas [N]
    and colours [N,3]."""
    u, v, z, r, ok = _disc_setup(points_cam, sigma, K_px, radius_sigmas, max_radius_px)
    depth = np.full(height * width, np.inf)
    color = np.zeros((height * width, 3))
    cu, cv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    hits_idx, hits_pix, hits_z = [], [], []
    for dy in range(-max_radius_px, max_radius_px + 1):
        for dx in range(-max_radius_px, max_radius_px + 1):
            col, row = cu + dx, cv + dy
            inside = ok & (col >= 0) & (col < width) & (row >= 0) & (row < height)
            d2 = (col + 0.5 - u) ** 2 + (row + 0.5 - v) ** 2
            sel = np.nonzero(inside & ((d2 <= r**2) | (dx == 0 and dy == 0)))[0]
            hits_idx.append(sel)
            hits_pix.append(row[sel] * width + col[sel])
            hits_z.append(z[sel])
    idx, pix, zz = (np.concatenate(a) for a in (hits_idx, hits_pix, hits_z))
    if len(idx) == 0:
        return depth.reshape(height, width), color.reshape(height, width, 3)
    order = np.lexsort((idx, zz, pix))  # per pixel: nearest first (ties: lowest index)
    pix, zz, idx = pix[order], zz[order], idx[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    depth[pix[first]] = zz[first]
    color[pix[first]] = np.asarray(colors, np.float64)[idx[first]]
    return depth.reshape(height, width), color.reshape(height, width, 3)


def splat_depth_reference(
    points_cam: np.ndarray,
    sigma: np.ndarray,
    colors: np.ndarray,
    K_px: np.ndarray,
    width: int,
    height: int,
    radius_sigmas: float = 1.5,
    max_radius_px: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Plain-loop twin of :func:`splat_depth`."""
    u, v, z, r, ok = _disc_setup(points_cam, sigma, K_px, radius_sigmas, max_radius_px)
    depth = np.full((height, width), np.inf)
    color = np.zeros((height, width, 3))
    best = np.full((height, width), -1)
    for i in range(len(u)):
        if not ok[i]:
            continue
        for row in range(height):
            for col in range(width):
                if abs(col - np.floor(u[i])) > max_radius_px or abs(row - np.floor(v[i])) > max_radius_px:
                    continue
                own = col == np.floor(u[i]) and row == np.floor(v[i])
                if (col + 0.5 - u[i]) ** 2 + (row + 0.5 - v[i]) ** 2 > r[i] ** 2 and not own:
                    continue
                if z[i] < depth[row, col] or (z[i] == depth[row, col] and i < best[row, col]):
                    depth[row, col], color[row, col], best[row, col] = z[i], colors[i], i
    return depth, color
