"""Cross-view Gaussian merging: fuse Gaussians that describe the same surface, so the count follows the
object's surface area and detail rather than the number of views or pixels.

Frame: everything stays in the frame of the input :class:`GaussianSet` (the first view's OpenCV camera
frame, the model's world); cell edges below are in that frame's units.

Algorithm (a footprint-adaptive, detail-adaptive multi-level hash grid)
    1. **Prune** Gaussians with opacity < ``min_opacity``, confidence < ``min_confidence`` or non-finite values.
    2. **Base level.** Cells at level ``L`` are axis-aligned cubes of edge ``2**L`` (an absolute power-of-two
       grid, so separate calls agree on cell boundaries). Each Gaussian's base
       level is the smallest ``L`` whose edge is at least ``cell_footprints`` x its footprint (the world
       size of its source pixel, ``depth / focal``): ``L0 = ceil(log2(k * footprint))``. Query Gaussians
       (footprint 0, off the visible surface) use ``query_footprint_factor * sqrt(s1 * s2)`` of their two
       largest scales instead, so they fuse with pixel Gaussians lying on the same surface (which makes a
       1-view prediction, completed by queries, and an 8-view prediction end with similar counts).
    3. **Coarsen where the surface is simple.** Levels are visited from coarse to fine. A Gaussian takes part
       in levels ``L0 .. L0 + max_coarsen_levels``. At each level its still-unassigned participants are
       grouped by cell; a group is *accepted* (fused into one Gaussian) when it is planar -- the smallest
       eigenvalue of its confidence-weighted total covariance (member covariances plus the spread of the
       means) has a standard deviation <= ``planarity_tol`` x the members' mean footprint (an absolute,
       resolution-tied tolerance: a relative-to-cell one would let big cells swallow curved caps) -- and its colours agree (RMS
       colour standard deviation <= ``color_tol``). At a Gaussian's own base level it is fused regardless
       (with the other base-level members of its cell). Flat, uniformly coloured regions therefore end in
       cells up to ``2**max_coarsen_levels`` times larger (16x fewer Gaussians per area at the default 2 levels), curved or
       textured regions stay at the footprint scale. **Duplicates that disagree** (cross-view rule): a group
       that fails is still accepted when each view's members (the queries counting as one view) pass on their
       own and the whole group lies within ``cross_view_planarity_tol`` footprints of a plane; colour is then
       compared within views only. So two views' copies of a flat face that a small pose error offsets, tilts
       or shades differently fuse instead of splitting their cells.
    4. **Fuse** each group by moment matching with weights ``w = confidence``: position = weighted mean,
       covariance = weighted mean of (member covariance + outer product of its offset from the mean),
       converted back to scales + quaternion by eigendecomposition; colour and opacity = weighted means;
       confidence = the sum of member confidences (accumulated evidence, so re-merging a merged set weighs
       it correctly); footprint = weighted mean footprint (0 for groups made only of queries); view_index =
       the smallest member view index >= 0 (-1 if all members are queries). Single-member groups pass
       through unchanged.
    5. **Budget** (optional): keep the ``max_count`` Gaussians with the largest confidence x opacity.

Fusion preserves the first and second moments of each group.

:func:`merge_gaussians` is the vectorized path (numpy grouping statistics, torch fusion); :func:`merge_gaussians_reference` is its plain-loop
twin (numpy, dicts), compared in the tests.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math

import numpy as np
import torch
from torch import Tensor

from polysense.core import frames
from polysense.model.gaussians import GaussianSet, quat_wxyz_to_matrix

_EPS_W = 1e-8
_MIN_SCALE = 1e-7
_HASH_BITS = 21
_HASH_OFFSET = 1 << (_HASH_BITS - 1)


@dataclasses.dataclass(frozen=True)
class MergeConfig:
    """Parameters of :func:`merge_gaussians`."""

    cell_footprints: float = 2.0
    """k: the base cell edge is at least k x a Gaussian's pixel footprint (and below 2k x, power-of-two grid)."""
    max_coarsen_levels: int = 2
    """How many times a planar, uniformly coloured region may double its cell edge above the base level."""
    planarity_tol: float = 0.5
    """A group is planar when the standard deviation along its thinnest axis <= this x its members' mean
    footprint: flatter than what one pixel can resolve, whatever the cell size."""
    coherent_planarity_tol: float = 2.0
    """Noise-aware planarity: a group whose members' normals agree (see ``normal_coherence_deg``) is planar
    when its thinnest-axis standard deviation <= this x the mean footprint. The network's depth on a flat face
    scatters by about a footprint while its normals there stay parallel; on curved or detailed surface the
    normals turn, so this looser test does not apply there. Set it <= ``planarity_tol`` to disable."""
    normal_coherence_deg: float = 15.0
    """Normals agree when the RMS sine of their angles to the group's mean (unoriented) normal axis is at most
    sin(this): 1 - the largest eigenvalue of the confidence-weighted mean of n n^T <= sin^2(this). A
    Gaussian's normal is its thinnest axis (a pixel surfel's predicted normal, model/network.py)."""
    cross_view_planarity_tol: float = 2.0
    """Duplicates that disagree: a group that fails the tests above is still accepted when the members of
    each view (the queries counting as one more view) pass them on their own, the whole group's thinnest-axis
    standard deviation is <= this x the mean footprint and its colours agree. Two views' copies of one flat
    face, offset or tilted by a registration error that the consistency filter let through (up to its
    tolerance), then fuse into one coarse Gaussian instead of splitting the cell into base-level ones. 0
    disables."""
    color_tol: float = 0.06
    """A group's colours agree when their RMS standard deviation (RGB in [0, 1]) <= this."""
    min_opacity: float = 0.02
    """Prune Gaussians more transparent than this before merging."""
    min_confidence: float = 0.0
    """Prune Gaussians less confident than this before merging."""
    max_count: int | None = None
    """Optional budget: keep at most this many Gaussians (largest confidence x opacity first)."""
    query_footprint_factor: float = 1.0
    """Effective footprint of a query Gaussian (footprint 0) = this x sqrt of the product of its two largest scales."""
    level_span: int = 6
    """Base levels are clamped to the median base level +- this (a 64x footprint range either way), so a
    degenerate footprint (near 0 or huge) cannot blow up the number of grid levels visited."""
    split_by_normal: bool = False
    """Coarse (planarity-tested) groups hold only Gaussians whose normals (thinnest axes) fall in the same of
    3 axis bins (dominant |component|), so the faces meeting at an edge coarsen separately; the forced
    base-level fusion ignores the bins (it would otherwise multiply the count on curved detail)."""
    merge_queries: bool = True
    """Let query Gaussians fuse with each other and with pixel Gaussians; False passes them through unmerged."""
    torch_threads: int | None = 1
    """Torch intra-op threads while merging (restored afterwards). The ops are small and memory-bound: one
    thread measured 39 ms at 8 views x 128^2 where 2 threads on the busy 2-core machine took 1.4 s; None
    leaves torch's setting alone."""

    def __post_init__(self) -> None:
        if self.cell_footprints <= 0:
            raise ValueError(f"merge.py: MergeConfig.cell_footprints must be > 0, got {self.cell_footprints}")
        if self.max_coarsen_levels < 0:
            raise ValueError(f"merge.py: MergeConfig.max_coarsen_levels must be >= 0, got {self.max_coarsen_levels}")
        if self.max_count is not None and self.max_count < 0:
            raise ValueError(f"merge.py: MergeConfig.max_count must be >= 0 or None, got {self.max_count}")


