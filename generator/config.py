"""The generator's configuration: one frozen dataclass per component, composed into :class:`GenerateConfig`.

``polysense generate --help`` is generated from these classes; the resolved config is saved as
``<out>/config.json`` and inside every object's ``meta.json``.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from polysense.core.cameras import CameraConfig
from polysense.generator.cycles_render import CyclesConfig
from polysense.generator.geometry_render import GeometryRenderConfig
from polysense.generator.lidar import LidarConfig
from polysense.generator.lights import LightConfig
from polysense.generator.mitsuba_render import PolarizationConfig
from polysense.generator.sensor_api import SENSOR_NAMES
from polysense.generator.surface_points import PointsConfig


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """How the work is spread over processes."""

    workers: int = 1
    """Worker processes (0 = run in this process, for debugging)."""
    recycle_every: int = 20
    """Restart a worker after this many objects (Blender's memory grows across scenes)."""
    timeout_s: float = 600.0
    """Per-object time limit; a worker over it is killed, the object recorded as failed."""
    backend: Literal["processes", "ray"] = "processes"
    """``ray`` runs one task per object on a Ray cluster (``ray_address``, or a local one)."""
    ray_address: str = ""


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    """Generate a synthetic multi-sensor dataset: one folder per object."""

    out: str = "out/dataset"
    """Output dataset folder."""
    source: str = "procedural"
    """``procedural``, a mesh file, a folder, a .txt list of paths, or ``objaverse:<cache dir>``."""
    count: int = 18
    """Number of procedural objects (for file sources: the maximum number of files, 0 = all)."""
    families: tuple[str, ...] = ()
    """Procedural families to cycle through (empty = all)."""
    up_axis: Literal["auto", "Y", "Z"] = "auto"
    """Up axis of mesh files: auto = the format's convention (glTF/OBJ Y up, PLY/STL/FBX Z up)."""
    views: int = 8
    resolution: int = 256
    samples: int = 32
    """Cycles samples per pixel for RGB (polarization has its own ``--polarization.samples``)."""
    sensors: tuple[str, ...] = ("rgb", "depth", "normal", "mask", "points")
    """Any of: rgb, depth, normal, mask, polarization, lidar, points."""
    geometry_backend: Literal["cycles", "pyrender"] = "cycles"
    """Who renders depth/normal/mask: Cycles' data passes, or the fast pyrender (EGL) path (no RGB needed)."""
    seed: int = 0
    overwrite: bool = False
    """Redo objects already in the manifest."""
    write_glb: bool = True
    """Also write the normalized, textured object as mesh.glb (glTF, Y up)."""
    output_format: Literal["folder", "webdataset"] = "folder"
    """folder: one folder per object; webdataset: the same files in tar shards ``<out>/shards/shard-NNNNNN.tar``
    of ``shard_size`` objects each (``core/shards.py``, docs/scale.md)."""
    shard_size: int = 100
    """Objects per webdataset shard (the last shard of a run, or of a resumed run, may hold fewer)."""
    cameras: CameraConfig = CameraConfig()
    lights: LightConfig = LightConfig()
    cycles: CyclesConfig = CyclesConfig()
    geometry: GeometryRenderConfig = GeometryRenderConfig()
    polarization: PolarizationConfig = PolarizationConfig()
    lidar: LidarConfig = LidarConfig()
    points: PointsConfig = PointsConfig()
    run: RunConfig = RunConfig()

    def __post_init__(self) -> None:
        unknown = set(self.sensors) - set(SENSOR_NAMES)
        if unknown:
            raise ValueError(f"unknown sensors {sorted(unknown)}; choose from {', '.join(SENSOR_NAMES)}")
        if self.views < 1 or self.resolution < 8:
            raise ValueError("views must be >= 1 and resolution >= 8")
        if self.shard_size < 1:
            raise ValueError("shard_size must be >= 1")

    def resolved_cameras(self) -> CameraConfig:
        return dataclasses.replace(self.cameras, views=self.views, width=self.resolution, height=self.resolution)

    def resolved_cycles(self) -> CyclesConfig:
        return dataclasses.replace(self.cycles, samples=self.samples)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def config_from_json(d: dict) -> GenerateConfig:
    """Inverse of :meth:`GenerateConfig.to_json` (nested dataclasses rebuilt, lists back to tuples)."""

    def build(cls, data):
        kwargs = {}
        for f in dataclasses.fields(cls):
            if f.name not in data:
                continue
            v = data[f.name]
            ftype = f.type if not isinstance(f.type, str) else eval_type(cls, f)
            if dataclasses.is_dataclass(ftype):
                v = build(ftype, v)
            elif isinstance(v, list):
                v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
            kwargs[f.name] = v
        return cls(**kwargs)

    return build(GenerateConfig, d)


def eval_type(cls, field: dataclasses.Field):
    """Resolve a postponed annotation (``from __future__ import annotations``) of a dataclass field."""
    import typing

    hints = typing.get_type_hints(cls)
    return hints[field.name]
