"""Choosing the reference view by self-consistency: how extra views pay off without a relative pose.

Every input view alone yields a complete single-view reconstruction (its pixel Gaussians + its query
Gaussians, merged). Their quality differs much more between views of one object than registration can make up
for: on the 27 data/eval objects, F@0.05 of the 8 single-view reconstructions has a within-object standard
deviation of 0.078, and the best of 8 scores 0.758 against view 0's 0.658
(docs/probes/reference_view_selection.py). The reference (the output frame, the network's first view, the one
the others are registered to) is the view whose reconstruction is the most self-consistent, by two label-free
checks, both relative to the cloud's radius and summed:

* **shape consensus**: the mean shape distance to the other views' reconstructions. Wrong single-view
  predictions tend to be wrong in different ways, while good ones resemble the object and hence each other;
* **mirror consistency** (:func:`mirror_distance`): the distance to the reconstruction of the left-right
  mirrored image, mirrored back. With two views the consensus terms are equal and this one decides.

Ties go to the view with more predicted foreground pixels, then to the earlier view.

Shape distance (:func:`shape_distance`): both clouds (merged Gaussian means, weighted by opacity) are centred
on their weighted centroid and scaled to unit RMS radius, so the distance ignores position and scale, which
single views cannot agree on. Rotation: the views of an object-centric capture are orbit cameras (zero roll,
looking at the object centre), so each cloud is turned upright for each of ``elevations_deg`` and rotated about
the vertical in ``azimuth_steps`` steps; the ``refine_top`` best hypotheses are refined by rotation-only ICP.
The distance is the symmetric mean nearest-neighbour distance of the best one. ``shape_distance`` batches every
step over the hypotheses with dense distances; :func:`shape_distance_reference` is its one-at-a-time kd-tree twin.

Pure numpy + scipy; the only randomness (subsampling clouds above ``max_points``) comes from an explicit rng
(the reconstructor seeds it per view from the cloud's bytes, so the choice does not depend on the input order).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial import cKDTree

from polysense.core import frames


@dataclasses.dataclass(frozen=True)
class ReferenceConfig:
    """Defaults chosen on data/eval (docs/probes/reference_view_selection.py: F@0.05 of the chosen view at 2 / 4 / 8
    views): these 0.669 / 0.707 / 0.722; three elevations, 24 azimuths, 3 x 10 ICP steps and 256 points
    0.669 / 0.706 / 0.711, 4.05 s against 2.75 s for an object's three choices (network passes included);
    96 points 0.669 / 0.704 / 0.715."""

    elevations_deg: tuple[float, ...] = (0.0, 30.0)
    """Elevations each cloud is turned upright with (the generator's shell sampler draws -10..40 deg)."""
    azimuth_steps: int = 12
    """Rotations about the vertical between the two upright clouds."""
    refine_top: int = 2
    """Hypotheses refined by ICP."""
    coarse_points: int = 48
    """Every hypothesis is scored on this many points of each cloud (an even stride); only the ``refine_top``
    best see all of them."""
    icp_iters: int = 5
    max_points: int = 128
    """Clouds above this size are subsampled (with the caller's rng) before the distance."""
    max_candidates: int = 8
    """With more views, only the views with the most foreground pixels are compared (the cost grows with the
    square of the number compared)."""


def _weighted_centre_radius(p: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float]:
    """Weighted centroid [3] and weighted RMS radius of points p [N,3] (w >= 0 with a positive sum)."""
    c = (p * w[:, None]).sum(0) / w.sum()
    return c, max(math.sqrt(float((w * ((p - c) ** 2).sum(1)).sum() / w.sum())), 1e-12)


def normalized_cloud(points: np.ndarray, weights: np.ndarray, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """``points`` [N,3] centred on their ``weights``-weighted centroid, scaled to unit weighted RMS radius,
    subsampled to ``max_points`` (probability proportional to weight) when larger."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    w = np.clip(np.asarray(weights, np.float64).reshape(-1), 0.0, None)
    if len(p) == 0 or w.sum() <= 0:
        raise ValueError("reference_view.py: an empty cloud (no Gaussian with positive opacity) has no shape")
    c, radius = _weighted_centre_radius(p, w)
    q = (p - c) / radius
    if len(q) > max_points:
        q = q[rng.choice(len(q), max_points, replace=False, p=w / w.sum())]
    return q


def rotation_hypotheses(cfg: ReferenceConfig) -> np.ndarray:
    """[H,3,3] rotations taking cloud b's camera axes into cloud a's: a_upright^T Rz(azimuth) b_upright."""
    ups = [frames.upright_from_cam_cv(math.radians(e)) for e in cfg.elevations_deg]
    out = []
    for ua in ups:
        for ub in ups:
            for k in range(cfg.azimuth_steps):
                a = 2.0 * math.pi * k / cfg.azimuth_steps
                c, s = math.cos(a), math.sin(a)
                rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
                out.append(ua.T @ rz @ ub)
    return np.stack(out)


def _coarse(x: np.ndarray, k: int) -> np.ndarray:
    return x[:: max(1, math.ceil(len(x) / k))]


def _kabsch_rotation(a_matched: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotations R [...,3,3] minimizing |a_matched - R b| (both centred): a_matched [...,M,3], b [M,3]."""
    U, _, Vt = np.linalg.svd(np.swapaxes(a_matched, -1, -2) @ b)
    U[..., :, 2] *= np.sign(np.linalg.det(U @ Vt))[..., None]  # U diag(1, 1, det) V^T: a proper rotation
    return U @ Vt


def _squared_distances(a: np.ndarray, b_rot: np.ndarray) -> np.ndarray:
    """[H, M, N] squared distances between each of b_rot [H,M,3] and a [N,3]."""
    return np.clip((b_rot * b_rot).sum(-1)[..., None] + (a * a).sum(-1)[None, None] - 2.0 * b_rot @ a.T, 0.0, None)


def _dense_symmetric(a: np.ndarray, b_rot: np.ndarray) -> np.ndarray:
    """Symmetric mean nearest-neighbour distance between a [N,3] and each of b_rot [H,M,3]: [H]."""
    d2 = _squared_distances(a, b_rot)
    return 0.5 * (np.sqrt(d2.min(2)).mean(1) + np.sqrt(d2.min(1)).mean(1))


def shape_distance(
    a: np.ndarray, b: np.ndarray, cfg: ReferenceConfig = ReferenceConfig(), hypotheses: np.ndarray | None = None
) -> float:
    """Similarity-invariant distance between two normalized clouds (:func:`normalized_cloud`), see the module
    docstring. Every step is batched over hypotheses with dense [H, M, N] distances (clouds are small)."""
    H = rotation_hypotheses(cfg) if hypotheses is None else hypotheses
    coarse = _dense_symmetric(_coarse(a, cfg.coarse_points), _coarse(b, cfg.coarse_points) @ np.swapaxes(H, 1, 2))
    start = H[np.argsort(coarse, kind="stable")[: cfg.refine_top]]
    R = start
    for _ in range(cfg.icp_iters):  # rotation-only ICP of all the best hypotheses at once
        R = _kabsch_rotation(a[_squared_distances(a, b @ np.swapaxes(R, 1, 2)).argmin(2)], b)
    full = _dense_symmetric(a, b @ np.swapaxes(np.concatenate([start, R]), 1, 2))
    return float(full.min())


def shape_distance_reference(a: np.ndarray, b: np.ndarray, cfg: ReferenceConfig = ReferenceConfig()) -> float:
    """Slow twin of :func:`shape_distance`: one hypothesis and one ICP at a time, kd-tree nearest neighbours."""
    H = rotation_hypotheses(cfg)

    def sym(x, y, R):  # symmetric mean nearest-neighbour distance between x and R y
        yr = y @ R.T
        return 0.5 * (cKDTree(x).query(yr)[0].mean() + cKDTree(yr).query(x)[0].mean())

    ac, bc = _coarse(a, cfg.coarse_points), _coarse(b, cfg.coarse_points)
    coarse = np.array([sym(ac, bc, R) for R in H])
    ta = cKDTree(a)
    best = np.inf
    for h in np.argsort(coarse, kind="stable")[: cfg.refine_top]:
        R = H[h]
        for _ in range(cfg.icp_iters):
            R = _kabsch_rotation(a[ta.query(b @ R.T)[1]], b)
        best = min(best, sym(a, b, H[h]), sym(a, b, R))
    return float(best)


def _content_key(cloud: np.ndarray) -> tuple:
    return (len(cloud), float(np.abs(cloud).sum()), cloud.tobytes())


def distance_matrix(clouds: list[np.ndarray | None], cfg: ReferenceConfig = ReferenceConfig()) -> np.ndarray:
    """[V,V] symmetric shape distances between normalized clouds (zero diagonal; inf to a missing cloud). Each
    pair is measured once, its clouds in an order set by their content, so permuting the views permutes D."""
    H = rotation_hypotheses(cfg)
    v = len(clouds)
    D = np.zeros((v, v))
    for i in range(v):
        for j in range(i + 1, v):
            if clouds[i] is None or clouds[j] is None:
                D[i, j] = D[j, i] = np.inf
                continue
            a, b = sorted((clouds[i], clouds[j]), key=_content_key)  # the same pair order whatever the view order
            D[i, j] = D[j, i] = shape_distance(a, b, cfg, H)
    return D


def candidate_views(foreground_px: np.ndarray, cfg: ReferenceConfig = ReferenceConfig()) -> np.ndarray:
    """The views compared (ascending): the ``max_candidates`` with the most foreground pixels (ties: earlier)."""
    return np.sort(np.argsort(-np.asarray(foreground_px), kind="stable")[: cfg.max_candidates])


def mirror_distance(points: np.ndarray, weights: np.ndarray, mirrored_points: np.ndarray) -> float:
    """How much a view's reconstruction changes when its image is mirrored: the symmetric mean nearest-neighbour
    distance between ``points`` [N,3] (camera frame) and ``mirrored_points`` [M,3] (the reconstruction of the
    left-right mirrored image, mirrored back: x -> -x), over the ``weights``-weighted RMS radius of ``points``.
    A network that has understood the object predicts the mirrored object for the mirrored image."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    q = frames.mirror_left_right_cam_cv(np.asarray(mirrored_points, np.float64).reshape(-1, 3))
    w = np.clip(np.asarray(weights, np.float64).reshape(-1), 0.0, None)
    if len(p) == 0 or len(q) == 0 or w.sum() <= 0:
        return np.inf
    _, radius = _weighted_centre_radius(p, w)
    chamfer = 0.5 * (cKDTree(p).query(q)[0].mean() + cKDTree(q).query(p)[0].mean())
    return float(chamfer / radius)


def choose_reference(distances: np.ndarray, foreground_px: np.ndarray, mirror: np.ndarray | None = None) -> int:
    """The view with the lowest mean finite shape distance to the others (``distances`` [V,V]) plus its
    ``mirror`` distance [V] (:func:`mirror_distance`; both are relative to the cloud's radius); with two views
    the mean distances are equal, so the mirror term decides. Ties: more foreground pixels, then the earlier
    view. A view with no foreground (``foreground_px`` 0) or no finite distance (no cloud) is never chosen
    while another qualifies."""
    fg = np.asarray(foreground_px, np.float64)
    v = len(fg)
    if v == 1:
        return 0
    D = np.asarray(distances, np.float64)
    finite = np.isfinite(D) & ~np.eye(v, dtype=bool)
    count = finite.sum(1)
    score = np.where(count > 0, np.where(finite, D, 0.0).sum(1) / np.maximum(count, 1), np.inf)
    if mirror is not None:
        m = np.asarray(mirror, np.float64)
        score = score + np.where(np.isfinite(m), m, np.inf)
    score = np.where(fg > 0, score, np.inf)
    candidates = np.flatnonzero(score == score.min()) if np.isfinite(score).any() else np.arange(v)
    return int(candidates[np.argmax(fg[candidates])])
