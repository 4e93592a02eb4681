"""Pinhole cameras and orbit samplers (random shell, fixed-elevation rings, low-discrepancy sphere).

All cameras look at the origin (the normalized object's centre) with world +Z as "up".
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np

from polysense.core import frames


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera. K_px: [3,3] pixels; world_from_cam: [4,4] OpenCV axes."""

    K_px: np.ndarray
    world_from_cam: np.ndarray
    width: int
    height: int

    def to_json(self) -> dict:
        return {
            "K": np.asarray(self.K_px, dtype=float).tolist(),
            "world_from_cam": np.asarray(self.world_from_cam, dtype=float).tolist(),
            "width": int(self.width),
            "height": int(self.height),
        }

    @classmethod
    def from_json(cls, d: dict) -> Camera:
        return cls(np.asarray(d["K"], float), np.asarray(d["world_from_cam"], float), int(d["width"]), int(d["height"]))

    @property
    def cam_from_world(self) -> np.ndarray:
        return frames.invert_rigid(self.world_from_cam)


SamplerName = Literal["shell", "rings", "sphere"]


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """How views are placed around the object."""

    sampler: SamplerName = "shell"
    """shell: random radius/elevation/azimuth (Zero123 / Objaverse-XL); rings: fixed elevations, even
    azimuths (SyncDreamer); sphere: Hammersley low-discrepancy directions (TRELLIS)."""
    views: int = 8
    """Number of views (``polysense generate`` sets it from ``--views``)."""
    width: int = 256
    """Image width in pixels (``polysense generate`` sets it from ``--resolution``)."""
    height: int = 256
    """Image height in pixels (``polysense generate`` sets it from ``--resolution``)."""
    fov_x_deg: float = 49.1
    """Horizontal field of view; 49.1 deg is a 35 mm lens on a 32 mm sensor (Objaverse renders)."""
    radius_min: float = 1.5
    radius_max: float = 2.2
    elevation_min_deg: float = -10.0
    elevation_max_deg: float = 40.0
    ring_elevations_deg: tuple[float, ...] = (30.0,)
    """Elevations used by the rings sampler; views are split evenly across them."""


def hammersley_directions(n: int) -> np.ndarray:
    """n unit vectors [n,3] on the sphere from the Hammersley sequence (deterministic)."""
    i = np.arange(n)
    bits = i.astype(np.uint32)
    bits = ((bits << 16) | (bits >> 16)) & 0xFFFFFFFF
    bits = ((bits & 0x55555555) << 1) | ((bits & 0xAAAAAAAA) >> 1)
    bits = ((bits & 0x33333333) << 2) | ((bits & 0xCCCCCCCC) >> 2)
    bits = ((bits & 0x0F0F0F0F) << 4) | ((bits & 0xF0F0F0F0) >> 4)
    bits = ((bits & 0x00FF00FF) << 8) | ((bits & 0xFF00FF00) >> 8)
    radical = bits.astype(np.float64) / 2.0**32
    u = (i + 0.5) / n
    z = 1.0 - 2.0 * u
    phi = 2.0 * np.pi * radical
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def sample_cameras(cfg: CameraConfig, rng: np.random.Generator) -> list[Camera]:
    """Place ``cfg.views`` cameras around the origin."""
    if cfg.views < 1:
        raise ValueError("views must be >= 1")
    K = frames.K_from_fov(math.radians(cfg.fov_x_deg), cfg.width, cfg.height)
    eyes: list[np.ndarray] = []
    if cfg.sampler == "shell":
        for _ in range(cfg.views):
            radius = rng.uniform(cfg.radius_min, cfg.radius_max)
            # Uniform in solid angle between the two elevations.
            s_lo, s_hi = math.sin(math.radians(cfg.elevation_min_deg)), math.sin(math.radians(cfg.elevation_max_deg))
            elev = math.asin(rng.uniform(s_lo, s_hi))
            eyes.append(frames.orbit_eye_world(radius, elev, rng.uniform(0, 2 * math.pi)))
    elif cfg.sampler == "rings":
        radius = 0.5 * (cfg.radius_min + cfg.radius_max)
        start = rng.uniform(0, 2 * math.pi)
        n_rings = len(cfg.ring_elevations_deg)
        for i in range(cfg.views):
            elev = math.radians(cfg.ring_elevations_deg[i % n_rings])
            k, per_ring = i // n_rings, math.ceil(cfg.views / n_rings)
            eyes.append(frames.orbit_eye_world(radius, elev, start + 2 * math.pi * k / per_ring))
    elif cfg.sampler == "sphere":
        radius = 0.5 * (cfg.radius_min + cfg.radius_max)
        dirs = hammersley_directions(cfg.views)
        angle = rng.uniform(0, 2 * math.pi)  # random spin about Z keeps the pattern low-discrepancy
        c, s = math.cos(angle), math.sin(angle)
        dirs = dirs @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]).T
        eyes = [radius * d for d in dirs]
    else:
        raise ValueError(f"unknown camera sampler {cfg.sampler!r}")
    return [Camera(K.copy(), frames.look_at_world_from_cam_cv(eye, np.zeros(3)), cfg.width, cfg.height) for eye in eyes]
