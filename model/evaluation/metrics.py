"""Reconstruction metrics for pose-free predictions (pure numpy + scipy), and their evaluation protocol.

Protocol (what :mod:`polysense.model.evaluation.evaluate` does with these functions)
    1. **Frames.** Predictions live in the first input view's OpenCV camera frame at an unknown scale;
       ground truth lives in the dataset's world frame (object normalized to a largest bbox side of 1).
    2. **Alignment** (:func:`align_prediction`): a similarity ``gt_from_pred`` (scale s, rotation R,
       translation t; ``x_gt = s R x_pred + t``) from Umeyama's closed form on per-pixel correspondences --
       the predicted point of each foreground pixel of view 0 against the ground-truth depth of the same
       pixel back-projected into the world -- then refined by ``icp_iters`` ICP iterations (nearest
       neighbours, trimmed to the closest 90 % of pairs, Umeyama re-fit) between the sampled clouds.
       Without correspondences (:func:`align_without_correspondences`), centroids and RMS radii are matched
       and the best of the 24 axis-aligned rotations (by Chamfer), each refined by ICP, is kept.
    3. **Sampling** (documented choice): meshes are sampled uniformly by area (:func:`sample_mesh_points`,
       16 384 points, normals = face normals). Gaussians are sampled *inside* each Gaussian
       (:func:`sample_gaussian_points`, mode ``"interior"``): a Gaussian is picked with probability
       proportional to opacity x the area of its two largest axes (s1 * s2), and a point is drawn uniformly
       in the box of +-sqrt(3) sigma along its axes (the box with the Gaussian's covariance; exact for a
       fused flat patch, and it never spills a Gaussian's mass far off the surface it tiles); its normal is
       the axis of the smallest scale (unoriented).
       Mode ``"means"`` samples means only, weighted by opacity.
    4. **Scores** at the ground-truth scale, with ``object_size`` = the largest side of the GT bounding box
       (1 for normalized objects): Chamfer = 1/2 (mean d(pred->gt) + mean d(gt->pred)) (L2 distances, not
       squared); precision / recall / F-score at tau in {0.01, 0.02, 0.05} x object_size; normal angular
       error between each predicted point's normal and its nearest GT point's normal (unoriented: angle of
       |n . n*|), mean, median and % under 11.25 / 22.5 / 30 deg.
    5. **Depth**: AbsRel = mean |d - d*| / d* and delta < 1.25 (also 1.25^2, 1.25^3) and RMSE over pixels
       valid in both, after scale alignment (median ratio by default, or least squares).
    6. **Cameras**: per view (views 1..V-1 relative to view 0) the rotation error (deg) of the predicted
       ``cam0_from_cam`` against the GT one, and the translation error after scaling the predicted
       translations by the alignment scale (in object units); per view pair, the relative rotation error
       (RRE) and the relative translation direction error (RTE, deg), with the fraction under 15 deg and
       AUC@30 of max(RRE, RTE).
"""

from __future__ import annotations

import numpy as np

from polysense.core import frames

DEFAULT_TAUS = (0.01, 0.02, 0.05)
_SQRT3 = 3.0**0.5


# --- similarity alignment ----------------------------------------------------------------------------


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True, weights: np.ndarray | None = None) -> np.ndarray:
    """Similarity [4,4] ``dst_from_src`` minimizing sum w ||dst - (s R src + t)||^2 (Umeyama 1991).

    src, dst: [N,3] corresponding points (N >= 3, not all collinear for a unique rotation).
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"metrics.py: umeyama needs two [N>=3,3] arrays, got {src.shape} and {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    xs = src - mu_s
    xd = dst - mu_d
    cov = (xd * w[:, None]).T @ xs  # [3,3]
    u, sig, vt = np.linalg.svd(cov)
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1.0
    rot = u @ np.diag(d) @ vt
    var_s = float(w @ (xs**2).sum(1))
    s = float((sig * d).sum() / var_s) if with_scale and var_s > 0 else 1.0
    out = np.eye(4)
    out[:3, :3] = s * rot
    out[:3, 3] = mu_d - s * rot @ mu_s
    return out


def similarity_scale(sim: np.ndarray) -> float:
    """Scale factor of a similarity [4,4] (cube root of the determinant of its linear part)."""
    return float(np.cbrt(np.linalg.det(sim[:3, :3])))


def apply_similarity(sim: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[N,3] -> [N,3]."""
    return np.asarray(points, np.float64) @ sim[:3, :3].T + sim[:3, 3]


