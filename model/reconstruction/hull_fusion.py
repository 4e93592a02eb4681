"""Known-pose fusion: move every view's predicted surface into the visual hull of the other views' silhouettes.

With known poses the silhouettes bound the object: along a pixel ray of view i, the surface that pixel sees
lies inside the visual hull of the other views' predicted masks, at a distance between the ray's *entry* into
that hull and its first *exit*. The network's per-pixel depth is good in relief (concavities, which no
silhouette sees) but has errors of ~0.13 object units (docs/model_training.md); the hull is exact on the
silhouette rim and tightens with every added view. Fusion keeps the better of the two per pixel:

* ``clip``: distance = clip(predicted, entry, exit). A prediction in front of the hull is pulled back onto it,
  one behind the hull's far side forward onto it; inside, the network's relief stands.
* ``entry``: distance = entry, the hull surface itself (a visual hull sampled at the views' pixels).
* ``max``: distance = max(predicted, entry); only the near bound.
* ``blend`` (default): entry + w (clip - entry) with w = min(1, ``blend_views`` / (V - 1)) for V voting views:
  the hull tightens with views, so the network's relief counts less the more silhouettes bound the ray
  (``clip`` at 2 views, half way at 3, a third at 4, 0.14 at 8).

The masks are taken at ``mask_upsample`` x the network's resolution (its foreground probability resampled
bilinearly, then thresholded), which places the silhouette rims to a fraction of a network pixel. The defaults
(``blend_views`` 1, ``mask_upsample`` 2; note 0020) against the earlier 2 and 1, on data/eval with ground-truth
poses, strict F@0.05 at 2 / 4 / 8 views +0.006 / +0.002 / +0.003, F@0.02 +0.004 / +0.008 / +0.033 (± 0.011 at 8);
``blend_views`` 1 alone gives +0.024 of the 8-view F@0.02.

A Gaussian whose ray never enters the hull is dropped, as is a query Gaussian outside it. Chosen on data/eval
with ground-truth poses (``docs/probes/hull_fusion_modes.py``; 27 objects for the first three rows, the first 9
for the rest, docs/probes/hull_fusion_modes_eval9.md), strict F@0.05 at 2 / 4 / 8 views: silhouette carving
(release 0.1) 0.576 / 0.590 / 0.607, clip 0.596 / 0.713 / 0.771, entry 0.498 / 0.673 / 0.864. At 4 / 8 views on
the 9: clip 0.685 / 0.756, entry 0.706 / 0.857, blend 0.723 / 0.859; the visual hull of the exact masks at
the dataset's 128 px 0.728 / 0.878, at the network's 64 px 0.709 / 0.868. Masks at twice the network's
resolution changed F@0.05 by at most 0.007.

Conventions: points in the output (reference) camera frame, ``cam0_from_cam`` [V,4,4] OpenCV axes, ``K_px``
[V,3,3] on the masks' pixel grid, masks ``fg`` [V,H,W] bool. numpy only.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from polysense.core import frames
from polysense.model.reconstruction.silhouette import inside_silhouette_many

FusionMode = Literal["clip", "entry", "max", "blend"]


@dataclasses.dataclass(frozen=True)
class HullFusionConfig:
    """How each pixel ray is searched for its interval inside the visual hull."""

    mode: FusionMode = "blend"
    """clip: clip(predicted, entry, exit); entry: the hull surface; max: max(predicted, entry); blend: see above."""
    blend_views: float = 1.0
    """``blend``: the weight of the network's distance is min(1, blend_views / (V - 1))."""
    mask_upsample: int = 2
    """Masks at this multiple of the network's resolution (:func:`fusion_masks`)."""
    samples: int = 48
    """Samples per ray between ``near_frac`` and ``far_frac`` x the predicted distance (then bisection)."""
    near_frac: float = 0.5
    far_frac: float = 1.6
    refine_steps: int = 5
    """Bisection steps on the entry and the exit (each halves the sample spacing)."""


