"""What every sensor receives and returns: the contract between the object pipeline and the adapters.

A sensor is a module with a frozen config dataclass and a function
``render(ctx: SensorContext, cfg) -> SensorOutput`` that writes its files under ``ctx.out_dir``
(the object's temporary folder) and returns their paths relative to it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from polysense.core.cameras import Camera
from polysense.core.seeding import rng_for
from polysense.generator.asset import ObjectAsset
from polysense.generator.lights import LightRig

#: Sensor names accepted by ``--sensors``.
SENSOR_NAMES: tuple[str, ...] = ("rgb", "depth", "normal", "mask", "polarization", "lidar", "points")


@dataclasses.dataclass(frozen=True)
class SensorContext:
    asset: ObjectAsset
    cameras: tuple[Camera, ...]
    lights: LightRig
    out_dir: Path
    dataset_seed: int

    def rng(self, purpose: str) -> np.random.Generator:
        """Seeded from (dataset seed, uid, purpose): identical whenever the object is regenerated."""
        return rng_for(self.dataset_seed, self.asset.uid, purpose)


@dataclasses.dataclass
class SensorOutput:
    """Files a sensor wrote, relative to the object folder.

    view_files[i] maps file keys ("rgb", "depth", "stokes", ...) to paths for camera view i;
    object_files maps keys to per-object files ("lidar_scan_00", "surface_points", ...);
    meta is merged into meta.json under "sensors.<name>"."""

    view_files: dict[int, dict[str, str]] = dataclasses.field(default_factory=dict)
    object_files: dict[str, str] = dataclasses.field(default_factory=dict)
    meta: dict = dataclasses.field(default_factory=dict)
