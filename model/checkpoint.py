"""Checkpoints with safetensors only (never torch.load / pickle of user files).

A model checkpoint is two files: ``<name>.safetensors`` (weights) and ``<name>.json`` (``{"model_config":
{...}, "meta": {...}}``). Optimizer state is saved the same way: its tensors in ``<name>.safetensors`` under
keys ``state.<param index>.<field>``, everything else (param groups, scalar state) in ``<name>.json``.

Loading a model checks the files as it goes, so that memory stays proportional to the weights file whatever the
files say: the config's fields (types and ranges), the safetensors header (floating dtypes), the architecture the
config describes (built with its parameters counted, stopped once they exceed the file's tensors), its tensor
names and shapes against the header, then every weight for NaN / inf. A bad file raises
:class:`~polysense.core.errors.InputError` naming it.

Sensor channels: a network with ``in_channels`` > 3 reads extra channels after RGB (model/training/data.py:
polarization 3, then LiDAR 2). The JSON's ``meta["sensors"]`` (e.g. ``["polarization"]``) says which;
:func:`checkpoint_sensors` reads it, and for a checkpoint without the entry (those ``polysense train`` wrote)
infers it from ``in_channels``, which is unambiguous: 3 RGB, 6 polarization, 5 LiDAR, 8 both.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from itertools import combinations
from pathlib import Path

import torch

from polysense.core.atomic_write import atomic_path, write_json_atomic
from polysense.core.errors import InputError
from polysense.model.network import ModelConfig, ReconNet
from polysense.model.training.data import extra_channels

#: The shipped checkpoint (trained with ``polysense train --preset cpu``).
DEFAULT_CHECKPOINT = Path(__file__).parent / "checkpoints" / "polysense_small.safetensors"
#: The shipped RGB + polarization option (DEFAULT_CHECKPOINT fine-tuned 300 steps with DoLP / AoLP inputs,
#: docs/multisensor.md); not the default: it measured no better.
POLARIZATION_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("polysense_small_pol.safetensors")
#: The shipped orbit-pose network (model/orbit_pose.py): the pose-free views' cameras.
ORBIT_POSE_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("orbit_pose.safetensors")


def config_path(weights_path: str | os.PathLike) -> Path:
    """The JSON file beside a ``.safetensors`` file."""
    return Path(weights_path).with_suffix(".json")


def _atomic_save_safetensors(
    tensors: dict[str, torch.Tensor], path: Path, metadata: dict[str, str] | None = None
) -> None:
    from safetensors.torch import save_file

    with atomic_path(path) as tmp:
        save_file({k: t.detach().contiguous().cpu() for k, t in tensors.items()}, str(tmp), metadata=metadata)


def _atomic_write_json(path: Path, obj: dict) -> None:
    write_json_atomic(path, obj, indent=1)


def read_safetensors(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Load a safetensors file; anything else (a pickle, a truncated file) raises ValueError naming it."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        return load_file(path)
    except (SafetensorError, OSError, ValueError, RuntimeError, TypeError, OverflowError) as exc:
        raise InputError(f"{path}: not a safetensors file ({exc}); polysense loads safetensors only") from exc


def read_safetensors_header(path: str | os.PathLike) -> dict[str, tuple[str, tuple[int, ...]]]:
    """``{tensor name: (dtype, shape)}`` from a safetensors header, without reading any tensor data."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    try:
        with safe_open(path, framework="pt") as f:
            return {k: (f.get_slice(k).get_dtype(), tuple(f.get_slice(k).get_shape())) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError, TypeError, OverflowError) as exc:
        raise InputError(f"{path}: not a safetensors file ({exc}); polysense loads safetensors only") from exc


def unwrap(model: torch.nn.Module) -> ReconNet:
    """The ReconNet inside a DDP wrapper (or the model itself)."""
    return model.module if hasattr(model, "module") else model  # type: ignore[return-value]


