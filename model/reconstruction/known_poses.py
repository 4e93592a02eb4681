"""Known camera poses for ``polysense reconstruct --poses FILE``: an option on top of the pose-free model.

The network never needs poses; when a user has them (the generator's ``cameras.json``, Blender cameras exported
as nerfstudio ``transforms.json``, a photogrammetry solve), they replace the test-time registration, the
views are carved against each other's silhouettes, and every added view adds surface (the evaluation's
``--oracle-poses`` rows measure that path).

* :func:`read_world_from_cam` reads a polysense ``cameras.json`` (OpenCV ``world_from_cam``) or a nerfstudio
  ``transforms.json`` (OpenGL camera-to-world ``transform_matrix``) and matches every input image to one view
  by file path: a relative path in the file resolves against the file's folder; an image whose resolved path
  is not listed matches by file name when exactly one view has that name.
* :func:`read_intrinsics` reads the same file's intrinsics (``cameras.json``'s ``K``, ``transforms.json``'s
  ``fl_x`` / ``fl_y`` / ``cx`` / ``cy``) where it gives them for every image, scaled to each image's size;
  the reconstruction then projects through them instead of the network's own camera (a crop or another lens).
* :func:`relative_poses` turns them into ``cam0_from_cam`` (view 0's OpenCV frame, the output frame).
* The model predicts geometry at the scale of its training objects (largest side 1), so poses in those units
  (``--pose-scale 1``, the default) fit as they are; poses in other units take a known factor
  (``--pose-scale 0.25``). For a solve of unknown scale (photogrammetry), ``--pose-scale auto`` runs
  :func:`fit_translation_scale`: the factor on every translation that best makes each view's predicted points
  fall inside view 0's predicted silhouette and view 0's (plus the query Gaussians) inside the view's, on a
  log grid. It is a fallback, and a measured one (shipped checkpoint, 27 data/eval objects, ground-truth
  poses): it recovers the same factor whatever the file's unit (the fit on poses scaled by 3.7 matched the
  unscaled fit within 3 % on 12 objects), but lands at 0.86-0.98 of the true factor, because the predicted
  silhouettes and depths are themselves a few per cent off. A 3D residual criterion lands at 0.80-0.95
  (docs/probes/known_poses_residual_scale.py), so the
  bias is in the predictions, not the criterion. F@0.05 at 1 / 2 / 4 / 8 views was
  0.658 / 0.628 / 0.624 / 0.662 with it, against 0.658 / 0.641 / 0.688 / 0.713 at the true factor.

numpy only; errors name the file and the problem.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from polysense.core import dataset_format, frames
from polysense.core.errors import InputError
from polysense.model.reconstruction.silhouette import silhouette_cost


def read_world_from_cam(poses_path: str | os.PathLike, image_paths: Sequence[str | os.PathLike]) -> np.ndarray:
    """``world_from_cam`` [V,4,4] (OpenCV) of each image in ``image_paths``, read from ``poses_path``."""
    return np.stack([v.world_from_cam for v in matched_views(poses_path, image_paths)])


def read_intrinsics(
    poses_path: str | os.PathLike, image_paths: Sequence[str | os.PathLike], image_sizes: Sequence[tuple[int, int]]
) -> np.ndarray | None:
    """``K_px`` [V,3,3] of each image (its own pixels) from ``poses_path``, or None when the file gives no
    intrinsics for some image. ``image_sizes``: (width, height) of each image; a file's K for another size
    is scaled to it, and one of another aspect ratio is an InputError naming the file and the image."""
    out = []
    for view, img, (w, h) in zip(matched_views(poses_path, image_paths), image_paths, image_sizes):
        cam = view.camera
        if cam is None:
            return None
        sx, sy = w / cam.width, h / cam.height
        if abs(sx - sy) > 0.01 * max(sx, sy):
            raise InputError(
                f"{poses_path}: the camera of {img} is {cam.width}x{cam.height} px, the image {w}x{h} "
                "(another aspect ratio: the intrinsics do not fit it)"
            )
        out.append(frames.scale_K(cam.K_px, sx, sy))
    return np.stack(out)


def matched_views(poses_path: str | os.PathLike, image_paths: Sequence[str | os.PathLike]) -> list:
    """The :class:`~polysense.core.dataset_format.CameraView` of each image in ``image_paths`` (matched by
    resolved path, then by file name when exactly one view has it), its pose checked to be rigid."""
    path = Path(poses_path)
    cviews = dataset_format.read_camera_file(path)
    views = [(v.image, v.world_from_cam) for v in cviews]
    for name, T in views:
        if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
            raise InputError(f"{path}: the pose of {name or 'a view'} is not a finite 4x4 rigid transform")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise InputError(f"{path}: the pose of {name or 'a view'} has no rotation part (scaled or mirrored)")
    by_path = {str((path.parent / name).resolve()): k for k, (name, _) in enumerate(views) if name}
    by_name: dict[str, list[int]] = {}
    for k, (name, _) in enumerate(views):
        if name:
            by_name.setdefault(Path(name).name, []).append(k)
    out = []
    for img in image_paths:
        img = Path(img)
        k = by_path.get(str(img.resolve()))
        if k is None:
            hits = by_name.get(img.name, [])
            if len(hits) != 1:
                why = "no view" if not hits else f"{len(hits)} views"
                raise InputError(f"{path}: {why} for image {img} (matched by path, then by file name)")
            k = hits[0]
        out.append(cviews[k])
    return out


def relative_poses(world_from_cam: np.ndarray) -> np.ndarray:
    """``cam0_from_cam`` [V,4,4]: every camera in view 0's OpenCV frame (view 0 becomes the identity)."""
    return frames.ref_from_cam(world_from_cam[0], world_from_cam)