# --- shared pieces -----------------------------------------------------------------------------


def prune_gaussians(g: GaussianSet, cfg: MergeConfig) -> GaussianSet:
    """Drop near-transparent, low-confidence and non-finite Gaussians."""
    keep = (g.opacities >= cfg.min_opacity) & (g.confidence >= cfg.min_confidence)  # False for NaN too
    if not bool(keep.all()):
        g = g.index(keep)  # most pixels are transparent background: test finiteness on the rest only
    fields = torch.cat([g.means, g.scales, g.quats_wxyz, g.colors_rgb, g.opacities[:, None], g.confidence[:, None]], 1)
    finite = torch.isfinite(fields).all(-1)
    return g if bool(finite.all()) else g.index(finite)


def effective_footprint(g: GaussianSet, cfg: MergeConfig) -> Tensor:
    """[N] footprint used to pick the base level (pixel footprint, or a scale-based one for queries)."""
    s = torch.sort(g.scales.abs(), dim=-1, descending=True).values
    query_fp = cfg.query_footprint_factor * torch.sqrt(s[:, 0] * s[:, 1])
    fp = torch.where(g.footprint > 0, g.footprint, query_fp)
    return fp.clamp_min(1e-9)


def base_levels(footprint: Tensor, cfg: MergeConfig) -> Tensor:
    """[N] int64 base level ``ceil(log2(k * footprint))``, clamped to median +- ``cfg.level_span``."""
    lvl = torch.ceil(torch.log2(cfg.cell_footprints * footprint.double())).long()
    med = int(torch.median(lvl)) if lvl.numel() else 0
    return lvl.clamp(med - cfg.level_span, med + cfg.level_span)


