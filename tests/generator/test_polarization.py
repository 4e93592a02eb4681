"""Pure Stokes math of polysense.generator.polarization (no renderer)."""

from __future__ import annotations

import numpy as np
import pytest

from polysense.generator import polarization as pol


def _random_physical_stokes(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random valid Stokes vectors [..., 4]: S0 > 0, degree of polarization in [0, 1]."""
    s0 = rng.uniform(0.1, 2.0, size=shape)
    dop = rng.uniform(0.0, 1.0, size=shape)
    d = rng.normal(size=shape + (3,))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.concatenate([s0[..., None], (s0 * dop)[..., None] * d], axis=-1)


def test_fully_polarized_along_x_and_diagonals() -> None:
    s = np.array([[1.0, 1.0, 0.0, 0.0], [1.0, 0.0, 1.0, 0.0], [1.0, -1.0, 0.0, 0.0], [1.0, 0.0, -1.0, 0.0]])
    np.testing.assert_allclose(pol.dolp(s), 1.0)
    np.testing.assert_allclose(pol.aolp(s), np.radians([0.0, 45.0, 90.0, 135.0]), atol=1e-12)
    imgs = pol.polarizer_images(s)  # [4 angles, 4 vectors]
    # A polarizer aligned with the polarization passes all of it; crossed passes nothing.
    np.testing.assert_allclose(np.diag(imgs), 1.0)
    np.testing.assert_allclose(imgs[[2, 3, 0, 1], [0, 1, 2, 3]], 0.0, atol=1e-12)


def test_unpolarized_and_dark() -> None:
    s = np.array([[2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(pol.dolp(s), [0.0, 0.0])
    np.testing.assert_allclose(pol.polarizer_images(s)[:, 0], 1.0)


def test_aolp_range_and_docp(rng: np.random.Generator) -> None:
    s = _random_physical_stokes(rng, (500,))
    a = pol.aolp(s)
    assert np.all((a >= 0) & (a < np.pi))
    # AoLP is the polarizer angle of maximum transmission.
    best = pol.polarizer_intensity(s, a)
    for t in np.linspace(0, np.pi, 13):
        assert np.all(best >= pol.polarizer_intensity(s, t) - 1e-12)
    c = pol.docp(s)
    assert np.all(np.abs(c) <= 1.0)
    np.testing.assert_allclose(c, s[:, 3] / s[:, 0])
    with pytest.raises(ValueError, match="polarization.py"):
        pol.docp(s[:, :3])


def test_polarizer_images_match_mueller_reference(rng: np.random.Generator) -> None:
    for shape in [(7,), (5, 6), (4, 3, 3)]:
        s = _random_physical_stokes(rng, shape)
        np.testing.assert_allclose(pol.polarizer_images(s), pol.polarizer_images_reference(s), atol=1e-12)
        for k, deg in enumerate(pol.POLARIZER_ANGLES_DEG):
            np.testing.assert_allclose(pol.polarizer_images(s)[k], pol.polarizer_intensity(s, np.radians(deg)))


def test_four_angles_rebuild_stokes(rng: np.random.Generator) -> None:
    s = _random_physical_stokes(rng, (6, 5))
    imgs = pol.polarizer_images(s)
    fast = pol.stokes_from_polarizer_images(*imgs)
    np.testing.assert_allclose(fast, s[..., :3], atol=1e-12)
    np.testing.assert_allclose(pol.stokes_from_polarizer_images_reference(imgs), fast, atol=1e-10)
    with pytest.raises(ValueError, match="differ in shape"):
        pol.stokes_from_polarizer_images(imgs[0], imgs[1], imgs[2], imgs[3][:2])


def test_physical_validity(rng: np.random.Generator) -> None:
    s = _random_physical_stokes(rng, (100,))
    assert pol.is_physical(s).all()
    pol.check_physical(s)
    assert np.all(pol.dolp(s) <= 1.0)
    bad = s.copy()
    bad[17, 1] = 3.0 * bad[17, 0]
    assert not pol.is_physical(bad)[17]
    with pytest.raises(ValueError, match="1 unphysical"):
        pol.check_physical(bad)
    with pytest.raises(ValueError, match="last axis"):
        pol.dolp(np.zeros((3, 5)))


def test_luminance_of_stokes_is_linear(rng: np.random.Generator) -> None:
    s_rgb = np.stack([_random_physical_stokes(rng, (4,)) for _ in range(3)], axis=-2)  # [4, 3, 4]
    y = pol.stokes_luminance(s_rgb)
    w = np.asarray(pol.LUMINANCE_WEIGHTS_RGB)
    np.testing.assert_allclose(y, (w[None, :, None] * s_rgb).sum(axis=1))
    assert pol.is_physical(y).all()  # a positive combination of valid vectors stays valid
    # Polarizer images commute with the luminance weighting.
    np.testing.assert_allclose(pol.polarizer_images(y), np.einsum("c,kxc->kx", w, pol.polarizer_images(s_rgb)))
