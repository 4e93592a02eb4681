"""Stokes-vector math for polarization images: pure numpy, no renderer.

Array layout: the Stokes component is the **last** axis, ``stokes[..., k]`` = S_k for k = 0..2 (linear
only) or 0..3 (with circular S3). Leading axes are free (``[H, W, 4]``, ``[H, W, 3(rgb), 4]``, ...).

Angle convention (what :mod:`polysense.generator.mitsuba_render` writes, measured there): the reference
axis is image +x (to the right); S1 > 0 means polarized along image +x; angles grow **counter-clockwise
as seen in the image**, i.e. from image +x towards image *up* (OpenCV -y). S2 > 0 means polarized along
the diagonal from bottom-left to top-right of the image. The angle of linear polarization (AoLP) and the
polarizer angles theta use that same convention; AoLP lies in [0, pi).

Ideal linear polarizer at angle theta: I(theta) = 1/2 (S0 + S1 cos 2 theta + S2 sin 2 theta). A Sony
IMX250MZR-style sensor records theta = 0, 45, 90, 135 degrees, from which S0 = 1/2 sum I,
S1 = I0 - I90, S2 = I45 - I135.
"""

from __future__ import annotations

import numpy as np

#: Polarizer angles of a Sony IMX250MZR-style sensor, in degrees (same convention as AoLP).
POLARIZER_ANGLES_DEG: tuple[int, int, int, int] = (0, 45, 90, 135)

#: Rec. 709 / sRGB luminance weights for linear RGB.
LUMINANCE_WEIGHTS_RGB: tuple[float, float, float] = (0.2126, 0.7152, 0.0722)


def _check_stokes(stokes: np.ndarray, min_components: int = 3) -> np.ndarray:
    s = np.asarray(stokes, dtype=np.float64)
    if s.ndim < 1 or s.shape[-1] not in (3, 4) or s.shape[-1] < min_components:
        raise ValueError(
            f"polarization.py: Stokes arrays need the component on the last axis with "
            f"{min_components}..4 entries (S0, S1, S2[, S3]), got shape {s.shape}"
        )
    return s


def linear_polarized_intensity(stokes: np.ndarray) -> np.ndarray:
    """sqrt(S1^2 + S2^2): stokes [..., 3|4] -> [...]."""
    s = _check_stokes(stokes)
    return np.hypot(s[..., 1], s[..., 2])


