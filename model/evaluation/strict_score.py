"""The strict score: a prediction judged in its own reference frame, with only the similarity its reference
view fixes, and no ICP.

Why: after Umeyama + ICP (``polysense eval``'s alignment) a wrong pose or a wrong shape can be aligned away
(a ball of radius 0.4 scores F@0.05 0.97 on a vase). Here the one similarity ``gt_from_pred``
(``x_gt = s R x_pred + t``) is fixed before the shape is compared, by what the method says about its
reference view alone (:mod:`polysense.model.evaluation.baselines.interface` names the frames):

* ``frame="world"`` (methods given the ground-truth poses): the identity;
* ``frame="reference_camera"`` with per-pixel points: Umeyama (with scale) between the method's points of
  the reference view's ground-truth foreground pixels and the ground-truth depth of those pixels
  back-projected into the world (:func:`similarity_from_pixels`; exactly the correspondences and closed
  form ``polysense eval`` starts from, without its ICP);
* ``frame="reference_camera"`` without per-pixel points: the method's camera of the reference view is the
  ground-truth camera of that view, scale 1 (the method works in object units);
* ``frame="arbitrary"`` (SfM): the method's camera of view 0 is mapped onto the ground-truth camera of view
  0, with the scale the median ratio of ground-truth to predicted camera-centre distances from view 0 over
  the other registered views (:func:`similarity_from_cameras`); view 0 unregistered, or no other registered
  view, is a failure of the strict score, never a fallback.

Scores (:func:`evaluate_output`) use the protocol's own functions (:mod:`polysense.model.evaluation.metrics`:
``chamfer_fscore`` at tau in {0.01, 0.02, 0.05} x the ground-truth object size) on at most ``points``
predicted points against the ground-truth mesh samples. Next to the strict score the same record carries
the ICP score: the strict similarity refined by ``icp_iters`` trimmed ICP iterations, kept only where it lowers
the Chamfer distance (for per-pixel methods this is ``metrics.align_prediction``, today's alignment); where
no strict similarity exists the ICP score starts from ``metrics.align_without_correspondences`` (on at most
2048 points of each cloud).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from polysense.core import frames
from polysense.model.evaluation import metrics as M

TAUS = (0.01, 0.02, 0.05)
FAIL_F = 0.3
"""A run whose strict F@0.05 is below this counts as a failure (the stability suite's rule)."""
FALLBACK_POINTS = 2048
"""Points per cloud in the ICP score's rotation search when there is no strict similarity."""


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """One object's ground truth for the input views (input order)."""

    points: np.ndarray  # [M,3] world-frame surface samples of the GT mesh
    world_from_cam: np.ndarray  # [V,4,4] OpenCV
    K_px: np.ndarray  # [V,3,3] of the input images
    depth_z: np.ndarray  # [V,H,W] z-depth, +inf on background
    object_size: float = 1.0  # largest side of the GT bounding box


@dataclasses.dataclass(frozen=True)
class Alignment:
    gt_from_pred: np.ndarray | None  # [4,4] similarity, None when the strict alignment is impossible
    method: str  # "identity", "pixels", "reference_camera", "cameras", or "failed"
    detail: str = ""
    pixels: int = 0  # correspondences used (method "pixels")


def _nearest_resample(depth: np.ndarray, size: int) -> np.ndarray:
    """Nearest-centre resize of a square [S,S] map to [size,size] (the model's data rule: never blended)."""
    s = depth.shape[0]
    idx = np.minimum(((np.arange(size) + 0.5) * s / size).astype(np.int64), s - 1)
    return depth[idx][:, idx]


def similarity_from_pixels(
    pred_pixel_points: np.ndarray, gt_depth_z: np.ndarray, gt_K_px: np.ndarray, gt_world_from_cam: np.ndarray
) -> tuple[np.ndarray, int]:
    """``gt_from_pred`` [4,4] from the reference view's pixels: predicted points [h,w,3] (its own frame) vs the
    ground-truth depth [H,W] of the same pixels back-projected to the world. A square GT grid is resampled to
    the prediction's grid (nearest centre). Returns the similarity and the number of pixels used.
    Raises ValueError with fewer than 3 usable pixels or grids that do not map onto each other."""
    pred = np.asarray(pred_pixel_points, np.float64)
    depth = np.asarray(gt_depth_z, np.float64)
    h, w = pred.shape[:2]
    K = np.asarray(gt_K_px, np.float64)
    if depth.shape != (h, w):
        if depth.shape[0] != depth.shape[1] or h != w:
            raise ValueError(
                f"strict_score.py: pixel grids {depth.shape} (ground truth) and {(h, w)} (prediction) "
                "map onto each other only when both are square"
            )
        K = frames.scale_K(K, h / depth.shape[0], h / depth.shape[0])
        depth = _nearest_resample(depth, h)
    fg = np.isfinite(depth) & (depth > 0) & np.isfinite(pred).all(-1)
    if fg.sum() < 3:
        raise ValueError(
            f"strict_score.py: {int(fg.sum())} reference-view pixels with both a ground-truth depth "
            "and a predicted point (need 3)"
        )
    gt_pts = frames.depth_z_to_points_world(np.where(fg, depth, 0.0), K, np.asarray(gt_world_from_cam, np.float64))[fg]
    return M.umeyama(pred[fg], gt_pts), int(fg.sum())


def similarity_from_reference_camera(
    pred_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray, scale: float = 1.0
) -> np.ndarray:
    """``gt_from_pred`` [4,4] putting the predicted camera [4,4] (prediction frame) onto the GT camera [4,4]
    (world), prediction units x ``scale`` = world units: ``gt_W @ diag(s, s, s, 1) @ inv(pred_W)``."""
    S = np.diag([scale, scale, scale, 1.0])
    return np.asarray(gt_world_from_cam, np.float64) @ S @ np.linalg.inv(np.asarray(pred_world_from_cam, np.float64))


def similarity_from_cameras(
    pred_world_from_cam: np.ndarray, registered: np.ndarray, gt_world_from_cam: np.ndarray, reference: int = 0
) -> tuple[np.ndarray, float]:
    """``gt_from_pred`` [4,4] for a prediction in an arbitrary frame: its camera ``reference`` onto the GT one,
    scale = median over the other registered views j of |c_gt_j - c_gt_ref| / |c_pred_j - c_pred_ref|.
    pred / gt_world_from_cam [V,4,4], registered [V] bool. Raises ValueError when view ``reference`` is not
    registered or no other registered view has a non-zero baseline."""
    reg = np.asarray(registered, bool)
    if not reg[reference]:
        raise ValueError(f"strict_score.py: view {reference} (the reference) is not registered")
    P, G = np.asarray(pred_world_from_cam, np.float64), np.asarray(gt_world_from_cam, np.float64)
    ratios = []
    for j in np.flatnonzero(reg):
        if j == reference:
            continue
        dp = np.linalg.norm(P[j, :3, 3] - P[reference, :3, 3])
        dg = np.linalg.norm(G[j, :3, 3] - G[reference, :3, 3])
        if dp > 1e-12 and dg > 1e-12:
            ratios.append(dg / dp)
    if not ratios:
        raise ValueError(
            "strict_score.py: no registered view besides the reference with a non-zero baseline: "
            "the scale is undetermined"
        )
    s = float(np.median(ratios))
    return similarity_from_reference_camera(P[reference], G[reference], s), s


def fit_strict(out, gt: GroundTruth) -> Alignment:
    """The strict similarity of a :class:`~polysense.model.evaluation.baselines.interface.BaselineOutput`."""
    if out.frame == "world":
        return Alignment(np.eye(4), "identity", "world frame (ground-truth poses)")
    if out.frame == "reference_camera":
        ref = int(out.reference_view)
        if out.reference_pixel_points is not None:
            K = gt.K_px[ref]
            try:
                sim, n = similarity_from_pixels(out.reference_pixel_points, gt.depth_z[ref], K, gt.world_from_cam[ref])
            except ValueError as exc:
                return Alignment(None, "failed", str(exc))
            return Alignment(sim, "pixels", f"Umeyama on view {ref}'s {n} foreground pixels", n)
        return Alignment(
            similarity_from_reference_camera(np.eye(4), gt.world_from_cam[ref]),
            "reference_camera",
            f"view {ref}'s camera, scale 1",
        )
    if out.cameras_world_from_cam is None or out.registered is None:
        return Alignment(None, "failed", "arbitrary frame without registered cameras")
    try:
        sim, s = similarity_from_cameras(out.cameras_world_from_cam, out.registered, gt.world_from_cam, 0)
    except ValueError as exc:
        return Alignment(None, "failed", str(exc))
    return Alignment(sim, "cameras", f"view 0's camera, scale {s:.4g} from {int(np.sum(out.registered)) - 1} baselines")


def _scores(pred_world: np.ndarray, gt: GroundTruth) -> dict:
    if not np.isfinite(pred_world).all():
        raise ValueError("strict_score.py: non-finite points after alignment")
    s = M.chamfer_fscore(pred_world, gt.points, gt.object_size, TAUS)
    return {
        k: s[k]
        for k in (
            "chamfer",
            "fscore@0.01",
            "fscore@0.02",
            "fscore@0.05",
            "precision@0.05",
            "recall@0.05",
            "precision@0.02",
            "recall@0.02",
        )
    }


def evaluate_output(out, gt: GroundTruth, rng: np.random.Generator, points: int = 16384, icp_iters: int = 5) -> dict:
    """Strict and ICP scores of one output: ``{"alignment": {...}, "strict": scores | None, "icp": scores |
    None, "points": n}`` (None: no result to score, or no strict similarity)."""
    rec: dict = {"points": int(len(out.points)), "strict": None, "icp": None}
    if not out.ok or len(out.points) == 0:
        rec["alignment"] = {"method": "none", "detail": "no result"}
        return rec
    pred = out.points
    if len(pred) > points:
        pred = pred[rng.choice(len(pred), points, replace=False)]
    al = fit_strict(out, gt)
    rec["alignment"] = {"method": al.method, "detail": al.detail, "pixels": al.pixels}
    if al.gt_from_pred is not None:
        rec["alignment"]["scale"] = M.similarity_scale(al.gt_from_pred)
        rec["strict"] = _scores(M.apply_similarity(al.gt_from_pred, pred), gt)
        start = al.gt_from_pred
    else:
        start = None
        if len(pred) >= 3:  # the rotation search on <= 2048 points of each cloud (24 ICP runs), refined below
            sub = lambda a: a[rng.choice(len(a), min(len(a), FALLBACK_POINTS), replace=False)]  # noqa: E731
            start = M.align_without_correspondences(sub(pred), sub(gt.points))
        rec["alignment"]["icp_start"] = "24 axis rotations + ICP (no strict similarity)"
    if start is not None and icp_iters > 0 and len(pred) >= 3:
        refined = M.icp_refine(pred, gt.points, start, iters=icp_iters)
        if M.chamfer_distance(M.apply_similarity(refined, pred), gt.points) < M.chamfer_distance(
            M.apply_similarity(start, pred), gt.points
        ):
            start = refined
    if start is not None:
        rec["icp"] = _scores(M.apply_similarity(start, pred), gt)
    return rec


def is_failure(status: str, scores: dict | None) -> bool:
    """The stability suite's failure: no ok result, no strict score, a non-finite one, or strict F@0.05 < 0.3."""
    if status not in ("ok", "partial") or scores is None:
        return True
    f = scores.get("fscore@0.05")
    return f is None or not np.isfinite(f) or f < FAIL_F