def fusion_masks(
    fg_prob: np.ndarray, K_px: np.ndarray, cfg: HullFusionConfig = HullFusionConfig(), threshold: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Masks [V, uH, uW] bool and their intrinsics [V,3,3] from foreground probabilities [V,H,W] on the grid of
    ``K_px``, resampled ``cfg.mask_upsample`` times finer (bilinear, pixel centres at +0.5) and thresholded."""
    u = int(cfg.mask_upsample)
    if u <= 1 or len(fg_prob) == 0:  # no view votes: nothing to resample
        return np.asarray(fg_prob) > threshold, np.asarray(K_px, np.float64)
    from scipy import ndimage

    prob = np.stack(
        [ndimage.zoom(np.asarray(p, np.float64), u, order=1, mode="nearest", grid_mode=True) for p in fg_prob]
    )
    return prob > threshold, np.diag([u, u, 1.0]) @ np.asarray(K_px, np.float64)


def _inside_all(
    points: np.ndarray, cam_from_cam0: np.ndarray, K_px: np.ndarray, fg: np.ndarray, own_view: np.ndarray
) -> np.ndarray:
    """Bool [...]: the points (reference frame) land on foreground in every view but their own. Beyond a view's
    image a point takes its nearest border pixel (``replicate_edges``), so an object the frame cuts is not carved
    where the frame cut it, while the frame's background edges still bound the hull.

    points [R, S, 3] for R rays with S samples each; own_view [R] (-1: no own view, e.g. a query Gaussian)."""
    R, S, _ = points.shape
    flat = points.reshape(-1, 3)
    inside = np.ones(R * S, bool)
    own = np.repeat(own_view, S)
    for k in range(len(fg)):
        on = inside_silhouette_many(flat, cam_from_cam0[k : k + 1], K_px[k], fg[k], replicate_edges=True)[0]
        inside &= on | (own == k)
    return inside.reshape(R, S)


def ray_hull_interval(
    origins: np.ndarray,
    dirs: np.ndarray,
    t_lo: np.ndarray,
    t_hi: np.ndarray,
    cam0_from_cam: np.ndarray,
    K_px: np.ndarray,
    fg: np.ndarray,
    own_view: np.ndarray,
    cfg: HullFusionConfig = HullFusionConfig(),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First interval of each ray inside the visual hull of the masks (its own view excluded).

    origins, dirs [R,3] (unit dirs, reference frame), search range t_lo..t_hi [R]. Returns (entry [R],
    exit [R], hit [R] bool); entry/exit are distances along the ray, NaN where the ray misses the hull."""
    cam_from_cam0 = np.stack([frames.invert_rigid(T) for T in np.asarray(cam0_from_cam, np.float64)])
    s = np.linspace(0.0, 1.0, cfg.samples)
    t = t_lo[:, None] + (t_hi - t_lo)[:, None] * s[None]  # [R, S]
    inside = _inside_all(origins[:, None] + t[..., None] * dirs[:, None], cam_from_cam0, K_px, fg, own_view)
    hit = inside.any(1)
    first = np.argmax(inside, axis=1)  # first inside sample (0 where none)
    after = inside & (np.arange(cfg.samples)[None] >= first[:, None])
    # first outside sample after the entry (S where the ray stays inside to the end of the range)
    gone = (~after) & (np.arange(cfg.samples)[None] > first[:, None])
    last_in = np.where(gone.any(1), np.argmax(gone, axis=1) - 1, cfg.samples - 1)
    rows = np.arange(len(t))
    step = (t_hi - t_lo) / max(cfg.samples - 1, 1)

    def bisect(t_out: np.ndarray, t_in: np.ndarray) -> np.ndarray:
        """Refine a boundary between an outside and an inside distance per ray."""
        for _ in range(cfg.refine_steps):
            mid = 0.5 * (t_out + t_in)
            ok = _inside_all((origins + mid[:, None] * dirs)[:, None], cam_from_cam0, K_px, fg, own_view)[:, 0]
            t_in, t_out = np.where(ok, mid, t_in), np.where(ok, t_out, mid)
        return t_in

    t_entry = t[rows, first]
    entry = np.where(first > 0, bisect(t_entry - step, t_entry), t_entry)
    t_exit = t[rows, last_in]
    exit_ = np.where(last_in < cfg.samples - 1, bisect(t_exit + step, t_exit), t_exit)
    return np.where(hit, entry, np.nan), np.where(hit, exit_, np.nan), hit


def fuse_into_hull(
    means_cam0: np.ndarray,
    source_view: np.ndarray,
    cam0_from_cam: np.ndarray,
    K_px: np.ndarray,
    fg: np.ndarray,
    cfg: HullFusionConfig = HullFusionConfig(),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Moved Gaussian centres [N,3], keep [N] bool and each centre's new / old distance to its camera [N]
    (1 where unmoved; a pixel Gaussian's footprint and scales grow with it).

    means_cam0 [N,3] reference frame; source_view [N]: the view whose pixel made the Gaussian (index into the
    V views of ``cam0_from_cam`` / ``fg``), -1 for query Gaussians (kept where inside the hull of all views,
    never moved), or < -1 for Gaussians of views that do not vote (kept unchanged)."""
    means = np.asarray(means_cam0, np.float64)
    src = np.asarray(source_view)
    out = means.copy()
    keep = np.ones(len(means), bool)
    ratio = np.ones(len(means))
    if len(fg) < 2 or not len(means):  # one silhouette alone bounds nothing beyond its own pixels
        return out, keep, ratio
    cam_from_cam0 = np.stack([frames.invert_rigid(T) for T in np.asarray(cam0_from_cam, np.float64)])
    queries = src == -1
    if queries.any():
        keep[queries] = _inside_all(means[queries][:, None], cam_from_cam0, K_px, fg, np.full(queries.sum(), -1))[:, 0]
    pix = np.flatnonzero(src >= 0)
    if not len(pix):
        return out, keep, ratio
    origins = np.asarray(cam0_from_cam, np.float64)[src[pix], :3, 3]
    ray = means[pix] - origins
    t_pred = np.linalg.norm(ray, axis=1)
    dirs = ray / np.maximum(t_pred, 1e-12)[:, None]
    entry, exit_, hit = ray_hull_interval(
        origins, dirs, cfg.near_frac * t_pred, cfg.far_frac * t_pred, cam0_from_cam, K_px, fg, src[pix], cfg
    )
    if cfg.mode == "clip":
        t_new = np.clip(t_pred, entry, exit_)
    elif cfg.mode == "entry":
        t_new = entry
    elif cfg.mode == "max":
        t_new = np.maximum(t_pred, entry)
    elif cfg.mode == "blend":
        w = min(1.0, cfg.blend_views / max(len(fg) - 1, 1))
        t_new = entry + w * (np.clip(t_pred, entry, exit_) - entry)
    else:
        raise ValueError(f"hull_fusion: unknown mode {cfg.mode!r} (clip, entry, max or blend)")
    out[pix[hit]] = origins[hit] + t_new[hit, None] * dirs[hit]
    ratio[pix[hit]] = t_new[hit] / np.maximum(t_pred[hit], 1e-12)
    keep[pix[~hit]] = False
    return out, keep, ratio


def ray_hull_interval_reference(
    origins: np.ndarray,
    dirs: np.ndarray,
    t_lo: np.ndarray,
    t_hi: np.ndarray,
    cam0_from_cam: np.ndarray,
    K_px: np.ndarray,
    fg: np.ndarray,
    own_view: np.ndarray,
    samples: int = 4000,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slow twin of :func:`ray_hull_interval`: one ray at a time, a dense scan, explicit matrix inverses."""
    entry, exit_, hit = np.full(len(origins), np.nan), np.full(len(origins), np.nan), np.zeros(len(origins), bool)
    for r in range(len(origins)):
        ts = np.linspace(t_lo[r], t_hi[r], samples)
        pts = origins[r] + ts[:, None] * dirs[r]
        inside = np.ones(samples, bool)
        for k in range(len(fg)):
            if k == own_view[r]:
                continue
            q = (np.linalg.inv(cam0_from_cam[k]) @ np.c_[pts, np.ones(samples)].T).T[:, :3]
            z = q[:, 2]
            col = np.floor(K_px[k][0, 0] * q[:, 0] / np.where(z > 1e-9, z, 1) + K_px[k][0, 2]).astype(int)
            row = np.floor(K_px[k][1, 1] * q[:, 1] / np.where(z > 1e-9, z, 1) + K_px[k][1, 2]).astype(int)
            H, W = fg[k].shape
            col, row = np.clip(col, 0, W - 1), np.clip(row, 0, H - 1)  # beyond the frame: the nearest border pixel
            on = np.zeros(samples, bool)
            ok = z > 1e-9
            on[ok] = fg[k][row[ok], col[ok]]
            inside &= on
        if inside.any():
            i0 = int(np.argmax(inside))
            rest = np.flatnonzero(~inside[i0:])
            i1 = i0 + (int(rest[0]) - 1 if len(rest) else samples - 1 - i0)
            entry[r], exit_[r], hit[r] = ts[i0], ts[i1], True
    return entry, exit_, hit