def dolp(stokes: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Degree of linear polarization sqrt(S1^2+S2^2)/S0 in [0, 1]: stokes [..., 3|4] -> [...].

    0 where S0 <= eps (no light); clipped to [0, 1] (Monte-Carlo averages of valid Stokes vectors are
    valid, so clipping only removes float round-off)."""
    s = _check_stokes(stokes)
    s0 = s[..., 0]
    lin = np.hypot(s[..., 1], s[..., 2])
    out = np.divide(lin, s0, out=np.zeros_like(s0), where=s0 > eps)
    return np.clip(out, 0.0, 1.0)


def aolp(stokes: np.ndarray) -> np.ndarray:
    """Angle of linear polarization 1/2 atan2(S2, S1) wrapped to [0, pi) radians: [..., 3|4] -> [...].

    Measured from image +x towards image up (see the module docstring). Undefined (returned as whatever
    atan2 gives, 0 for S1 = S2 = 0) where the light is unpolarized."""
    s = _check_stokes(stokes)
    ang = 0.5 * np.arctan2(s[..., 2], s[..., 1])
    ang = np.mod(ang, np.pi)
    # mod can return exactly pi for tiny negative inputs through round-off
    return np.where(ang >= np.pi, 0.0, ang)


def docp(stokes: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Signed degree of circular polarization S3/S0 in [-1, 1]: stokes [..., 4] -> [...]."""
    s = _check_stokes(stokes, min_components=4)
    s0 = s[..., 0]
    out = np.divide(s[..., 3], s0, out=np.zeros_like(s0), where=s0 > eps)
    return np.clip(out, -1.0, 1.0)


def polarizer_intensity(stokes: np.ndarray, theta_rad: float) -> np.ndarray:
    """Intensity behind an ideal linear polarizer at ``theta_rad``: stokes [..., 3|4] -> [...]."""
    s = _check_stokes(stokes)
    return 0.5 * (s[..., 0] + s[..., 1] * np.cos(2.0 * theta_rad) + s[..., 2] * np.sin(2.0 * theta_rad))


def polarizer_images(stokes: np.ndarray) -> np.ndarray:
    """The four sensor images at 0/45/90/135 degrees: stokes [..., 3|4] -> [4, ...].

    Closed form of :func:`polarizer_intensity` at those angles (cos/sin are 0 or +-1)."""
    s = _check_stokes(stokes)
    s0, s1, s2 = s[..., 0], s[..., 1], s[..., 2]
    return 0.5 * np.stack([s0 + s1, s0 + s2, s0 - s1, s0 - s2])


def polarizer_images_reference(stokes: np.ndarray) -> np.ndarray:
    """Slow twin of :func:`polarizer_images`: Mueller matrix of an ideal polarizer, per pixel."""
    s = _check_stokes(stokes)
    s4 = np.zeros(s.shape[:-1] + (4,))
    s4[..., : s.shape[-1]] = s
    out = []
    for theta_deg in POLARIZER_ANGLES_DEG:
        t = np.radians(theta_deg)
        c, sn = np.cos(2 * t), np.sin(2 * t)
        mueller = 0.5 * np.array([[1, c, sn, 0], [c, c * c, c * sn, 0], [sn, c * sn, sn * sn, 0], [0, 0, 0, 0]])
        out.append(np.einsum("ij,...j->...i", mueller, s4)[..., 0])
    return np.stack(out)


def stokes_from_polarizer_images(i000: np.ndarray, i045: np.ndarray, i090: np.ndarray, i135: np.ndarray) -> np.ndarray:
    """Linear Stokes [..., 3] from the four polarizer images (each [...]): S0 = 1/2 sum, S1 = I0 - I90,
    S2 = I45 - I135."""
    imgs = [np.asarray(a, dtype=np.float64) for a in (i000, i045, i090, i135)]
    if len({a.shape for a in imgs}) != 1:
        raise ValueError(f"polarization.py: the four polarizer images differ in shape: {[a.shape for a in imgs]}")
    a0, a45, a90, a135 = imgs
    return np.stack([0.5 * (a0 + a45 + a90 + a135), a0 - a90, a45 - a135], axis=-1)


def stokes_from_polarizer_images_reference(images: np.ndarray) -> np.ndarray:
    """Slow twin: least-squares fit of I(theta) = 1/2 (S0 + S1 cos 2t + S2 sin 2t) to images [4, ...]."""
    images = np.asarray(images, dtype=np.float64)
    t = np.radians(np.asarray(POLARIZER_ANGLES_DEG, dtype=np.float64))
    design = 0.5 * np.stack([np.ones_like(t), np.cos(2 * t), np.sin(2 * t)], axis=1)  # [4, 3]
    flat = images.reshape(4, -1)
    coef, *_ = np.linalg.lstsq(design, flat, rcond=None)  # [3, N]
    return coef.T.reshape(images.shape[1:] + (3,))


def physical_excess(stokes: np.ndarray) -> np.ndarray:
    """sqrt(S1^2 + S2^2 + S3^2) - S0: <= 0 for a physically valid Stokes vector. [..., 3|4] -> [...]."""
    s = _check_stokes(stokes)
    return np.sqrt(np.sum(s[..., 1:] ** 2, axis=-1)) - s[..., 0]


def is_physical(stokes: np.ndarray, atol: float = 1e-6, rtol: float = 1e-4) -> np.ndarray:
    """Per-vector validity S0 >= |(S1, S2, S3)| (and S0 >= 0) within atol + rtol * S0: [...] bool."""
    s = _check_stokes(stokes)
    tol = atol + rtol * np.abs(s[..., 0])
    return (physical_excess(s) <= tol) & (s[..., 0] >= -tol)


def check_physical(stokes: np.ndarray, what: str = "Stokes image", atol: float = 1e-6, rtol: float = 1e-4) -> None:
    """Raise ValueError naming ``what`` and the worst vector when any Stokes vector is unphysical."""
    s = _check_stokes(stokes)
    ok = is_physical(s, atol=atol, rtol=rtol)
    if not np.all(ok):
        bad = np.argwhere(~ok)
        worst = tuple(bad[np.argmax(physical_excess(s)[~ok])])
        raise ValueError(
            f"polarization.py: {what} has {int((~ok).sum())} unphysical Stokes vectors "
            f"(S0 < |S1..S3|); worst at index {worst}: {s[worst].tolist()}"
        )


def stokes_luminance(stokes_rgb: np.ndarray) -> np.ndarray:
    """Luminance Stokes (Rec. 709 weights over the colour axis): [..., 3(rgb), K] -> [..., K].

    Stokes vectors of incoherent light add, so a weighted sum of the colour channels is the Stokes vector a
    monochrome polarization sensor with that spectral response would measure."""
    s = np.asarray(stokes_rgb, dtype=np.float64)
    if s.ndim < 2 or s.shape[-2] != 3:
        raise ValueError(f"polarization.py: stokes_rgb needs shape [..., 3(rgb), K], got {s.shape}")
    return np.einsum("c,...ck->...k", np.asarray(LUMINANCE_WEIGHTS_RGB), s)