def scale_translations(cam0_from_cam: np.ndarray, scale: float) -> np.ndarray:
    """The same poses with every translation multiplied by ``scale`` (a change of length unit)."""
    out = np.array(cam0_from_cam, np.float64, copy=True)
    out[:, :3, 3] *= scale
    return out


def silhouette_disagreement(
    cam0_from_cam: np.ndarray, points_own: list[np.ndarray], reference: np.ndarray, K_px: np.ndarray, masks: np.ndarray
) -> float:
    """Mean over views i >= 1 of the two-view silhouette cost (silhouette.silhouette_cost): the fraction
    of view i's points [N_i,3] (own frame) outside view 0's silhouette, and of ``reference`` [M,3] (view 0's
    frame: its points and the query Gaussians) outside view i's."""
    costs = [
        silhouette_cost(cam0_from_cam[i], points_own[i], reference, K_px[i], K_px[0], masks[i], masks[0])
        for i in range(1, len(cam0_from_cam))
        if len(points_own[i])
    ]
    return float(np.mean(costs)) if costs else 0.0


def fit_translation_scale(
    cam0_from_cam: np.ndarray,
    points_own: list[np.ndarray],
    reference: np.ndarray,
    K_px: np.ndarray,
    masks: np.ndarray,
    lo: float = 1e-3,
    hi: float = 1e3,
    steps: int = 121,
) -> tuple[float, float]:
    """(scale, its silhouette disagreement): a log grid from ``lo`` to ``hi``, then a finer grid (2 % steps)
    about the best. The lowest scale wins a tie. One view, or poses without translation: (1.0, 0.0)."""
    if len(cam0_from_cam) < 2 or np.abs(cam0_from_cam[1:, :3, 3]).max() < 1e-12:
        return 1.0, 0.0

    def cost(s: float) -> float:
        return silhouette_disagreement(scale_translations(cam0_from_cam, s), points_own, reference, K_px, masks)

    grid = np.geomspace(lo, hi, steps)
    costs = [cost(s) for s in grid]
    best = float(grid[int(np.argmin(costs))])
    fine = best * 1.02 ** np.arange(-10, 11)
    fine_costs = [cost(s) for s in fine]
    k = int(np.argmin(fine_costs))
    return float(fine[k]), float(fine_costs[k])
