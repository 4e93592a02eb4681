"""The settings of one reconstruction: :class:`ReconstructConfig`, composed of the stage configs.

One frozen dataclass is the single spelling of every reconstruction setting: :class:`Reconstructor` and
:func:`reconstruct_files` take it, ``polysense reconstruct`` is generated from it (cli/reconstruct.py),
``polysense eval`` nests it (``EvalConfig.reconstruct``), the model worker builds it from a request, and
``report.json`` records it (:meth:`ReconstructConfig.to_dict`; :meth:`ReconstructConfig.from_dict` reads it
back). No torch here: the stage configs live beside their stages and import numpy and scipy only.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, Literal

from polysense.model.reconstruction.hull_fill import HullFillConfig
from polysense.model.reconstruction.hull_fusion import HullFusionConfig
from polysense.model.reconstruction.mesh_extract import MeshConfig
from polysense.model.reconstruction.reference_view import ReferenceConfig

OutputKind = Literal["gaussians", "mesh", "cameras"]
OUTPUT_KINDS: tuple[OutputKind, ...] = ("gaussians", "mesh", "cameras")


@dataclasses.dataclass(frozen=True)
class ReconstructConfig:
    """Every setting of a reconstruction. Defaults are the shipped behaviour (measured in docs/model_training.md)."""

    checkpoint: Path | None = None
    """Model weights (.safetensors + .json); None = the shipped checkpoint (model/checkpoints/)."""
    device: str = "cpu"
    """Torch device of the network."""
    merge: bool = True
    """Merge Gaussians across views (model/reconstruction/merge.py); off: the pruned pixel-aligned set."""
    max_gaussians: int | None = None
    """Cap on the written Gaussian count (None: no cap)."""
    reference: Literal["consensus", "first"] = "consensus"
    """Output frame (joint path without given poses): "consensus" picks the view whose single-view reconstruction
    is the most self-consistent, closest to the other views' and to that of its own mirrored image
    (model/reconstruction/reference_view.py); "first" keeps the first input. With given poses and with one view
    it is always the first. Without given poses the output is built from the reference view and the query
    Gaussians: the other views shape it through the network's cross-view attention and the choice of the
    reference, but are not placed (the network's relative pose is not usable, and test-time registration was
    measured to cost F-score and time: docs/probes/pose_free_without_registration.py)."""
    orbit_pose: Path | None = None
    """Orbit-pose weights (model/orbit_pose.py; .safetensors + .json) that give the pose-free views' cameras
    (``cameras.json``; the views are still not placed: placing them by these cameras lost strict F@0.05 on
    data/eval, docs/eval_test6/PROTOCOL.md); None: the shipped ``model/checkpoints/orbit_pose.safetensors``."""
    outputs: tuple[OutputKind, ...] = OUTPUT_KINDS
    """Files :func:`reconstruct_files` writes: any of gaussians (gaussians.ply), mesh (mesh.glb / mesh.ply),
    cameras (cameras.json); report.json always."""
    poses: Path | None = None
    """Known poses of the images: a polysense cameras.json or a nerfstudio transforms.json (images matched by
    path, then file name; model/reconstruction/known_poses.py); they replace the registration, and the file's
    intrinsics, where it gives them for every image, replace the network's camera. None: pose-free."""
    pose_scale: float | Literal["auto"] = 1.0
    """Factor on the given poses' translations: 1 when they are in the dataset's units (normalized objects,
    largest side 1: the model predicts at that scale), a number for other units, or "auto" (fitted to the
    predicted silhouettes; measured to cost F-score, see model/reconstruction/known_poses.py)."""
    reference_view: ReferenceConfig = ReferenceConfig()
    """Reference-view choice settings (model/reconstruction/reference_view.py)."""
    hull_fusion: HullFusionConfig = HullFusionConfig()
    """Hull fusion settings (model/reconstruction/hull_fusion.py): with given poses and two or more views, each view's
    point map is moved into the visual hull of the other views' predicted masks."""
    hull_fill: HullFillConfig = HullFillConfig()
    """Hull fill settings (model/reconstruction/hull_fill.py): with given poses, the visual hull's surface where no
    fused pixel Gaussian lies gets Gaussians of its own (``hull_fill.enabled`` False: off)."""
    mesh: MeshConfig = MeshConfig()
    """TSDF mesh settings (model/reconstruction/mesh_extract.py); ``mesh.watertight`` closes the mesh."""

    def __post_init__(self) -> None:
        for name in ("checkpoint", "poses", "orbit_pose"):  # str paths accepted, stored as Path
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                object.__setattr__(self, name, Path(value))
        bad: list[str] = []
        if self.reference not in ("consensus", "first"):
            bad.append(f"reference must be 'consensus' or 'first', got {self.reference!r}")
        unknown = [o for o in self.outputs if o not in OUTPUT_KINDS]
        if unknown or not self.outputs:
            bad.append(f"outputs must be a non-empty subset of {', '.join(OUTPUT_KINDS)}, got {list(self.outputs)}")
        if self.pose_scale != "auto" and not (
            isinstance(self.pose_scale, (int, float)) and math.isfinite(self.pose_scale) and self.pose_scale > 0
        ):
            bad.append(f"pose_scale must be 'auto' or a positive number, got {self.pose_scale!r}")
        if self.max_gaussians is not None and self.max_gaussians < 1:
            bad.append(f"max_gaussians must be positive or None, got {self.max_gaussians}")
        if bad:
            raise ValueError("ReconstructConfig: " + "; ".join(bad))

    @property
    def fitted_pose_scale(self) -> float | None:
        """``pose_scale`` as :meth:`Reconstructor.reconstruct` takes it (None: fit it)."""
        return None if self.pose_scale == "auto" else float(self.pose_scale)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested dict (paths as strings, tuples as lists)."""
        return _jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReconstructConfig:
        """The config of :meth:`to_dict`'s output (or any subset of its keys; the rest keep their defaults).
        Unknown keys raise ValueError naming them."""
        return _from_dict(cls, data, "ReconstructConfig")


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return str(x) if isinstance(x, Path) else x


def _from_dict(cls: type, data: dict[str, Any], where: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; expected a subset of {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs = {name: _coerce(hints[name], value, f"{where}.{name}") for name, value in data.items()}
    return cls(**kwargs)


def _coerce(tp: Any, value: Any, where: str) -> Any:
    """JSON value -> the field's type: nested dataclasses, tuples and paths (None passes where allowed)."""
    if value is None:
        return None
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        for arg in (a for a in args if a is not type(None)):
            if dataclasses.is_dataclass(arg) or arg in (Path, tuple) or typing.get_origin(arg) is tuple:
                return _coerce(arg, value, where)
        return value
    if dataclasses.is_dataclass(tp):
        return _from_dict(tp, value, where)
    if tp is Path:
        return Path(value)
    if typing.get_origin(tp) is tuple:
        return tuple(value)
    return value