def thin_axes(g: GaussianSet, rot: Tensor | None = None) -> Tensor:
    """[N, 3] each Gaussian's thinnest axis (its unoriented normal), unit. ``rot``: its rotation matrices, if
    already computed."""
    rot = quat_wxyz_to_matrix(g.quats_wxyz) if rot is None else rot  # [N, 3, 3]
    thin = torch.argmin(g.scales.abs(), dim=-1)
    return torch.gather(rot, 2, thin[:, None, None].expand(-1, 3, 1)).squeeze(-1)  # column of the thin axis


def apply_budget(g: GaussianSet, max_count: int | None) -> GaussianSet:
    """Keep the ``max_count`` Gaussians with the largest confidence x opacity (original order kept)."""
    if max_count is None or len(g) <= max_count:
        return g
    score = g.confidence * g.opacities
    top = torch.topk(score, max_count).indices
    return g.index(torch.sort(top).values)


def _covariance_to_scales_quats(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[G,3,3] float64 covariances -> scales [G,3] (standard deviations) and unit quaternions wxyz [G,4]."""
    evals, evecs = np.linalg.eigh(cov)
    evecs = evecs * np.where(np.linalg.det(evecs) < 0, -1.0, 1.0)[:, None, None]
    return np.sqrt(np.maximum(evals, _MIN_SCALE**2)), frames.matrix_to_quat_wxyz(evecs)


# --- fast path ---------------------------------------------------------------------------------


_SYM6 = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))  # the 6 entries of a symmetric 3x3: xx yy zz xy xz yz

# The grouping statistics below run in numpy: the arrays are small (hundreds to thousands of groups per level)
# and numpy's per-operation overhead is a fraction of torch's (measured 37 against 86 us for the eigenvalues of
# 300 matrices), which is what this step's cost is made of.


def _sym6(m: np.ndarray) -> np.ndarray:
    """[N,3,3] symmetric -> [N,6] (xx, yy, zz, xy, xz, yz)."""
    return np.stack([m[:, i, j] for i, j in _SYM6], -1)


def sym3_eigvals_extremes(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest eigenvalue of symmetric 3x3 matrices given as [N,6] (xx, yy, zz, xy, xz, yz),
    closed form (Smith 1961, the trigonometric solution of the characteristic cubic): far cheaper than a
    batched ``eigvalsh`` on many tiny matrices. Twin: ``np.linalg.eigvalsh`` (tests/model/test_merge.py)."""
    xx, yy, zz, xy, xz, yz = np.moveaxis(a, -1, 0)
    q = (xx + yy + zz) / 3.0
    p1 = xy * xy + xz * xz + yz * yz
    p = np.sqrt(((xx - q) ** 2 + (yy - q) ** 2 + (zz - q) ** 2 + 2.0 * p1) / 6.0)
    safe = np.where(p > 0, p, 1.0)
    bxx, byy, bzz = (xx - q) / safe, (yy - q) / safe, (zz - q) / safe
    bxy, bxz, byz = xy / safe, xz / safe, yz / safe
    det = bxx * (byy * bzz - byz * byz) - bxy * (bxy * bzz - byz * bxz) + bxz * (bxy * byz - byy * bxz)
    phi = np.arccos(np.clip(det / 2.0, -1.0, 1.0)) / 3.0
    return q + 2.0 * p * np.cos(phi + 2.0 * math.pi / 3.0), q + 2.0 * p * np.cos(phi)


def _outer6(a: np.ndarray) -> np.ndarray:
    """[N,3] vectors -> [N,6] the 6 entries of a a^T."""
    return np.stack([a[:, i] * a[:, j] for i, j in _SYM6], -1)


def _from_sym6(a: np.ndarray) -> np.ndarray:
    """[N,6] -> [N,3,3] symmetric."""
    m = np.empty((len(a), 3, 3))
    for k, (i, j) in enumerate(_SYM6):
        m[:, i, j] = m[:, j, i] = a[:, k]
    return m


# Columns of the packed per-Gaussian moments (:func:`_packed_moments`); all but the last are weighted by w.
_W, _MU, _SECOND, _COLOR, _COLOR2 = 0, slice(1, 4), slice(4, 10), slice(10, 13), slice(13, 16)
_FP, _NN, _OPACITY, _CONF = 16, slice(17, 23), 23, 24


def _packed_moments(g: GaussianSet, fp: np.ndarray, rot: Tensor, normals: Tensor) -> np.ndarray:
    """[N, 25] per-Gaussian moments, so that one ``np.add.reduceat`` sums every statistic of a group (float64):
    w | w x (3) | w E[x x^T] (6) | w c (3) | w c^2 (3) | w footprint | w n n^T (6) | w opacity | confidence,
    with w = confidence (clamped above 0), n = ``normals`` (thinnest axes, a surfel's normal); ``rot``: the
    Gaussians' rotation matrices."""
    means = g.means.double().numpy()
    w = g.confidence.double().clamp_min(_EPS_W).numpy()
    R = rot.double().numpy()
    s2 = g.scales.double().numpy() ** 2
    cov6 = _sym6((R * s2[:, None, :]) @ R.transpose(0, 2, 1))  # R diag(s^2) R^T
    normals = normals.double().numpy()
    colors = g.colors_rgb.double().numpy()
    cols = [
        np.ones((len(w), 1)),
        means,
        cov6 + _outer6(means),
        colors,
        colors**2,
        fp[:, None],
        _outer6(normals),
        g.opacities.double().numpy()[:, None],
    ]
    return np.concatenate([w[:, None] * np.concatenate(cols, 1), g.confidence.double().numpy()[:, None]], 1)


def _group_by(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group equal keys, groups numbered in ascending key order: (each key's group [M] in 0..G-1, the order [M]
    that sorts the keys by group, each group's start in that order [G])."""
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    first = np.empty(len(sk), bool)
    first[:1] = True
    np.not_equal(sk[1:], sk[:-1], out=first[1:])
    inv = np.empty(len(sk), np.int64)
    inv[order] = np.cumsum(first) - 1
    return inv, order, np.flatnonzero(first)


def _group_stats(rows: np.ndarray, order: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per group of ``rows`` (packed moments of the members; groups given by :func:`_group_by`): thinnest-axis
    variance of the confidence-weighted total covariance, mean colour variance, mean footprint, normal spread
    (1 - largest eigenvalue of the weighted mean n n^T)."""
    tot = np.add.reduceat(rows[order, :_CONF], starts, axis=0)
    m = tot / tot[:, _W : _W + 1]
    mean = m[:, _MU]
    thin_var = np.maximum(sym3_eigvals_extremes(m[:, _SECOND] - _outer6(mean))[0], 0.0)
    c_var = np.maximum(m[:, _COLOR2] - m[:, _COLOR] ** 2, 0.0).mean(-1)
    spread = 1.0 - sym3_eigvals_extremes(m[:, _NN])[1]
    fp_mean = m[:, _FP]
    return thin_var, c_var, fp_mean, spread


def _planar_ok(
    thin_var: np.ndarray, c_var: np.ndarray, fp_mean: np.ndarray, spread: np.ndarray, cfg: MergeConfig
) -> np.ndarray:
    """The acceptance test of one group on its own (planar for its normals' coherence, colours agree)."""
    max_sin2 = math.sin(math.radians(cfg.normal_coherence_deg)) ** 2
    tol = np.where(spread <= max_sin2, max(cfg.planarity_tol, cfg.coherent_planarity_tol), cfg.planarity_tol)
    return (thin_var <= (tol * fp_mean) ** 2) & (c_var <= cfg.color_tol**2)


def _cell_keys(means: np.ndarray, level: int) -> np.ndarray:
    """[M] int64 key of the level-``level`` cell containing each mean (any injective packing will do)."""
    ijk = np.floor(means / (2.0**level)).astype(np.int64)
    if np.abs(ijk).max(initial=0) >= _HASH_OFFSET - 1:
        return np.unique(ijk, axis=0, return_inverse=True)[1].reshape(-1)
    ijk += _HASH_OFFSET
    return (ijk[:, 0] << (2 * _HASH_BITS)) | (ijk[:, 1] << _HASH_BITS) | ijk[:, 2]


def _group_labels(
    means: np.ndarray,
    packed: np.ndarray,
    lvl0: np.ndarray,
    nbin: np.ndarray,
    views: np.ndarray,
    cfg: MergeConfig,
) -> np.ndarray:
    """[N] int64 label of the fused group each Gaussian ends in (step 3 of the module docstring); float64
    numpy inputs; ``packed``: :func:`_packed_moments`."""
    n = means.shape[0]
    labels = np.full(n, -1, np.int64)
    view_key = np.maximum(views, -1) + 1  # queries (-1) are their own "view"
    n_view_keys = int(view_key.max()) + 1 if n else 1
    cross = cfg.cross_view_planarity_tol > 0 and n_view_keys > 1
    d = cfg.max_coarsen_levels
    next_label = 0
    levels = sorted({int(b) + k for b in np.unique(lvl0) for k in range(d + 1)}, reverse=True)  # with participants
    for level in levels:
        idx = np.flatnonzero((labels < 0) & (lvl0 <= level) & (lvl0 + d >= level))
        if idx.size == 0:
            continue
        cell_key = _cell_keys(means[idx], level)
        cell, order, starts = _group_by(cell_key)
        if not cfg.split_by_normal and bool((lvl0[idx] == level).all()):
            # every participant is at its own base level: fused by cell whatever the tests say
            labels[idx] = next_label + cell
            next_label += len(starts)
            continue
        if cfg.split_by_normal:
            inv, order, starts = _group_by(cell * 3 + nbin[idx])
        else:
            inv = cell
        n_groups = len(starts)
        rows = packed[idx]
        thin_var, c_var, fp_mean, spread = _group_stats(rows, order, starts)
        ok = _planar_ok(thin_var, c_var, fp_mean, spread, cfg)
        if cross and not bool(ok.all()):
            # Step 3's cross-view rule: every view's members pass on their own (colour included) and the whole
            # group is within cross_view_planarity_tol footprints of a plane; colour is not compared across
            # views (view-dependent shading of one surface).
            _, s_order, s_starts = _group_by(inv * n_view_keys + view_key[idx])
            sub_ok = _planar_ok(*_group_stats(rows, s_order, s_starts), cfg)
            sub_group = inv[s_order[s_starts]]
            all_sub_ok = np.ones(n_groups, bool)
            np.logical_and.at(all_sub_ok, sub_group, sub_ok)
            ok |= all_sub_ok & (thin_var <= (cfg.cross_view_planarity_tol * fp_mean) ** 2)
        forced = lvl0[idx] == level
        take_ok = ok[inv]
        take_forced = forced & ~take_ok
        labels[idx[take_ok]] = next_label + inv[take_ok]
        labels[idx[take_forced]] = next_label + n_groups + cell[take_forced]  # base-level fusion ignores normal bins
        next_label += 2 * n_groups
    return labels


def _fuse_groups(g: GaussianSet, labels: np.ndarray, packed: np.ndarray) -> GaussianSet:
    """Moment-matched fusion of the Gaussians sharing a label (step 4 of the module docstring); ``packed``: the
    members' :func:`_packed_moments`."""
    inv, order, starts = _group_by(labels)
    counts = np.diff(np.append(starts, len(labels)))
    multi = counts[inv] > 1
    singles = g.index(torch.from_numpy(~multi))
    if not multi.any():
        return singles
    # groups of two or more, in label order: members sorted by group, group starts among them
    order_m = order[multi[order]]
    starts_m = np.flatnonzero(np.r_[True, inv[order_m][1:] != inv[order_m][:-1]])
    tot = np.add.reduceat(packed[order_m], starts_m, axis=0)
    m = tot[:, :_CONF] / tot[:, _W : _W + 1]
    mean = m[:, _MU]
    scales, quats = _covariance_to_scales_quats(_from_sym6(m[:, _SECOND] - _outer6(mean)))
    vi = g.view_index.numpy()[order_m]
    is_px = vi >= 0
    n_px = np.add.reduceat(is_px.astype(np.int64), starts_m)
    view_index = np.minimum.reduceat(np.where(is_px, vi, np.iinfo(np.int64).max), starts_m)
    view_index = np.where(n_px > 0, view_index, -1)  # -1: a group made only of queries
    footprint = np.where(n_px > 0, m[:, _FP], 0.0)
    dtype = g.means.dtype
    t = lambda a, dt=dtype: torch.from_numpy(np.ascontiguousarray(a)).to(dt)  # noqa: E731
    fused = GaussianSet(
        means=t(mean),
        quats_wxyz=t(quats),
        scales=t(scales),
        opacities=t(np.clip(m[:, _OPACITY], 1e-6, 1 - 1e-6)),
        colors_rgb=t(np.clip(m[:, _COLOR], 0.0, 1.0)),
        confidence=t(tot[:, _CONF], g.confidence.dtype),
        view_index=t(view_index, torch.long),
        footprint=t(footprint, g.footprint.dtype),
    )
    return GaussianSet.cat([singles, fused])


@contextlib.contextmanager
def _torch_threads(n: int | None):
    old = torch.get_num_threads()
    change = n is not None and n != old
    if change:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if change:
            torch.set_num_threads(old)


def merge_gaussians(g: GaussianSet, cfg: MergeConfig | None = None) -> GaussianSet:
    """Fuse Gaussians describing the same surface (see the module docstring); [N] -> [M <= N] Gaussians.

    Runs on the CPU in float64 for the statistics; the result has the input's float dtype.
    """
    cfg = cfg or MergeConfig()
    with _torch_threads(cfg.torch_threads):
        return _merge_gaussians(g, cfg)


def _merge_gaussians(g: GaussianSet, cfg: MergeConfig) -> GaussianSet:
    device = g.means.device
    g = prune_gaussians(g.detach().to("cpu"), cfg)
    if len(g) == 0:
        return g.to(device)
    passthrough = None
    if not cfg.merge_queries:
        passthrough = g.index(g.view_index < 0)
        g = g.index(g.view_index >= 0)
    if len(g) > 0:
        fp = effective_footprint(g, cfg)
        lvl0 = base_levels(fp, cfg)
        rot = quat_wxyz_to_matrix(g.quats_wxyz)
        normals = thin_axes(g, rot)
        packed = _packed_moments(g, fp.double().numpy(), rot, normals)
        nbin = torch.argmax(normals.abs(), dim=-1).numpy()
        labels = _group_labels(g.means.double().numpy(), packed, lvl0.numpy(), nbin, g.view_index.numpy(), cfg)
        g = _fuse_groups(g, labels, packed)
    if passthrough is not None and len(passthrough) > 0:
        g = GaussianSet.cat([g, passthrough])
    return apply_budget(g, cfg.max_count).to(device)


# --- slow reference twin -----------------------------------------------------------------------


def merge_gaussians_reference(g: GaussianSet, cfg: MergeConfig | None = None) -> GaussianSet:
    """Plain-loop twin of :func:`merge_gaussians` (same algorithm, per-Gaussian Python loops); for tests."""
    cfg = cfg or MergeConfig()
    g = prune_gaussians(g.detach().to("cpu"), cfg)
    if len(g) == 0:
        return g
    passthrough = None
    if not cfg.merge_queries:
        passthrough = g.index(g.view_index < 0)
        g = g.index(g.view_index >= 0)
    n = len(g)
    if n > 0:
        means = g.means.double().numpy()
        covs = g.covariances().double().numpy()
        colors = g.colors_rgb.double().numpy()
        conf = g.confidence.double().numpy()
        w_all = np.maximum(conf, _EPS_W)
        scales = g.scales.double().numpy()
        fps = []
        for i in range(n):
            if g.footprint[i] > 0:
                fps.append(float(g.footprint[i]))
            else:
                s = sorted(np.abs(scales[i]), reverse=True)
                fps.append(max(cfg.query_footprint_factor * math.sqrt(s[0] * s[1]), 1e-9))
        lvl0 = [int(math.ceil(math.log2(cfg.cell_footprints * fp))) for fp in fps]
        med = sorted(lvl0)[(n - 1) // 2]  # torch.median: the lower middle value
        lvl0 = [min(max(lv, med - cfg.level_span), med + cfg.level_span) for lv in lvl0]
        rots = frames.quat_wxyz_to_matrix(g.quats_wxyz.double().numpy())
        normals = [rots[i][:, int(np.argmin(np.abs(scales[i])))] for i in range(n)]
        nbins = [int(np.argmax(np.abs(normals[i]))) for i in range(n)]
        max_sin2 = math.sin(math.radians(cfg.normal_coherence_deg)) ** 2
        group_of: dict[int, tuple] = {}
        d = cfg.max_coarsen_levels
        for level in range(max(lvl0) + d, min(lvl0) - 1, -1):
            cells: dict[tuple, list[int]] = {}
            for i in range(n):
                if i in group_of or not (lvl0[i] <= level <= lvl0[i] + d):
                    continue
                key = tuple(int(v) for v in np.floor(means[i] / (2.0**level)))
                key = key + ((nbins[i],) if cfg.split_by_normal else (-1,))
                cells.setdefault(key, []).append(i)

            def test(members: list[int]) -> tuple[bool, float, float]:
                """(passes on its own, thinnest-axis variance, mean footprint) of one group."""
                W = sum(w_all[i] for i in members)
                mean = sum(w_all[i] * means[i] for i in members) / W
                second = sum(w_all[i] * (covs[i] + np.outer(means[i], means[i])) for i in members) / W
                thin_var = max(np.linalg.eigvalsh(second - np.outer(mean, mean))[0], 0.0)
                c_mean = sum(w_all[i] * colors[i] for i in members) / W
                c_sq = sum(w_all[i] * colors[i] ** 2 for i in members) / W
                c_var = float(np.mean(np.maximum(c_sq - c_mean**2, 0.0)))
                fp_mean = sum(w_all[i] * fps[i] for i in members) / W
                nn = sum(w_all[i] * np.outer(normals[i], normals[i]) for i in members) / W
                coherent = 1.0 - np.linalg.eigvalsh(nn)[-1] <= max_sin2
                tol = max(cfg.planarity_tol, cfg.coherent_planarity_tol) if coherent else cfg.planarity_tol
                return thin_var <= (tol * fp_mean) ** 2 and c_var <= cfg.color_tol**2, thin_var, fp_mean

            for key, members in cells.items():
                ok, thin_var, fp_mean = test(members)
                if not ok and cfg.cross_view_planarity_tol > 0:
                    by_view: dict[int, list[int]] = {}
                    for i in members:
                        by_view.setdefault(max(int(g.view_index[i]), -1), []).append(i)
                    ok = (
                        len(by_view) > 1
                        and all(test(m)[0] for m in by_view.values())
                        and thin_var <= (cfg.cross_view_planarity_tol * fp_mean) ** 2
                    )
                for i in members:
                    if ok:
                        group_of[i] = (level, key, "ok")
                    elif lvl0[i] == level:
                        group_of[i] = (level, key[:3], "forced")
        groups: dict[tuple, list[int]] = {}
        for i in range(n):
            groups.setdefault(group_of[i], []).append(i)
        rows = []
        for members in groups.values():
            if len(members) == 1:
                rows.append(g.index(torch.tensor(members)))
                continue
            W = sum(w_all[i] for i in members)
            mean = sum(w_all[i] * means[i] for i in members) / W
            second = sum(w_all[i] * (covs[i] + np.outer(means[i], means[i])) for i in members) / W
            cov = second - np.outer(mean, mean)
            evals, evecs = np.linalg.eigh(0.5 * (cov + cov.T))
            if np.linalg.det(evecs) < 0:
                evecs = -evecs
            vis = [int(g.view_index[i]) for i in members if int(g.view_index[i]) >= 0]
            rows.append(
                GaussianSet(
                    means=torch.tensor(mean[None], dtype=g.means.dtype),
                    quats_wxyz=torch.tensor(frames.matrix_to_quat_wxyz(evecs)[None], dtype=g.means.dtype),
                    scales=torch.tensor(np.sqrt(np.maximum(evals, _MIN_SCALE**2))[None], dtype=g.means.dtype),
                    opacities=torch.tensor(
                        [np.clip(sum(w_all[i] * float(g.opacities[i]) for i in members) / W, 1e-6, 1 - 1e-6)],
                        dtype=g.means.dtype,
                    ),
                    colors_rgb=torch.tensor(
                        np.clip(sum(w_all[i] * colors[i] for i in members) / W, 0, 1)[None], dtype=g.means.dtype
                    ),
                    confidence=torch.tensor([sum(conf[i] for i in members)], dtype=g.confidence.dtype),
                    view_index=torch.tensor([min(vis) if vis else -1], dtype=torch.long),
                    footprint=torch.tensor(
                        [sum(w_all[i] * fps[i] for i in members) / W if vis else 0.0], dtype=g.footprint.dtype
                    ),
                )
            )
        g = GaussianSet.cat(rows)
    if passthrough is not None and len(passthrough) > 0:
        g = GaussianSet.cat([g, passthrough])
    return apply_budget(g, cfg.max_count)
