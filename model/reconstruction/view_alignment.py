"""Test-time alignment of the per-view predictions into the first view's frame (no input poses).

The network predicts, per view, a point map in the view's *own* camera frame (single-view geometry) and a
camera ``cam0_from_cam``; the relative pose is the hard part for a small network (symmetric objects,
little texture). This module re-estimates each view's pose by registering its own-frame foreground points
against a reference cloud in view 0's frame (view 0's points, the query Gaussians that complete the unseen
sides, and the views already aligned). Hypotheses: the network's pose and a grid of orbit poses (rotations
about the object centre, as the views of an object-centric capture are), each refined by trimmed ICP.

Score of a hypothesis (lowest wins): the trimmed ICP residual relative to the reference's size, plus
``silhouette_weight`` x the silhouette disagreement (:mod:`polysense.model.reconstruction.silhouette`): the fraction of
the reference cloud that projects onto view i's predicted background and of view i's points that project
onto view 0's background. The silhouette term needs no shared visible surface, which is what opposite
views lack. A view whose best silhouette disagreement stays above ``max_silhouette_cost`` is flagged
``trusted: False`` (the caller may leave it out rather than merge a misregistered view).

Everything is numpy + scipy (cKDTree); randomness (subsampling) comes from an explicit ``rng``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from polysense.core import frames
from polysense.model.reconstruction.silhouette import inside_silhouette


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    azimuth_steps: int = 24
    """Orbit hypotheses: rotations about the reference up axis (view 0's -Y) in this many steps."""
    tilts_deg: tuple[float, ...] = (-40.0, -20.0, 0.0, 20.0, 40.0)
    """Elevation changes (rotations about view 0's X axis) combined with each azimuth."""
    icp_iters: int = 10
    trim: float = 0.7
    """Fraction of closest correspondences kept by trimmed ICP (partial overlap between views)."""
    fg_threshold: float = 0.5
    max_points: int = 800
    """Source points per view (random subsample)."""
    coarse_points: int = 150
    coarse_iters: int = 0
    refine_top: int = 4
    """Coarse-to-fine: every hypothesis is scored after ``coarse_iters`` ICP steps on ``coarse_points`` points
    (0: as placed, so the silhouette term judges the orbit pose itself); the best ``refine_top`` are refined
    with ``icp_iters`` steps on all ``max_points`` and the better of (placed, refined) is kept."""
    silhouette_dilate_px: int = 1
    """Masks are grown by this many pixels for the silhouette term (pixel quantization, soft borders)."""
    query_min_opacity: float = 0.1
    """Query Gaussians at least this opaque join the reference cloud (the shipped model's query opacities sit
    around 0.15-0.2, so nearly all of them: they are the only reference for surfaces view 0 does not see)."""
    silhouette_weight: float = 1.0
    """Weight of the silhouette disagreement (a fraction in [0, 1]) against the relative ICP residual."""
    max_silhouette_cost: float = 0.35
    """Views whose best silhouette disagreement exceeds this are reported untrusted."""


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid 4x4 ``dst_from_src`` minimizing sum ||R src + t - dst||^2 for paired points [N,3]."""
    cs, cd = src.mean(0), dst.mean(0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, cd - R @ cs
    return out


def trimmed_residual(src: np.ndarray, tree: cKDTree, T: np.ndarray, trim: float) -> float:
    """Mean of the ``trim`` fraction of smallest nearest-neighbour distances of ``T @ src`` to the tree."""
    d, _ = tree.query(frames.transform_points(T, src))
    keep = max(3, int(trim * len(src)))
    return float(np.sort(d)[:keep].mean())


def trimmed_icp(
    src: np.ndarray, tree: cKDTree, ref: np.ndarray, init: np.ndarray, cfg: AlignConfig
) -> tuple[np.ndarray, float]:
    """Refine ``init`` (ref_from_src 4x4) by trimmed point-to-point ICP; returns (transform, residual)."""
    T = init.copy()
    keep = max(3, int(cfg.trim * len(src)))
    for _ in range(cfg.icp_iters):
        moved = frames.transform_points(T, src)
        d, idx = tree.query(moved)
        order = np.argpartition(d, keep - 1)[:keep]
        T = kabsch(src[order], ref[idx[order]])
    return T, trimmed_residual(src, tree, T, cfg.trim)


def orbit_hypotheses(src_centre: np.ndarray, ref_centre: np.ndarray, cfg: AlignConfig) -> list[np.ndarray]:
    """ref_from_src candidates: rotations about the object centre (view 0's up axis, then a tilt)."""
    out = []
    for tilt in cfg.tilts_deg:
        for k in range(cfg.azimuth_steps):
            az = 2 * np.pi * k / cfg.azimuth_steps
            R = (Rotation.from_rotvec([0.0, -az, 0.0]) * Rotation.from_rotvec([np.radians(tilt), 0.0, 0.0])).as_matrix()
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, ref_centre - R @ src_centre
            out.append(T)
    return out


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


def _pattern_search(
    T: np.ndarray,
    best: float,
    objective,
    pivot: np.ndarray,
    size: float,
    steps_deg: tuple[float, ...] = (8.0, 4.0, 2.0),
    shift_frac: float = 0.1,
) -> tuple[float, np.ndarray]:
    """Greedy coordinate search: rotations about ``pivot`` (3 axes) and shifts (3 axes) of decreasing size,
    kept while they lower ``objective(T)``. Returns (best value, best T)."""
    for step in steps_deg:
        improved = True
        while improved:
            improved = False
            for axis in range(6):
                for sign in (1.0, -1.0):
                    D = np.eye(4)
                    if axis < 3:
                        rv = np.zeros(3)
                        rv[axis] = sign * np.radians(step)
                        D[:3, :3] = Rotation.from_rotvec(rv).as_matrix()
                        D[:3, 3] = pivot - D[:3, :3] @ pivot
                    else:
                        D[axis - 3, 3] = sign * shift_frac * size * step / steps_deg[0]
                    cand = D @ T
                    val = objective(cand)
                    if val < best - 1e-9:
                        best, T, improved = val, cand, True
    return best, T


def register_view(
    src: np.ndarray,
    ref: np.ndarray,
    ref_visible: np.ndarray,
    T_init: np.ndarray,
    cfg: AlignConfig,
    rng: np.random.Generator,
    sil: tuple | None = None,
) -> dict:
    """Best ``cam0_from_cam`` of one view: ``src`` [N,3] its own-frame points, ``ref`` [M,3] the reference cloud
    (view 0 frame), ``ref_visible`` view 0's own visible points (for the centre offset), ``T_init`` the
    network's pose, ``sil`` = (K_i, K_0, mask_i, mask_0) for the silhouette term or None.
    Returns {T, method, score, residual, silhouette_cost, network_score, network_residual, trusted}."""
    ref_centre = ref.mean(0)
    size = float(np.sqrt(((ref - ref_centre) ** 2).sum(1).mean())) + 1e-9
    tree = cKDTree(ref)
    ref_few = ref[rng.choice(len(ref), min(len(ref), 400), replace=False)]
    few = src[rng.choice(len(src), min(cfg.coarse_points, len(src)), replace=False)]

    def score(T: np.ndarray, r: float) -> tuple[float, float]:
        cost = silhouette_cost(T, few, ref_few, *sil) if sil is not None else 0.0
        return r / size + cfg.silhouette_weight * cost, cost

    T_net, r_net = trimmed_icp(src, tree, ref, T_init, cfg)
    s_net, sil_net = score(T_net, r_net)
    best = (s_net, T_net, r_net, sil_net, "network pose + ICP")
    coarse_cfg = dataclasses.replace(cfg, icp_iters=cfg.coarse_iters)
    # object centres: the completed reference's mean; for view i the same offset behind its visible surface
    src_centre = (
        np.array([*src[:, :2].mean(0), np.median(src[:, 2]) + ref_centre[2] - np.median(ref_visible[:, 2])])
        if len(ref_visible)
        else src.mean(0)
    )
    coarse = [trimmed_icp(few, tree, ref, T0, coarse_cfg) for T0 in orbit_hypotheses(src_centre, ref_centre, cfg)]
    ranked = sorted(((*score(T0, r0), T0) for T0, r0 in coarse), key=lambda x: x[0])
    for _, _, T0 in ranked[: cfg.refine_top]:
        for T, r in (trimmed_icp(src, tree, ref, T0, cfg), (T0, trimmed_residual(src, tree, T0, cfg.trim))):
            sc, cost = score(T, r)
            if sc < best[0]:
                best = (sc, T, r, cost, "orbit search + ICP")
    if sil is not None:  # local pattern search on the score (small rotations about the object, small shifts)
        _, T = _pattern_search(
            best[1],
            score(best[1], trimmed_residual(few, tree, best[1], cfg.trim))[0],
            lambda T: score(T, trimmed_residual(few, tree, T, cfg.trim))[0],
            frames.transform_points(best[1], src).mean(0),
            size,
        )
        sc, cost = score(T, trimmed_residual(src, tree, T, cfg.trim))
        if sc < best[0]:
            best = (sc, T, trimmed_residual(src, tree, T, cfg.trim), cost, best[4] + " + silhouette refinement")
    sc, T, r, cost, method = best
    trusted = sil is None or cost <= cfg.max_silhouette_cost
    return {
        "T": T,
        "method": method,
        "score": sc,
        "residual": r,
        "silhouette_cost": cost,
        "network_score": s_net,
        "network_residual": r_net,
        "trusted": bool(trusted),
    }


def align_views(
    points_own: np.ndarray,
    fg_prob: np.ndarray,
    cam0_from_cam_pred: np.ndarray,
    query_points: np.ndarray,
    cfg: AlignConfig | None = None,
    rng: np.random.Generator | None = None,
    K_px: np.ndarray | None = None,
    start: int = 1,
    fixed_poses: np.ndarray | None = None,
    fixed_trusted: np.ndarray | None = None,
    view_seed: int | None = None,
) -> tuple[np.ndarray, list[dict]]:
    """New ``cam0_from_cam`` [V,4,4] for every view (view 0 stays the identity).

    points_own: [V,H,W,3] each view's predicted points in its own OpenCV camera frame; fg_prob: [V,H,W];
    cam0_from_cam_pred: [V,4,4] the network's poses (one of the hypotheses); query_points: [Q,3] in view 0's
    frame; K_px: [V,3,3] intrinsics at the point maps' pixel grid (None: no silhouette term). Returns the
    poses and per-view diagnostics (score, residual and silhouette cost of the network pose and of the
    chosen one, ``trusted``).

    Incremental use: views ``1 .. start-1`` keep ``fixed_poses`` (registered before) and, where
    ``fixed_trusted``, join the reference as they did then; only views ``start ..`` are registered (their info
    rows are returned; the fixed views get ``{"view": i, "method": "fixed"}``). ``view_seed``: view i draws its
    subsample from ``default_rng([view_seed, i])`` instead of the shared ``rng``, so registering views one
    call at a time gives the same poses as registering them in one call.
    """
    cfg = cfg or AlignConfig()
    rng = rng or np.random.default_rng(0)
    v = points_own.shape[0]
    fg = fg_prob > cfg.fg_threshold
    ref_parts = [points_own[0][fg[0]]]
    if len(query_points):
        ref_parts.append(np.asarray(query_points, np.float64))
    ref = np.concatenate(ref_parts).astype(np.float64)
    poses = np.repeat(np.eye(4)[None], v, 0)
    info: list[dict] = [{"view": 0, "method": "reference", "trusted": True}]
    if len(ref) < 10:
        return np.asarray(cam0_from_cam_pred, np.float64), info + [
            {"view": i, "method": "network (empty reference)", "trusted": False} for i in range(1, v)
        ]
    use_sil = K_px is not None and cfg.silhouette_weight > 0
    if use_sil:
        from polysense.model.reconstruction.silhouette import dilate_masks

        sil_masks = dilate_masks(fg, cfg.silhouette_dilate_px)
    for i in range(1, v):
        rng_i = rng if view_seed is None else np.random.default_rng([view_seed, i])
        src = points_own[i][fg[i]].astype(np.float64)
        if i < start:  # registered in an earlier call
            poses[i] = fixed_poses[i]
            trusted = bool(fixed_trusted[i]) and len(src) >= 10
            info.append({"view": i, "method": "fixed", "trusted": trusted})
            if trusted:
                if len(src) > cfg.max_points:
                    src = src[rng_i.choice(len(src), cfg.max_points, replace=False)]
                ref = np.concatenate([ref, frames.transform_points(poses[i], src)])
            continue
        if len(src) < 10:
            poses[i] = cam0_from_cam_pred[i]
            info.append({"view": i, "method": "network (no foreground)", "trusted": False})
            continue
        if len(src) > cfg.max_points:
            src = src[rng_i.choice(len(src), cfg.max_points, replace=False)]
        sil = (K_px[i], K_px[0], sil_masks[i], sil_masks[0]) if use_sil else None
        rec = register_view(src, ref, ref_parts[0], np.asarray(cam0_from_cam_pred[i], np.float64), cfg, rng_i, sil)
        poses[i] = rec.pop("T")
        info.append({"view": i, **rec})
        if rec["trusted"]:
            ref = np.concatenate([ref, frames.transform_points(poses[i], src)])  # later views see more surface
    return poses, info
