"""Material categories and procedural textures (no downloads).

Categories (recorded per part, so results can be sliced by them): textured_diffuse, textureless,
glossy_plastic, metal, glass. Textures are sRGB uint8 images made from seeded patterns.
"""

from __future__ import annotations

import numpy as np

from polysense.generator.asset import MATERIAL_CATEGORIES, Material

#: Sampling weights of the categories for procedural objects.
CATEGORY_WEIGHTS = {"textured_diffuse": 0.3, "textureless": 0.2, "glossy_plastic": 0.2, "metal": 0.15, "glass": 0.15}

_METAL_COLORS = [(0.91, 0.92, 0.92), (1.0, 0.78, 0.34), (0.95, 0.64, 0.54), (0.56, 0.57, 0.58), (0.97, 0.96, 0.91)]


def _random_color(rng: np.random.Generator) -> np.ndarray:
    """A saturated-enough linear RGB colour (HSV sampled, value kept away from black)."""
    h, s, v = rng.uniform(0, 1), rng.uniform(0.3, 0.9), rng.uniform(0.35, 0.95)
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return np.asarray(rgb) ** 2.2  # perceptual -> linear


def procedural_texture(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """An sRGB uint8 texture [size, size, 3]: checker, stripes, dots or smooth noise in two colours."""
    a, b = _random_color(rng) ** (1 / 2.2), _random_color(rng) ** (1 / 2.2)
    y, x = np.mgrid[0:size, 0:size] / size
    kind = rng.integers(4)
    freq = rng.uniform(3, 12)
    if kind == 0:
        t = ((np.floor(x * freq) + np.floor(y * freq)) % 2).astype(float)
    elif kind == 1:
        ang = rng.uniform(0, np.pi)
        t = (np.sin((x * np.cos(ang) + y * np.sin(ang)) * freq * 2 * np.pi) > 0).astype(float)
    elif kind == 2:
        cx, cy = (x * freq) % 1 - 0.5, (y * freq) % 1 - 0.5
        t = (cx**2 + cy**2 < rng.uniform(0.04, 0.2)).astype(float)
    else:
        t = np.zeros_like(x)
        for _ in range(4):
            k = rng.normal(size=2) * freq
            t += np.sin(2 * np.pi * (x * k[0] + y * k[1]) + rng.uniform(0, 6))
        t = (t - t.min()) / max(np.ptp(t), 1e-9)
    img = a[None, None] * (1 - t[..., None]) + b[None, None] * t[..., None]
    return np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)


def sample_material(rng: np.random.Generator, category: str | None = None) -> Material:
    """Draw a material of ``category`` (or a random category by :data:`CATEGORY_WEIGHTS`)."""
    if category is None:
        cats = list(CATEGORY_WEIGHTS)
        w = np.array([CATEGORY_WEIGHTS[c] for c in cats])
        category = cats[int(rng.choice(len(cats), p=w / w.sum()))]
    if category not in MATERIAL_CATEGORIES:
        raise ValueError(f"unknown material category {category!r}")
    color = tuple(float(c) for c in _random_color(rng))
    if category == "textured_diffuse":
        return Material(
            category,
            (1.0, 1.0, 1.0),
            roughness=float(rng.uniform(0.6, 0.95)),
            texture_rgb=procedural_texture(rng),
            name="textured_diffuse",
        )
    if category == "textureless":
        return Material(category, color, roughness=float(rng.uniform(0.5, 0.95)), name="textureless")
    if category == "glossy_plastic":
        return Material(category, color, roughness=float(rng.uniform(0.03, 0.25)), ior=1.5, name="glossy_plastic")
    if category == "metal":
        metal = _METAL_COLORS[int(rng.integers(len(_METAL_COLORS)))]
        return Material(category, metal, roughness=float(rng.uniform(0.05, 0.35)), metallic=1.0, name="metal")
    return Material(
        "glass",
        (0.95, 0.97, 1.0),
        roughness=float(rng.uniform(0.0, 0.05)),
        ior=float(rng.uniform(1.45, 1.52)),
        transmission=1.0,
        name="glass",
    )
