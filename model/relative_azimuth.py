"""Relative camera azimuth between views of an object: a learned two-view classifier and its synchronization.

Test-time registration (model/reconstruction/view_alignment.py) cannot tell the relative rotation of two views from the
predicted geometry alone (docs/model_training.md: at the ground-truth pose its objective is often worse than
at a wrong one). With the rotation given, the capture's look-at prior and a 1-D distance search recover most
of what ground-truth poses give. This module supplies that rotation for object-centric orbit captures
(world +Z up, cameras looking at the object, zero roll: the generator's samplers, Objaverse-style renders):

* :class:`AzimuthPairNet` reads two object-centred crops stacked as 6 channels and predicts the azimuth
  difference ``az_j - az_i`` in ``bins`` classes (15 deg) and both views' ``sin(elevation)``.
* :func:`pair_log_probs` runs it on every ordered pair of views, averaging the swapped and the mirrored pair
  (both negate the azimuth difference).
* :func:`synchronize` picks the azimuths of all views jointly (view 0 at 0) maximizing the summed pair
  log-probabilities: exact enumeration for up to 4 views (:func:`synchronize_exhaustive`, also the reference
  twin of the search), coordinate ascent from several starts beyond.
* :func:`rotation_hypotheses` turns a view's best azimuth bins and the elevations into ``cam0_from_cam``
  rotations (OpenCV axes) for the registration's look-at search.

Crops: the foreground box comes from the background difference of the grey-composited input (no mask is
needed); the crop is a square of ``margin`` x the box's side, resampled to ``crop_px``. Training
(model/train_azimuth.py) jitters margin and centre. Pure torch / numpy; weights load with safetensors only.

Opt-in: no classifier is shipped. The one trained on the CPU here (docs/model_training.md, "A relative-azimuth
classifier in the registration") is right within 15 deg for about a third of the views, too few to make views
pay off; ``Reconstructor(azimuth_checkpoint=...)`` / ``polysense reconstruct --azimuth-checkpoint`` /
``polysense eval --azimuth-checkpoint`` use one trained with ``polysense train-azimuth`` (a GPU run's job).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from polysense.core import frames


@dataclasses.dataclass(frozen=True)
class AzimuthConfig:
    bins: int = 24
    """Azimuth-difference classes over 360 deg."""
    width: int = 48
    """Channels of the first convolution block (then 2x, 4x, 4x)."""
    crop_px: int = 48
    """Side of the object-centred crop the network reads."""
    source_px: int = 64
    """Inputs are box-resized to this square before cropping (the crop's source detail)."""
    margin: float = 1.25
    """Crop side / foreground box side at inference (training draws 1.1-1.4)."""
    fg_threshold: float = 0.04
    """Background-difference threshold of the crop box (grey-composited input, values in [0, 1])."""


class AzimuthPairNet(nn.Module):
    """Early-fusion CNN: [N, 6, S, S] (two crops in [-0.5, 0.5]) -> (azimuth logits [N, bins], sin el [N, 2])."""

    def __init__(self, cfg: AzimuthConfig = AzimuthConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.width

        def block(i: int, o: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(i, o, 3, 2, 1),
                nn.GroupNorm(8, o),
                nn.GELU(),
                nn.Conv2d(o, o, 3, 1, 1),
                nn.GroupNorm(8, o),
                nn.GELU(),
            )

        self.net = nn.Sequential(
            block(6, c),
            block(c, 2 * c),
            block(2 * c, 4 * c),
            block(4 * c, 4 * c),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
        )
        self.head = nn.Sequential(nn.Linear(4 * c, 256), nn.GELU(), nn.Linear(256, cfg.bins + 2))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        y = self.head(self.net(x))
        return y[:, : self.cfg.bins], torch.tanh(y[:, self.cfg.bins :])


def foreground_box(mask: np.ndarray) -> np.ndarray:
    """(centre x, centre y, half side) [3] of a square [S, S] mask's foreground bounding box, in the [-1, 1]
    image coordinates of ``F.affine_grid``; the whole image when the mask is empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return np.array([0.0, 0.0, 1.0], np.float32)
    n = mask.shape[0]
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    return np.array([(x0 + x1) / n - 1, (y0 + y1) / n - 1, max(x1 - x0, y1 - y0) / n], np.float32)


def foreground_boxes(rgb: Tensor, cfg: AzimuthConfig) -> np.ndarray:
    """[N, 3] crop boxes of grey-composited images rgb [N, 3, S, S] from their background difference."""
    from polysense.model.network import background_difference

    fg = (background_difference(rgb)[:, 0] > cfg.fg_threshold).cpu().numpy()
    return np.stack([foreground_box(m) for m in fg])


def object_crops(rgb: Tensor, boxes: Tensor, size: int, margin: Tensor, shift: Tensor | None = None) -> Tensor:
    """[N, 3, size, size] crops of rgb [N, 3, S, S]: squares of ``margin`` [N] x the box's side about its
    centre (+ ``shift`` [N, 2] in [-1, 1] coordinates), bilinear, the border colour beyond the image."""
    half = (boxes[:, 2] * margin).clamp(min=0.15)
    centre = boxes[:, :2] + (0.0 if shift is None else shift)
    theta = torch.zeros(len(rgb), 2, 3, dtype=rgb.dtype)
    theta[:, 0, 0] = theta[:, 1, 1] = half
    theta[:, :, 2] = centre
    grid = F.affine_grid(theta, (len(rgb), 3, size, size), align_corners=False)
    return F.grid_sample(rgb, grid, mode="bilinear", padding_mode="border", align_corners=False)


def symmetric_log_probs(model: AzimuthPairNet, x: Tensor) -> tuple[Tensor, Tensor]:
    """Azimuth log-probabilities [N, bins] of pairs x [N, 6, S, S] averaged over (a, b), (b, a) and both
    mirrored (the swap and the mirror negate the difference), and the averaged sin elevations [N, 2]."""
    bins = model.cfg.bins
    neg = (-torch.arange(bins)) % bins
    a, b = x[:, :3], x[:, 3:]
    outs = [model(torch.cat(p, 1)) for p in ((a, b), (b, a), (a.flip(-1), b.flip(-1)), (b.flip(-1), a.flip(-1)))]
    lp = [F.log_softmax(o[0], 1) for o in outs]
    logp = (lp[0] + lp[1][:, neg] + lp[2][:, neg] + lp[3]) / 4
    sin_el = (outs[0][1] + outs[1][1].flip(1) + outs[2][1] + outs[3][1].flip(1)) / 4
    return logp, sin_el


def pair_log_probs(model: AzimuthPairNet, rgb: Tensor, batch: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Every ordered pair of views rgb [V, 3, S, S] (grey-composited, [0, 1], S = cfg.source_px):
    logp [V, V, bins] with logp[i, j, b] = log p(az_j - az_i in bin b), and sin_el [V, V, 2] (views i, j).
    The diagonal is zero."""
    cfg = model.cfg
    v = len(rgb)
    boxes = torch.from_numpy(foreground_boxes(rgb, cfg))
    crops = object_crops(rgb, boxes, cfg.crop_px, torch.full((v,), cfg.margin)) - 0.5
    pairs = np.array([(i, j) for i in range(v) for j in range(v) if i != j]).reshape(-1, 2)
    logp, sin_el = np.zeros((v, v, cfg.bins)), np.zeros((v, v, 2))
    with torch.inference_mode():
        for s in range(0, len(pairs), batch):
            p = pairs[s : s + batch]
            lp, se = symmetric_log_probs(model, torch.cat([crops[p[:, 0]], crops[p[:, 1]]], 1))
            logp[p[:, 0], p[:, 1]], sin_el[p[:, 0], p[:, 1]] = lp.double().numpy(), se.double().numpy()
    return logp, sin_el


def total_log_prob(logp: np.ndarray, a: np.ndarray) -> float:
    """sum over ordered pairs i != j of logp[i, j, (a_j - a_i) mod bins]."""
    v, bins = len(a), logp.shape[-1]
    i, j = np.nonzero(~np.eye(v, dtype=bool))
    return float(logp[i, j, (a[j] - a[i]) % bins].sum())


def conditional_scores(logp: np.ndarray, a: np.ndarray, k: int) -> np.ndarray:
    """[bins]: the pair log-probabilities involving view k as a function of its bin, the others held at a."""
    bins = logp.shape[-1]
    b = np.arange(bins)
    return sum(logp[i, k, (b - a[i]) % bins] + logp[k, i, (a[i] - b) % bins] for i in range(len(a)) if i != k)


def synchronize_exhaustive(logp: np.ndarray) -> np.ndarray:
    """The exact maximizer of :func:`total_log_prob` with a_0 = 0, by enumeration (bins^(V-1) candidates)."""
    v, bins = logp.shape[0], logp.shape[-1]
    best, best_s = np.zeros(v, np.int64), -np.inf
    for rest in itertools.product(range(bins), repeat=v - 1):
        a = np.array((0,) + rest)
        s = total_log_prob(logp, a)
        if s > best_s:
            best, best_s = a, s
    return best


def synchronize(
    logp: np.ndarray, rng: np.random.Generator | None = None, starts: int = 32, max_sweeps: int = 20
) -> np.ndarray:
    """Azimuth bins a [V] (a_0 = 0) of all views jointly: for V <= 4 exact (vectorized enumeration), else
    coordinate ascent over one view at a time, started from the direct readings a_j = argmax logp[0, j] and
    from ``starts - 1`` random assignments; the best total wins."""
    v, bins = logp.shape[0], logp.shape[-1]
    if v == 1:
        return np.zeros(1, np.int64)
    if v <= 4:
        grids = np.stack(np.meshgrid(*[np.arange(bins)] * (v - 1), indexing="ij"), -1).reshape(-1, v - 1)
        a = np.concatenate([np.zeros((len(grids), 1), np.int64), grids], 1)
        i, j = np.nonzero(~np.eye(v, dtype=bool))
        tot = logp[i, j, (a[:, j] - a[:, i]) % bins].sum(1)
        return a[int(np.argmax(tot))]
    rng = rng or np.random.default_rng(0)
    best, best_s = None, -np.inf
    for s in range(starts):
        a = logp[0].argmax(1) if s == 0 else np.concatenate([[0], rng.integers(0, bins, v - 1)])
        a[0] = 0
        for _ in range(max_sweeps):
            old = a.copy()
            for k in range(1, v):
                a[k] = int(np.argmax(conditional_scores(logp, a, k)))
            if (a == old).all():
                break
        tot = total_log_prob(logp, a)
        if tot > best_s:
            best, best_s = a.copy(), tot
    return best


def view_elevations(sin_el: np.ndarray) -> np.ndarray:
    """[V] elevation (rad) of each view: its sin elevation averaged over every pair it is in."""
    v = len(sin_el)
    if v == 1:
        return np.zeros(1)
    off = ~np.eye(v, dtype=bool)
    s = np.array([np.concatenate([sin_el[off[:, k], k, 1], sin_el[k, off[k], 0]]).mean() for k in range(v)])
    return np.arcsin(np.clip(s, -1.0, 1.0))


def rotation_hypotheses(
    azimuth_bins: np.ndarray,
    elevation_0: float,
    elevation_k: float,
    bins: int = 24,
    azimuth_offsets_deg: tuple[float, ...] = (-5.0, 0.0, 5.0),
    elevation_offsets_deg: tuple[float, ...] = (-10.0, 0.0, 10.0),
) -> list[np.ndarray]:
    """cam0_from_cam_k rotations [3, 3] of orbit views (look-at, zero roll) whose azimuth difference is one of
    ``azimuth_bins`` (+ the offsets) and whose elevations are the given ones (+ the offsets, each view)."""
    out = []
    for b in azimuth_bins:
        for daz in np.radians(b * 360.0 / bins + np.asarray(azimuth_offsets_deg)):
            for d0 in np.radians(elevation_offsets_deg):
                world_from_cam0 = frames.look_at_world_from_cam_cv(
                    frames.orbit_eye_world(1.0, elevation_0 + d0, 0.0), np.zeros(3)
                )
                cam0_from_world = frames.invert_rigid(world_from_cam0)
                for dk in np.radians(elevation_offsets_deg):
                    world_from_cam = frames.look_at_world_from_cam_cv(
                        frames.orbit_eye_world(1.0, elevation_k + dk, daz), np.zeros(3)
                    )
                    out.append((cam0_from_world @ world_from_cam)[:3, :3])
    return out


def view_hypotheses(
    logp: np.ndarray, sin_el: np.ndarray, top_bins: int = 2, rng: np.random.Generator | None = None
) -> list[list[np.ndarray]]:
    """Per view k >= 1: the rotations of its ``top_bins`` best bins given the synchronized others (index 0:
    an empty list)."""
    a = synchronize(logp, rng)
    el = view_elevations(sin_el)
    out: list[list[np.ndarray]] = [[]]
    for k in range(1, len(a)):
        top = np.argsort(-conditional_scores(logp, a, k), kind="stable")[:top_bins]
        out.append(rotation_hypotheses(top, float(el[0]), float(el[k]), logp.shape[-1]))
    return out


def save_azimuth_model(path: str | os.PathLike, model: AzimuthPairNet, meta: dict | None = None) -> Path:
    """``path`` (.safetensors weights) and the JSON beside it ({"azimuth_config": ..., "meta": ...})."""
    from polysense.model.checkpoint import _atomic_save_safetensors, _atomic_write_json, config_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_save_safetensors(model.state_dict(), path)
    _atomic_write_json(config_path(path), {"azimuth_config": dataclasses.asdict(model.cfg), "meta": meta or {}})
    return path


def load_azimuth_model(path: str | os.PathLike) -> AzimuthPairNet:
    """The classifier from ``path`` (safetensors) and its JSON; a clear error naming the file otherwise."""
    from polysense.model.checkpoint import config_path, read_safetensors

    path = Path(path)
    try:
        cfg_json = json.loads(config_path(path).read_text())["azimuth_config"]
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{config_path(path)}: not an azimuth classifier config ({e})") from None
    names = {f.name for f in dataclasses.fields(AzimuthConfig)}
    model = AzimuthPairNet(AzimuthConfig(**{k: v for k, v in cfg_json.items() if k in names}))
    state = read_safetensors(path)
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise ValueError(f"{path}: weights do not match the azimuth classifier ({e})") from None
    return model.eval()