def save_model(path: str | os.PathLike, model: torch.nn.Module, meta: dict | None = None) -> Path:
    """Write ``path`` (.safetensors weights) and its ``.json`` config; returns the weights path."""
    path = Path(path)
    if path.suffix != ".safetensors":
        raise ValueError(f"{path}: checkpoint weights must end in .safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    net = unwrap(model)
    _atomic_save_safetensors(net.state_dict(), path)
    _atomic_write_json(config_path(path), {"model_config": dataclasses.asdict(net.cfg), "meta": meta or {}})
    return path


#: Config fields added after checkpoints were first written, and what their absence means (the older
#: architecture), so an older checkpoint keeps loading as what it is.
_ABSENT_MEANS = {"detail_channels": (), "background_cue": False, "surfel_thickness": 0.0}


#: Ranges a config file's ModelConfig fields must lie in: ten times the shipped model's widths and more, small
#: enough that no single tensor of the architecture exceeds ~256 MiB (dim x dim x mlp_ratio floats).
_MAX_WIDTH = 2048
_MAX_INT = {"depth": 64, "query_layers": 64, "heads": 256, "patch": 64, "image_size": 4096}
_MAX_FLOAT = {"mlp_ratio": 16.0}


def _check_config_field(name: str, value, default) -> object:
    """``value`` as the type of ``default`` (the field's default), or ValueError saying why not."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        cap = _MAX_INT.get(name, _MAX_WIDTH)
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= cap:
            raise ValueError(f"{name} must be an integer in [1, {cap}], got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not abs(value) < 1e30:
            raise ValueError(f"{name} must be a finite number, got {value!r}")
        if name in _MAX_FLOAT and not 0 < value <= _MAX_FLOAT[name]:
            raise ValueError(f"{name} must be in (0, {_MAX_FLOAT[name]}], got {value!r}")
        return float(value)
    if isinstance(default, tuple):
        ok = isinstance(value, list) and len(value) <= 8
        ok = ok and all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= _MAX_WIDTH for v in value)
        if not ok:
            raise ValueError(f"{name} must be a list of at most 8 integers in [1, {_MAX_WIDTH}], got {value!r}")
        return tuple(value)
    return value


def load_model_config(path: str | os.PathLike) -> tuple[ModelConfig, dict]:
    """``(ModelConfig, meta)`` from the JSON beside ``path``; InputError naming it when malformed."""
    cpath = config_path(path)
    if not cpath.is_file():
        raise FileNotFoundError(f"{cpath}: checkpoint config JSON missing beside {Path(path).name}")
    try:
        data = json.loads(cpath.read_text())
        if not isinstance(data, dict) or not isinstance(data.get("model_config"), dict):
            raise ValueError("no 'model_config' object")
        defaults = {f.name: f.default for f in dataclasses.fields(ModelConfig)}
        given = {k: _check_config_field(k, v, defaults[k]) for k, v in data["model_config"].items() if k in defaults}
        cfg = ModelConfig(**{**_ABSENT_MEANS, **given})
    except (KeyError, TypeError, ValueError, RecursionError) as exc:  # RecursionError: absurdly nested JSON
        raise InputError(f"{cpath}: malformed checkpoint config ({exc})") from exc
    meta = data.get("meta", {})
    return cfg, meta if isinstance(meta, dict) else {}


#: The sensors whose channels follow RGB, in the order the network sees them (model/training/data.py).
SENSOR_ORDER = ("polarization", "lidar")


def sensors_for_in_channels(in_channels: int) -> tuple[str, ...] | None:
    """The sensors (in :data:`SENSOR_ORDER`) whose channels make ``in_channels`` with RGB; None: no combination."""
    for k in range(len(SENSOR_ORDER) + 1):
        for combo in combinations(SENSOR_ORDER, k):
            if 3 + extra_channels(combo) == in_channels:
                return combo
    return None


def checkpoint_sensors(cfg: ModelConfig, meta: dict, source: str = "<in-memory model>") -> tuple[str, ...]:
    """The sensors a checkpoint's extra input channels are, in :data:`SENSOR_ORDER`: ``meta["sensors"]`` checked
    against ``cfg.in_channels``, or without that entry inferred from ``in_channels`` (module docstring).
    ``source`` (the JSON's path) names the file in the InputError a mismatch raises."""
    given = meta.get("sensors")
    if given is None:
        inferred = sensors_for_in_channels(cfg.in_channels)
        if inferred is None:
            raise InputError(
                f"{source}: in_channels {cfg.in_channels} is no combination of RGB (3) + polarization (3) + "
                "LiDAR (2), and meta has no 'sensors' entry naming the extra channels"
            )
        return inferred
    if not isinstance(given, list) or not all(isinstance(x, str) for x in given) or len(set(given)) != len(given):
        raise InputError(f"{source}: meta 'sensors' must be a list of distinct sensor names, got {str(given)[:80]}")
    unknown = sorted(set(given) - set(SENSOR_ORDER))
    if unknown:
        raise InputError(f"{source}: meta 'sensors' names unknown sensors {unknown}; known: {list(SENSOR_ORDER)}")
    sensors = tuple(s for s in SENSOR_ORDER if s in given)
    if 3 + extra_channels(sensors) != cfg.in_channels:
        raise InputError(
            f"{source}: meta 'sensors' {list(sensors)} make {3 + extra_channels(sensors)} input channels, "
            f"model_config says in_channels {cfg.in_channels}"
        )
    return sensors


def load_sensors(path: str | os.PathLike | None = None) -> tuple[str, ...]:
    """:func:`checkpoint_sensors` of the checkpoint ``path`` (default: the shipped one), from its JSON."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    cfg, meta = load_model_config(path)
    return checkpoint_sensors(cfg, meta, str(config_path(path)))


_FLOAT_DTYPES = ("F16", "BF16", "F32", "F64")


class _TooManyParameters(Exception):
    pass


def _build_checked(path: Path, cfg: ModelConfig) -> ReconNet:
    """``ReconNet(cfg)``, once its tensors are known to be exactly those in the weights file's header.

    The build counts parameters as modules register them and stops as soon as they exceed the header's elements,
    so a config describing a far larger model than the file holds never allocates it."""
    header = read_safetensors_header(path)
    for name, (dtype, _) in header.items():
        if dtype not in _FLOAT_DTYPES:
            raise InputError(f"{path}: tensor {name} has dtype {dtype}; weights must be floating point")
    budget = sum(math.prod(shape) for _, shape in header.values())
    counted = 0

    def count(module, name, param) -> None:
        nonlocal counted
        counted += 0 if param is None else param.numel()
        if counted > budget:
            raise _TooManyParameters

    hook = torch.nn.modules.module.register_module_parameter_registration_hook(count)
    try:
        model = ReconNet(cfg)
    except _TooManyParameters:
        raise InputError(
            f"{config_path(path)}: the config describes a model of more than the {budget:,} weights {path.name} holds"
        ) from None
    except (RuntimeError, ValueError, TypeError, ZeroDivisionError) as exc:
        raise InputError(f"{config_path(path)}: the config does not describe a buildable model ({exc})") from exc
    finally:
        hook.remove()
    expected = {k: tuple(t.shape) for k, t in model.state_dict().items()}
    missing = sorted(set(expected) - set(header))
    unexpected = sorted(set(header) - set(expected))
    if missing or unexpected:
        raise InputError(
            f"{path}: weights do not match the config (missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    for name, shape in expected.items():
        if header[name][1] != shape:
            raise InputError(
                f"{path}: tensor {name} has shape {list(header[name][1])}, the config's model needs {list(shape)}"
            )
    return model


def load_model(
    path: str | os.PathLike | None = None, device: str | torch.device = "cpu"
) -> tuple[ReconNet, ModelConfig]:
    """``(model in eval mode, config)`` from a safetensors checkpoint (default: the shipped one)."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        hint = " (train one with `polysense train --preset cpu`)" if path == DEFAULT_CHECKPOINT else ""
        raise FileNotFoundError(f"{path}: no such checkpoint{hint}")
    cfg, _ = load_model_config(path)
    model = _build_checked(path, cfg)
    state = read_safetensors(path)
    for name, t in state.items():
        if not torch.isfinite(t).all():
            bad = int((~torch.isfinite(t)).sum())
            raise InputError(f"{path}: tensor {name} has {bad} NaN or infinite values")
    model.load_state_dict(state, strict=True)  # names, shapes and dtypes were checked above
    return model.to(device).eval(), cfg


def save_optimizer(path: str | os.PathLike, optimizer: torch.optim.Optimizer, extra: dict | None = None) -> None:
    """Optimizer state as ``path`` (.safetensors tensors) + ``.json`` (groups, scalars, ``extra``)."""
    path = Path(path)
    sd = optimizer.state_dict()
    tensors, scalars = {}, {}
    for idx, st in sd["state"].items():
        for k, val in st.items():
            if torch.is_tensor(val):
                tensors[f"state.{idx}.{k}"] = val
            else:
                scalars[f"{idx}.{k}"] = val
    if not tensors:
        tensors["__empty__"] = torch.zeros(1)
    _atomic_save_safetensors(tensors, path)
    _atomic_write_json(
        config_path(path), {"param_groups": sd["param_groups"], "scalars": scalars, "extra": extra or {}}
    )


def load_optimizer(path: str | os.PathLike, optimizer: torch.optim.Optimizer) -> dict:
    """Restore optimizer state saved by :func:`save_optimizer`; returns its ``extra`` dict."""
    path = Path(path)
    tensors = read_safetensors(path)
    data = json.loads(config_path(path).read_text())
    state: dict[int, dict] = {}
    for key, t in tensors.items():
        if key == "__empty__":
            continue
        _, idx, field = key.split(".", 2)
        state.setdefault(int(idx), {})[field] = t
    for key, val in data["scalars"].items():
        idx, field = key.split(".", 1)
        state.setdefault(int(idx), {})[field] = val
    optimizer.load_state_dict({"state": state, "param_groups": data["param_groups"]})
    return data.get("extra", {})


def save_orbit_pose(path: str | os.PathLike, net: torch.nn.Module, meta: dict | None = None) -> Path:
    """Write an :class:`~polysense.model.orbit_pose.OrbitPoseNet`'s weights (``path``, .safetensors) and its
    config (``.json``), as :func:`load_orbit_pose` reads them; returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_save_safetensors(net.state_dict(), path)
    _atomic_write_json(config_path(path), {"orbit_pose_config": dataclasses.asdict(net.cfg), "meta": meta or {}})
    return path


def load_orbit_pose(path: str | Path):
    """An :class:`OrbitPoseNet` from ``path`` (.safetensors) and its ``.json`` config; InputError naming the file
    when either is missing or does not fit."""
    from polysense.model.orbit_pose import OrbitPoseConfig, OrbitPoseNet

    path = Path(path)
    cfg_file = config_path(path)
    if not cfg_file.is_file():
        raise InputError(f"{cfg_file}: missing (the orbit-pose config beside {path.name})")
    try:
        raw = json.loads(cfg_file.read_text())["orbit_pose_config"]
        raw = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
        cfg = OrbitPoseConfig(**raw)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{cfg_file}: not an orbit-pose config ({exc})") from None
    net = OrbitPoseNet(cfg)
    try:
        net.load_state_dict(read_safetensors(path))
    except RuntimeError as exc:
        raise InputError(f"{path}: weights do not fit {cfg_file.name} ({str(exc)[:200]})") from None
    return net.eval()
