"""Baselines for ``polysense compare``: one interface (:mod:`.interface`), one module per method.

==================  ==================================================  ==========================  ==============
method              what                                                reads (beyond rgb, K)       output frame
==================  ==================================================  ==========================  ==============
ball                sphere r=0.4 at the mean camera distance (floor)    camera_distance             reference cam
hull-gt             voxel visual hull, GT masks + GT poses              masks, world_from_cam       world
tsdf-gt             TSDF of GT depth with GT poses (ceiling)            depth_z, world_from_cam     world
colmap              pycolmap SfM, sparse points                         (K as EXIF would give it)   arbitrary
pixel               polysense's unmerged pixel-aligned Gaussians        --                          reference cam
polysense           polysense merged Gaussians, pose-free               --                          reference cam
polysense-oracle    polysense merged Gaussians, GT relative poses       world_from_cam              reference cam
hull                visual hull of polysense's masks + its poses        --                          reference cam
==================  ==================================================  ==========================  ==============

:class:`Baselines` runs a method on a :class:`BaselineInput` stripped of every oracle field the method does
not declare (``MethodSpec.needs``), so a pose-free method cannot read a ground-truth pose by accident.
"""

from __future__ import annotations

import dataclasses

from polysense.model.evaluation.baselines.interface import (
    FAILURE_STATUSES,
    OK_STATUSES,
    BaselineInput,
    BaselineOutput,
    timed_run,
)

ORACLE_FIELDS = ("masks", "world_from_cam", "depth_z", "camera_distance")


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    name: str
    needs: tuple[str, ...]
    description: str


METHODS: dict[str, MethodSpec] = {
    s.name: s
    for s in (
        MethodSpec("ball", ("camera_distance",), "sphere of radius 0.4 at the mean camera distance (no learning)"),
        MethodSpec("hull-gt", ("masks", "world_from_cam"), "visual hull of GT masks with GT poses (128^3)"),
        MethodSpec("tsdf-gt", ("depth_z", "world_from_cam"), "TSDF fusion of GT depth with GT poses (128^3)"),
        MethodSpec("colmap", (), "pycolmap SfM (SIFT, exhaustive matching, incremental mapping), sparse points"),
        MethodSpec("pixel", (), "polysense unmerged pixel-aligned Gaussians, pose-free"),
        MethodSpec("polysense", (), "polysense merged Gaussians, pose-free"),
        MethodSpec("polysense-oracle", ("world_from_cam",), "polysense merged Gaussians with GT relative poses"),
        MethodSpec("hull", (), "visual hull of polysense's predicted masks with its estimated poses"),
    )
}
DEFAULT_METHODS = tuple(METHODS)


def restricted(views: BaselineInput, needs: tuple[str, ...]) -> BaselineInput:
    """``views`` with every oracle field not in ``needs`` set to None."""
    return dataclasses.replace(views, **{f: None for f in ORACLE_FIELDS if f not in needs})


class Baselines:
    """Runs methods by name; holds the loaded polysense model (created on first use)."""

    def __init__(
        self, polysense_config=None, reconstructor=None, hull_config=None, colmap_config=None, tsdf_config=None
    ) -> None:
        from polysense.model.evaluation.baselines.polysense_model import PolysenseConfig, PolysenseRunner

        cfg = polysense_config or PolysenseConfig()
        if hull_config is not None:
            cfg = dataclasses.replace(cfg, hull=hull_config)
        self.polysense = PolysenseRunner(cfg, reconstructor)
        self.hull_config, self.colmap_config, self.tsdf_config = hull_config, colmap_config, tsdf_config

    def warm_up(self, methods) -> None:
        """Load what the methods need before any is timed (the polysense model and one pass of it; pycolmap)."""
        if any(m in self.polysense.METHODS for m in methods):
            self.polysense.warm_up()
        if "colmap" in methods:
            try:
                import pycolmap  # noqa: F401
            except ImportError:  # reported by the method itself as "unavailable"
                pass

    def _fn(self, name: str):
        if name == "ball":
            from polysense.model.evaluation.baselines import ball

            return ball.run
        if name == "hull-gt":
            from polysense.model.evaluation.baselines import visual_hull

            return lambda v: visual_hull.run_gt(v, self.hull_config or visual_hull.HullConfig())
        if name == "tsdf-gt":
            from polysense.model.evaluation.baselines import tsdf_gt

            return lambda v: tsdf_gt.run(v, self.tsdf_config or tsdf_gt.TsdfGtConfig())
        if name == "colmap":
            from polysense.model.evaluation.baselines import colmap_sfm

            return lambda v: colmap_sfm.run(v, self.colmap_config or colmap_sfm.ColmapConfig())
        if name in self.polysense.METHODS:
            return lambda v: self.polysense.run(name, v)
        raise ValueError(f"baselines: unknown method {name!r}; known: {', '.join(METHODS)}")

    def run(self, name: str, views: BaselineInput) -> BaselineOutput:
        """Run method ``name`` on ``views`` (restricted to what it needs), timed, failures as outputs."""
        fn = self._fn(name)
        return timed_run(fn, restricted(views, METHODS[name].needs))


__all__ = [
    "FAILURE_STATUSES",
    "METHODS",
    "OK_STATUSES",
    "BaselineInput",
    "BaselineOutput",
    "Baselines",
    "MethodSpec",
    "restricted",
    "timed_run",
]
