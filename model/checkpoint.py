"""Checkpoints with safetensors only (never torch.load / pickle of user files).

A model checkpoint is two files: ``<name>.safetensors`` (weights) and ``<name>.json`` (``{"model_config":
{...}, "meta": {...}}``). Optimizer state is saved the same way: its tensors in ``<name>.safetensors`` under
keys ``state.<param index>.<field>``, everything else (param groups, scalar state) in ``<name>.json``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import torch

from polysense.core.atomic_write import atomic_path, write_json_atomic
from polysense.model.network import ModelConfig, ReconNet

#: The shipped checkpoint (trained with ``polysense train --preset cpu``).
DEFAULT_CHECKPOINT = Path(__file__).parent / "checkpoints" / "polysense_small.safetensors"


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
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{path}: not a safetensors file ({exc}); polysense loads safetensors only") from exc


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


def load_model_config(path: str | os.PathLike) -> tuple[ModelConfig, dict]:
    cpath = config_path(path)
    if not cpath.is_file():
        raise FileNotFoundError(f"{cpath}: checkpoint config JSON missing beside {Path(path).name}")
    try:
        data = json.loads(cpath.read_text())
        fields = {f.name for f in dataclasses.fields(ModelConfig)}
        given = {k: tuple(v) if isinstance(v, list) else v for k, v in data["model_config"].items() if k in fields}
        cfg = ModelConfig(**{**_ABSENT_MEANS, **given})
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{cpath}: malformed checkpoint config ({exc})") from exc
    return cfg, data.get("meta", {})


def load_model(
    path: str | os.PathLike | None = None, device: str | torch.device = "cpu"
) -> tuple[ReconNet, ModelConfig]:
    """``(model in eval mode, config)`` from a safetensors checkpoint (default: the shipped one)."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        hint = " (train one with `polysense train --preset cpu`)" if path == DEFAULT_CHECKPOINT else ""
        raise FileNotFoundError(f"{path}: no such checkpoint{hint}")
    cfg, _ = load_model_config(path)
    state = read_safetensors(path)
    model = ReconNet(cfg)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"{path}: weights do not match the config (missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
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