def icp_refine(
    src: np.ndarray,
    dst: np.ndarray,
    init_dst_from_src: np.ndarray,
    iters: int = 10,
    with_scale: bool = True,
    trim: float = 0.9,
) -> np.ndarray:
    """Refine a similarity ``dst_from_src`` [4,4] by trimmed point-to-point ICP between clouds [N,3], [M,3]."""
    from scipy.spatial import cKDTree

    tree = cKDTree(np.asarray(dst, np.float64))
    sim = np.array(init_dst_from_src, np.float64)
    src = np.asarray(src, np.float64)
    for _ in range(iters):
        moved = apply_similarity(sim, src)
        dist, j = tree.query(moved)
        keep = dist <= np.quantile(dist, trim)
        if keep.sum() < 3:
            break
        step = umeyama(moved[keep], tree.data[j[keep]], with_scale=with_scale)
        sim = step @ sim
    return sim


def align_prediction(
    pred_corr: np.ndarray,
    gt_corr: np.ndarray,
    pred_cloud: np.ndarray | None = None,
    gt_cloud: np.ndarray | None = None,
    icp_iters: int = 5,
) -> np.ndarray:
    """Protocol step 2: similarity ``gt_from_pred`` [4,4] from correspondences [N,3] <-> [N,3], ICP-refined
    on the clouds when given (ICP is kept only if it lowers the Chamfer distance)."""
    ok = np.isfinite(pred_corr).all(1) & np.isfinite(gt_corr).all(1)
    sim = umeyama(pred_corr[ok], gt_corr[ok])
    if pred_cloud is not None and gt_cloud is not None and icp_iters > 0:
        refined = icp_refine(pred_cloud, gt_cloud, sim, iters=icp_iters)
        if chamfer_distance(apply_similarity(refined, pred_cloud), gt_cloud) < chamfer_distance(
            apply_similarity(sim, pred_cloud), gt_cloud
        ):
            sim = refined
    return sim


def _axis_rotations() -> np.ndarray:
    """The 24 proper rotations mapping coordinate axes to coordinate axes, [24,3,3]."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((-1.0, 1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return np.stack(out)


def align_without_correspondences(pred_cloud: np.ndarray, gt_cloud: np.ndarray, icp_iters: int = 10) -> np.ndarray:
    """Fallback ``gt_from_pred`` [4,4]: centroid + RMS-radius match, best of 24 axis rotations after ICP."""
    p = np.asarray(pred_cloud, np.float64)
    g = np.asarray(gt_cloud, np.float64)
    cp, cg = p.mean(0), g.mean(0)
    sp = np.sqrt(((p - cp) ** 2).sum(1).mean())
    sg = np.sqrt(((g - cg) ** 2).sum(1).mean())
    s = sg / max(sp, 1e-12)
    best, best_cd = np.eye(4), np.inf
    for rot in _axis_rotations():
        sim = np.eye(4)
        sim[:3, :3] = s * rot
        sim[:3, 3] = cg - s * rot @ cp
        sim = icp_refine(p, g, sim, iters=icp_iters)
        cd = chamfer_distance(apply_similarity(sim, p), g)
        if cd < best_cd:
            best, best_cd = sim, cd
    return best


# --- point-set scores ---------------------------------------------------------------------------------


def nearest_distances(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point of a [N,3]: distance to and index of its nearest point in b [M,3]."""
    from scipy.spatial import cKDTree

    d, j = cKDTree(np.asarray(b, np.float64)).query(np.asarray(a, np.float64))
    return d, j


def nearest_distances_reference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Brute-force twin of :func:`nearest_distances` (distances only), for tests on small clouds."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.array([np.sqrt(((b - p) ** 2).sum(1)).min() for p in a])


def chamfer_distance(pred: np.ndarray, gt: np.ndarray) -> float:
    """1/2 (mean d(pred->gt) + mean d(gt->pred)), L2 distances."""
    return 0.5 * float(nearest_distances(pred, gt)[0].mean() + nearest_distances(gt, pred)[0].mean())


