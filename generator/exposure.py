"""Exposure: the rule that keeps shading on bright objects, and the clipped-pixel measure it is judged by.

A foreground pixel is **clipped** when its 8-bit sRGB value is at least :data:`CLIP_LEVEL` (0.95) in all
three channels: white, with no shading left in it. The Cycles sensor renders linear radiance; with the
default exposure rule ("highlight_cap") it then multiplies every view of an object by one factor

    k = min(1, min over views v of  CLIP_LINEAR / q_v),

where ``q_v`` is the smallest per-pixel channel minimum that must fall below the clip level for at most
``max_clipped`` of view v's foreground to clip. Only **diffuse-lit** pixels count (at least half of their
luminance comes from Cycles' diffuse passes): a mirror image of a light in a metal,
glass or glossy coat is meant to be white, and would otherwise darken a metal object to black. An object
whose diffuse shading clips in no view (most procedural objects) keeps k = 1, unchanged; a bright untextured
mesh is darkened just enough. One factor for all views keeps the views photometrically consistent. Cycles is linear in emitted power, so scaling the image by k is
scaling every light and the ambient term by k (:meth:`polysense.generator.lights.LightRig.scaled`), which is
how the other sensors see the same exposure. ``docs/exposure.md`` measures this rule against the
alternatives (AgX / Filmic view transforms, a grey default albedo, light power scaled to the albedo).

Pure numpy; the Cycles adapter and the object pipeline call it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from polysense.core import image_io

#: Display (sRGB-encoded) value at and above which a channel counts as clipped.
CLIP_LEVEL = 0.95
#: A view with more than this fraction of clipped foreground pixels is reported in the run summary.
WARN_CLIPPED_FRACTION = 0.02


def srgb_to_linear(v: np.ndarray | float) -> np.ndarray:
    """Inverse sRGB OETF (IEC 61966-2-1) of display values in [0, 1], in float64."""
    return image_io.srgb_to_linear(v, np.float64)


#: Linear radiance whose sRGB encoding is :data:`CLIP_LEVEL` (≈ 0.888).
CLIP_LINEAR = float(srgb_to_linear(CLIP_LEVEL))


def clipped_mask(rgb_u8: np.ndarray) -> np.ndarray:
    """[H,W,3] uint8 sRGB -> [H,W] bool: every channel >= :data:`CLIP_LEVEL` (i.e. >= 243 of 255)."""
    rgb = np.asarray(rgb_u8)
    if rgb.ndim != 3 or rgb.shape[-1] < 3 or rgb.dtype != np.uint8:
        raise ValueError(f"exposure: expected [H,W,3+] uint8 RGB, got {rgb.shape} {rgb.dtype}")
    return (rgb[..., :3].astype(np.float64) / 255.0 >= CLIP_LEVEL).all(axis=-1)


def clipped_fraction(rgb_u8: np.ndarray, foreground: np.ndarray) -> float:
    """Fraction of ``foreground`` [H,W] pixels that are clipped in ``rgb_u8`` [H,W,3+]; 0 when none is foreground."""
    fg = np.asarray(foreground, dtype=bool)
    if fg.shape != np.asarray(rgb_u8).shape[:2]:
        raise ValueError(f"exposure: foreground {fg.shape} does not match the image {np.asarray(rgb_u8).shape[:2]}")
    n = int(fg.sum())
    return float(clipped_mask(rgb_u8)[fg].sum() / n) if n else 0.0


#: Rec. 709 luminance weights of linear RGB.
LUMINANCE_RGB = np.array([0.2126, 0.7152, 0.0722])


def diffuse_lit(combined_rgb: np.ndarray, diffuse_rgb: np.ndarray, foreground: np.ndarray) -> np.ndarray:
    """[H,W] bool: foreground pixels at least half of whose luminance is diffuse.

    combined_rgb, diffuse_rgb: [H,W,3] linear (both premultiplied or both straight); diffuse is Cycles'
    (Diffuse Direct + Diffuse Indirect) x Diffuse Color; foreground: [H,W] bool."""
    y_c = np.asarray(combined_rgb, dtype=np.float64)[..., :3] @ LUMINANCE_RGB
    y_d = np.asarray(diffuse_rgb, dtype=np.float64)[..., :3] @ LUMINANCE_RGB
    return np.asarray(foreground, dtype=bool) & (y_d >= 0.5 * y_c) & (y_c > 0.0)


def view_exposure_limit(
    straight_rgb: np.ndarray, foreground: np.ndarray, max_clipped: float, counted: np.ndarray | None = None
) -> float:
    """The largest factor k for which at most ``floor(max_clipped * n)`` of the view's n foreground pixels
    clip among the ``counted`` ones (default: all of the foreground; see :func:`diffuse_lit`).

    straight_rgb: [H,W,3] linear, straight-alpha (un-premultiplied) RGB; foreground, counted: [H,W] bool.
    Returns ``inf`` when no factor clips too many pixels (an empty or black view)."""
    if not 0.0 <= max_clipped < 1.0:
        raise ValueError(f"exposure: max_clipped must be in [0, 1), got {max_clipped}")
    fg = np.asarray(foreground, dtype=bool)
    rgb = np.asarray(straight_rgb, dtype=np.float64)
    if rgb.ndim != 3 or rgb.shape[-1] < 3 or fg.shape != rgb.shape[:2]:
        raise ValueError(f"exposure: expected [H,W,3] RGB and [H,W] foreground, got {rgb.shape} and {fg.shape}")
    use = fg if counted is None else fg & np.asarray(counted, dtype=bool)
    lowest = rgb[..., :3][use].min(axis=-1)
    lowest = lowest[np.isfinite(lowest)]
    allowed = int(np.floor(max_clipped * fg.sum()))
    if lowest.size <= allowed:
        return float("inf")
    # The (allowed+1)-th brightest pixel must end strictly below the clip level.
    q = float(np.partition(lowest, lowest.size - allowed - 1)[lowest.size - allowed - 1])
    return CLIP_LINEAR / q * (1.0 - 1e-6) if q > 0.0 else float("inf")


def highlight_cap_scale(
    straight_rgb_views: Sequence[np.ndarray], foregrounds: Sequence[np.ndarray], max_clipped: float
) -> float:
    """The exposure factor k in (0, 1] of the module docstring: min(1, every view's :func:`view_exposure_limit`).

    straight_rgb_views: per view [H,W,3] linear straight RGB; foregrounds: per view [H,W] bool."""
    if len(straight_rgb_views) != len(foregrounds):
        raise ValueError(f"exposure: {len(straight_rgb_views)} views but {len(foregrounds)} foregrounds")
    limits = [view_exposure_limit(rgb, fg, max_clipped) for rgb, fg in zip(straight_rgb_views, foregrounds)]
    return float(min([1.0, *limits]))


def straight_rgb_and_foreground(rgba_premult: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear premultiplied RGBA [H,W,4] -> (straight RGB [H,W,3], foreground [H,W] = coverage >= 0.5)."""
    rgba = np.asarray(rgba_premult, dtype=np.float64)
    alpha = np.clip(rgba[..., 3], 0.0, 1.0)
    fg = alpha >= 0.5
    straight = np.where(fg[..., None], rgba[..., :3] / np.maximum(alpha, 1e-6)[..., None], 0.0)
    return straight, fg
