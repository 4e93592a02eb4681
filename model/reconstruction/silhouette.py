"""Silhouette consistency: do 3D points (view 0's frame) project inside the predicted foreground of posed views?

An object lies inside the visual cone of every view's silhouette, so a point that projects onto predicted
background in some view is either a floater or sits in a misplaced view. Users:

* :func:`silhouette_cost` scores a relative pose by how much of view 0's cloud falls outside view i's
  silhouette and vice versa (model/reconstruction/known_poses.py fits the unit of given poses with it): a cue
  that needs no surface overlap between the views;
* :mod:`polysense.model.reconstruction.hull_fusion` searches each pixel ray for its interval inside the other
  views' silhouettes (it replaced release 0.1's carving of the Gaussians by the grown silhouettes, measured lower:
  docs/notes/0020-placement-tolerance-and-the-carving-removal.md).

Conventions: per view ``cam0_from_cam`` [V,4,4] (OpenCV axes), pinhole ``K_px`` [V,3,3] at the mask's pixel
grid, masks ``fg`` [V,H,W] bool. A point projects to pixel ``(floor(u), floor(v))`` with
``u = fx x / z + cx`` (pixel centres at +0.5). Points behind a camera or outside its image are *outside*
that view's silhouette (object-centric captures keep the object in frame), unless ``replicate_edges``: then a
point outside the image takes the value of the nearest border pixel, so a mask the frame cuts extends beyond the
frame where it is cut (and only there). numpy only.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from polysense.core import frames


def _pixels_of_cam_points(points_cam: np.ndarray, K_px: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integer pixel (col, row) and z of camera-frame points [..., 3] (points behind the camera: any pixel, z says)."""
    flat = points_cam.reshape(-1, 3)
    uv = frames.project_points_cv(np.where((flat[:, 2] > 1e-9)[:, None], flat, [0.0, 0.0, 1.0]), K_px)
    shape = points_cam.shape[:-1]
    return (
        np.floor(uv[:, 0]).astype(np.int64).reshape(shape),
        np.floor(uv[:, 1]).astype(np.int64).reshape(shape),
        points_cam[..., 2],
    )


def _on_mask(points_cam: np.ndarray, K_px: np.ndarray, fg: np.ndarray, replicate_edges: bool = False) -> np.ndarray:
    """Bool [...]: camera-frame points [..., 3] in front of the camera that land on a foreground pixel of fg [H,W]
    (``replicate_edges``: beyond the image, on the nearest border pixel)."""
    col, row, z = _pixels_of_cam_points(points_cam, K_px)
    H, W = fg.shape
    if replicate_edges:
        col, row = np.clip(col, 0, W - 1), np.clip(row, 0, H - 1)
    ok = (z > 1e-9) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    out = np.zeros(z.shape, bool)
    out[ok] = fg[row[ok], col[ok]]
    return out


def project_to_pixels(
    points_cam0: np.ndarray, cam0_from_cam: np.ndarray, K_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integer pixel (col, row) [N] and z [N] of points [N,3] in one view (cam0_from_cam [4,4], K [3,3])."""
    return _pixels_of_cam_points(frames.transform_points(frames.invert_rigid(cam0_from_cam), points_cam0), K_px)


def inside_silhouette(
    points_cam0: np.ndarray, cam0_from_cam: np.ndarray, K_px: np.ndarray, fg: np.ndarray
) -> np.ndarray:
    """Bool [N]: the point is in front of the camera and lands on a foreground pixel of ``fg`` [H,W]."""
    p = frames.transform_points(frames.invert_rigid(cam0_from_cam), np.asarray(points_cam0, np.float64))
    return _on_mask(p, K_px, fg)


def inside_silhouette_many(
    points_src: np.ndarray, cam_from_src: np.ndarray, K_px: np.ndarray, fg: np.ndarray, replicate_edges: bool = False
) -> np.ndarray:
    """Bool [P, N]: :func:`inside_silhouette` for P poses at once. ``points_src`` [N,3] in any frame,
    ``cam_from_src`` [P,4,4] the view's camera from that frame; ``replicate_edges``: see the module docstring."""
    T = np.asarray(cam_from_src, np.float64)
    q = np.einsum("pij,nj->pni", T[:, :3, :3], np.asarray(points_src, np.float64)) + T[:, None, :3, 3]
    return _on_mask(q, K_px, fg, replicate_edges)


def inside_silhouette_reference(
    points_cam0: np.ndarray, cam0_from_cam: np.ndarray, K_px: np.ndarray, fg: np.ndarray
) -> np.ndarray:
    """Slow twin of :func:`inside_silhouette` (one point at a time, explicit matrix inverse)."""
    cam_from_cam0 = np.linalg.inv(cam0_from_cam)
    out = []
    for p in np.asarray(points_cam0, np.float64):
        x, y, z = (cam_from_cam0 @ np.append(p, 1.0))[:3]
        if z <= 1e-9:
            out.append(False)
            continue
        c, r = int(np.floor(K_px[0, 0] * x / z + K_px[0, 2])), int(np.floor(K_px[1, 1] * y / z + K_px[1, 2]))
        out.append(bool(0 <= c < fg.shape[1] and 0 <= r < fg.shape[0] and fg[r, c]))
    return np.array(out, bool)


def dilate_masks(fg: np.ndarray, pixels: int) -> np.ndarray:
    """Masks [V,H,W] grown by ``pixels`` (a square structuring element per view); 0 returns them unchanged."""
    if pixels <= 0:
        return fg.astype(bool)
    st = np.ones((2 * pixels + 1, 2 * pixels + 1), bool)
    return np.stack([ndimage.binary_dilation(m, structure=st) for m in fg.astype(bool)])


def silhouette_cost(
    T: np.ndarray,
    src: np.ndarray,
    ref: np.ndarray,
    K_i: np.ndarray,
    K_0: np.ndarray,
    fg_i: np.ndarray,
    fg_0: np.ndarray,
) -> float:
    """Mean of: the fraction of ``ref`` (view 0 frame) outside view i's silhouette when view i sits at
    ``T`` (cam0_from_cam_i), and the fraction of ``src`` (view i frame) outside view 0's silhouette."""
    out_i = 1.0 - inside_silhouette(ref, T, K_i, fg_i).mean()
    out_0 = 1.0 - inside_silhouette(frames.transform_points(T, src), np.eye(4), K_0, fg_0).mean()
    return 0.5 * float(out_i + out_0)