def chamfer_fscore(
    pred: np.ndarray, gt: np.ndarray, object_size: float = 1.0, taus: tuple[float, ...] = DEFAULT_TAUS
) -> dict:
    """Chamfer and precision / recall / F-score at tau x object_size; pred [N,3], gt [M,3] in GT units."""
    if len(pred) == 0 or len(gt) == 0:
        raise ValueError(f"metrics.py: chamfer_fscore got an empty cloud (pred {len(pred)}, gt {len(gt)})")
    d_pg = nearest_distances(pred, gt)[0]
    d_gp = nearest_distances(gt, pred)[0]
    out = {
        "chamfer": 0.5 * float(d_pg.mean() + d_gp.mean()),
        "accuracy": float(d_pg.mean()),
        "completeness": float(d_gp.mean()),
    }
    for tau in taus:
        t = tau * object_size
        p = float((d_pg < t).mean())
        r = float((d_gp < t).mean())
        f = 2 * p * r / (p + r) if p + r > 0 else 0.0
        out[f"precision@{tau:g}"] = p
        out[f"recall@{tau:g}"] = r
        out[f"fscore@{tau:g}"] = f
    return out


def normal_angle_errors_deg(n_pred: np.ndarray, n_gt: np.ndarray, oriented: bool = True) -> np.ndarray:
    """Angles (deg) between normals [N,3] and [N,3]; unoriented uses |cos|."""
    a = np.asarray(n_pred, np.float64)
    b = np.asarray(n_gt, np.float64)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    c = (a * b).sum(-1)
    if not oriented:
        c = np.abs(c)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def normal_stats(errors_deg: np.ndarray) -> dict:
    """Mean, median and % below 11.25 / 22.5 / 30 deg of angular errors."""
    e = np.asarray(errors_deg, np.float64)
    e = e[np.isfinite(e)]
    if len(e) == 0:
        return {
            "normal_mean_deg": float("nan"),
            "normal_median_deg": float("nan"),
            "normal_pct_11.25": float("nan"),
            "normal_pct_22.5": float("nan"),
            "normal_pct_30": float("nan"),
        }
    return {
        "normal_mean_deg": float(e.mean()),
        "normal_median_deg": float(np.median(e)),
        "normal_pct_11.25": float(100 * (e < 11.25).mean()),
        "normal_pct_22.5": float(100 * (e < 22.5).mean()),
        "normal_pct_30": float(100 * (e < 30).mean()),
    }


def cloud_normal_errors_deg(
    pred_pts: np.ndarray, pred_normals: np.ndarray, gt_pts: np.ndarray, gt_normals: np.ndarray
) -> np.ndarray:
    """Unoriented angle between each predicted normal and the normal of its nearest GT point, [N] deg."""
    _, j = nearest_distances(pred_pts, gt_pts)
    return normal_angle_errors_deg(pred_normals, np.asarray(gt_normals)[j], oriented=False)


# --- sampling ------------------------------------------------------------------------------------------


