"""Procedural lighting that needs no downloaded HDRI: a randomized three-point rig plus ambient.

Powers are in Blender's units (watts for point/area lights). Adapters for other renderers convert
(see their modules) so the scenes look alike: a Blender point light of P watts has radiant intensity
P / (4 pi) W/sr; an area light of P watts emits P / (pi * area) W/(m^2 sr) from its front side.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np


@dataclasses.dataclass(frozen=True)
class Light:
    """One light. ``position_world`` [3]; area lights face the origin; ``size_m`` is a square's side."""

    kind: Literal["point", "area"]
    position_world: tuple[float, float, float]
    color_rgb: tuple[float, float, float]
    power_w: float
    size_m: float = 0.0

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class LightRig:
    lights: tuple[Light, ...]
    ambient_rgb: tuple[float, float, float]
    """Uniform environment radiance (linear RGB); also what a transparent background hides."""

    def to_json(self) -> dict:
        return {"lights": [l.to_json() for l in self.lights], "ambient_rgb": list(self.ambient_rgb)}

    def scaled(self, factor: float) -> LightRig:
        """Every light's power and the ambient radiance times ``factor`` (an exposure change: images scale by it)."""
        f = float(factor)
        return LightRig(
            tuple(dataclasses.replace(l, power_w=l.power_w * f) for l in self.lights),
            tuple(float(a) * f for a in self.ambient_rgb),
        )


@dataclasses.dataclass(frozen=True)
class LightConfig:
    key_power_w: tuple[float, float] = (150.0, 400.0)
    fill_ratio: tuple[float, float] = (0.2, 0.5)
    rim_power_w: tuple[float, float] = (30.0, 120.0)
    ambient: tuple[float, float] = (0.1, 0.35)
    distance: tuple[float, float] = (2.5, 4.0)
    color_jitter: float = 0.08
    """Maximum per-channel deviation of a light's colour from white."""


def _tint(rng: np.random.Generator, jitter: float) -> tuple[float, float, float]:
    c = 1.0 + rng.uniform(-jitter, jitter, size=3)
    c = c / c.max()
    return tuple(float(x) for x in c)


def _eye(distance: float, elev_deg: float, azim_deg: float) -> tuple[float, float, float]:
    e, a = math.radians(elev_deg), math.radians(azim_deg)
    return (distance * math.cos(e) * math.cos(a), distance * math.cos(e) * math.sin(a), distance * math.sin(e))


def sample_light_rig(cfg: LightConfig, rng: np.random.Generator) -> LightRig:
    """Key light high on one side, fill opposite and lower, rim behind; random ambient level."""
    key_az = rng.uniform(0, 360)
    key = Light(
        "area",
        _eye(rng.uniform(*cfg.distance), rng.uniform(30, 70), key_az),
        _tint(rng, cfg.color_jitter),
        float(rng.uniform(*cfg.key_power_w)),
        size_m=float(rng.uniform(0.5, 1.5)),
    )
    fill = Light(
        "area",
        _eye(rng.uniform(*cfg.distance), rng.uniform(0, 30), key_az + rng.uniform(120, 240)),
        _tint(rng, cfg.color_jitter),
        key.power_w * float(rng.uniform(*cfg.fill_ratio)),
        size_m=float(rng.uniform(1.0, 2.0)),
    )
    rim = Light(
        "point",
        _eye(rng.uniform(*cfg.distance), rng.uniform(20, 60), key_az + 180 + rng.uniform(-30, 30)),
        _tint(rng, cfg.color_jitter),
        float(rng.uniform(*cfg.rim_power_w)),
    )
    a = float(rng.uniform(*cfg.ambient))
    return LightRig((key, fill, rim), (a, a, a))