def sample_mesh_points(mesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform surface samples of a trimesh: points [n,3], face normals [n,3]."""
    tris = np.asarray(mesh.triangles, np.float64)  # [F,3,3]
    if len(tris) == 0:
        raise ValueError("metrics.py: sample_mesh_points got a mesh without faces")
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    face = rng.choice(len(tris), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tris[face]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    return pts, np.asarray(mesh.face_normals, np.float64)[face]


def sample_gaussian_points(
    g, n: int, rng: np.random.Generator, mode: str = "interior"
) -> tuple[np.ndarray, np.ndarray]:
    """Points [n,3] and unoriented normals [n,3] from a GaussianSet (protocol step 3), in its frame."""
    means = g.means.detach().double().cpu().numpy()
    if len(means) == 0:
        raise ValueError("metrics.py: sample_gaussian_points got an empty GaussianSet")
    scales = g.scales.detach().double().cpu().numpy()
    op = g.opacities.detach().double().cpu().numpy()
    rot = frames.quat_wxyz_to_matrix(g.quats_wxyz.detach().double().cpu().numpy())  # [N,3,3]
    order = np.argsort(-scales, axis=1)
    s_sorted = np.take_along_axis(scales, order, 1)
    if mode == "interior":
        p = op * s_sorted[:, 0] * s_sorted[:, 1]
    elif mode == "means":
        p = op.copy()
    else:
        raise ValueError(f"metrics.py: unknown sampling mode {mode!r}; expected 'interior' or 'means'")
    p = np.maximum(p, 0)
    p = p / p.sum() if p.sum() > 0 else np.full(len(p), 1.0 / len(p))
    idx = rng.choice(len(means), size=n, p=p)
    normals = rot[idx, :, order[idx, 2]]  # column of the smallest scale
    if mode == "means":
        return means[idx], normals
    z = rng.uniform(-_SQRT3, _SQRT3, size=(n, 3))
    local = z * scales[idx]
    return means[idx] + np.einsum("nij,nj->ni", rot[idx], local), normals


# --- depth ---------------------------------------------------------------------------------------------


def depth_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, align: str = "median") -> dict:
    """AbsRel, delta<1.25^k and RMSE of depth maps [...] over pixels finite and > 0 in both (and in mask).

    align: "median" (scale by median(gt)/median(pred)), "lstsq" (least-squares scale) or "none".
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    ok = np.isfinite(pred) & np.isfinite(gt) & (gt > 0) & (pred > 0)
    if mask is not None:
        ok &= np.asarray(mask, bool)
    if not ok.any():
        return {
            "abs_rel": float("nan"),
            "delta_1.25": float("nan"),
            "delta_1.25^2": float("nan"),
            "delta_1.25^3": float("nan"),
            "rmse": float("nan"),
            "depth_scale": float("nan"),
        }
    p, t = pred[ok], gt[ok]
    if align == "median":
        s = float(np.median(t) / np.median(p))
    elif align == "lstsq":
        s = float((p * t).sum() / (p * p).sum())
    elif align == "none":
        s = 1.0
    else:
        raise ValueError(f"metrics.py: unknown depth alignment {align!r}")
    p = p * s
    ratio = np.maximum(p / t, t / p)
    return {
        "abs_rel": float(np.mean(np.abs(p - t) / t)),
        "delta_1.25": float((ratio < 1.25).mean()),
        "delta_1.25^2": float((ratio < 1.25**2).mean()),
        "delta_1.25^3": float((ratio < 1.25**3).mean()),
        "rmse": float(np.sqrt(np.mean((p - t) ** 2))),
        "depth_scale": s,
    }


# --- cameras -------------------------------------------------------------------------------------------


def rotation_angle_deg(rot_a: np.ndarray, rot_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (deg) between rotations [...,3,3] and [...,3,3]."""
    rel = np.swapaxes(rot_a, -1, -2) @ rot_b
    c = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _direction_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    c = (a * b).sum(-1) / np.maximum(na * nb, 1e-12)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def camera_errors(cam0_from_cam_pred: np.ndarray, cam0_from_cam_gt: np.ndarray, scale: float | None = None) -> dict:
    """Protocol step 6 for V views: cam0_from_cam [V,4,4] predicted (prediction units) and GT (GT units).

    ``scale`` converts prediction units to GT units (the alignment's scale); when None it is fitted by least
    squares on the camera centres. View 0 (identity by construction) is excluded from the per-view errors.
    """
    pred = np.asarray(cam0_from_cam_pred, np.float64)
    gt = np.asarray(cam0_from_cam_gt, np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[1:] != (4, 4):
        raise ValueError(f"metrics.py: camera_errors needs two [V,4,4] arrays, got {pred.shape} and {gt.shape}")
    v = len(pred)
    out: dict = {"views": v}
    if v < 2:
        return out
    tp, tg = pred[1:, :3, 3], gt[1:, :3, 3]
    if scale is None:
        den = float((tp * tp).sum())
        scale = float((tp * tg).sum() / den) if den > 0 else 1.0
    rot_err = rotation_angle_deg(pred[1:, :3, :3], gt[1:, :3, :3])
    trans_err = np.linalg.norm(scale * tp - tg, axis=-1)
    out.update({"rotation_error_deg": rot_err.tolist(), "translation_error": trans_err.tolist(), "scale": scale,
                "rotation_error_deg_mean": float(rot_err.mean()), "translation_error_mean": float(trans_err.mean())})  # fmt: skip
    rre, rte = [], []
    for i in range(v):
        for j in range(i + 1, v):
            rel_p = frames.invert_rigid(pred[i]) @ pred[j]
            rel_g = frames.invert_rigid(gt[i]) @ gt[j]
            rre.append(float(rotation_angle_deg(rel_p[:3, :3], rel_g[:3, :3])))
            rte.append(float(_direction_angle_deg(rel_p[:3, 3], rel_g[:3, 3])))
    worst = np.maximum(rre, rte)
    thresholds = np.arange(1, 31)
    out.update({
        "pair_rre_deg_mean": float(np.mean(rre)), "pair_rte_deg_mean": float(np.mean(rte)),
        "rra@15": float(np.mean(np.asarray(rre) < 15)), "rta@15": float(np.mean(np.asarray(rte) < 15)),
        "auc@30": float(np.mean([(worst < t).mean() for t in thresholds])),
    })  # fmt: skip
    return out
