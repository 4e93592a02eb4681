"""``polysense reconstruct IMG [IMG ...] -o OUT [options]``: the CLI generated from :class:`ReconstructConfig`.

Every field of :class:`~polysense.model.reconstruction.config.ReconstructConfig` is a flag (``--checkpoint``,
``--max-gaussians``, ``--no-merge``, ``--poses``, ``--pose-scale``, ``--reference``, ``--outputs``,
``--mesh.watertight``, ``--align.*``, ...); ``--config FILE`` starts from a saved config (a report.json's
``config``, or a JSON object of fields) and the other flags override it. ``--progress-jsonl`` prints one JSON
object per line, ``{"stage": str, "progress": float}``, and finally ``{"done": true, "outputs": {...}}`` (or
``{"done": false, "error": str}``): the contract of the Blender add-on's external Python.

A sensor checkpoint (e.g. ``--checkpoint model/checkpoints/polysense_small_pol.safetensors``) also reads each
view's sensor images: ``--dolp FILES --aolp FILES`` (polarization) and / or ``--lidar-depth FILES`` (a sparse
z-depth EXR per view, 0 or inf = no return), one file per image in the images' order (docs/multisensor.md).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated

import tyro

from polysense.model.reconstruction.config import ReconstructConfig


@dataclasses.dataclass(frozen=True)
class ReconstructArgs:
    """Reconstruct 3D Gaussians, a mesh and cameras from 1..N images (no poses, masks or category needed)."""

    images: tyro.conf.Positional[tuple[Path, ...]]
    """PNG / JPEG / EXR images, in any order: the reference view is chosen by self-consistency unless
    ``--reference first``."""
    out: Annotated[Path, tyro.conf.arg(aliases=["-o"])]
    """Output folder."""
    config: Annotated[ReconstructConfig, tyro.conf.arg(name="", prefix_name=False)] = ReconstructConfig()
    dolp: tuple[Path, ...] = ()
    """Degree-of-linear-polarization EXRs, one per image in the same order (a polarization checkpoint)."""
    aolp: tuple[Path, ...] = ()
    """Angle-of-linear-polarization EXRs (radians), one per image in the same order (a polarization checkpoint)."""
    lidar_depth: tuple[Path, ...] = ()
    """Sparse LiDAR z-depth EXRs (dataset units; 0 or inf = no return), one per image (a LiDAR checkpoint)."""
    progress_jsonl: bool = False
    """Print JSON progress lines on stdout."""


def _pop_config_file(argv: list[str]) -> tuple[list[str], ReconstructConfig]:
    """``--config FILE`` (or ``--config=FILE``) out of argv, and the config it holds (the defaults without)."""
    rest, path = [], None
    i = 0
    while i < len(argv):
        if argv[i] == "--config" and i + 1 < len(argv):
            path, i = argv[i + 1], i + 2
            continue
        if argv[i].startswith("--config="):
            path = argv[i].split("=", 1)[1]
        else:
            rest.append(argv[i])
        i += 1
    if path is None:
        return rest, ReconstructConfig()
    data = json.loads(Path(path).read_text())
    return rest, ReconstructConfig.from_dict(data.get("config", data) if isinstance(data, dict) else data)


def cli_main(argv: list[str] | None = None) -> int:
    from polysense.model.reconstruction.reconstruct import reconstruct_files, view_sensors

    argv = list(sys.argv[1:] if argv is None else argv)
    jsonl = "--progress-jsonl" in argv

    def fail(msg: str) -> int:
        print(f"polysense reconstruct: error: {msg}", file=sys.stderr)
        if jsonl:
            print(json.dumps({"done": False, "error": msg}), flush=True)
        return 2

    try:
        argv, base = _pop_config_file(argv)
        args = tyro.cli(
            ReconstructArgs,
            args=argv,
            prog="polysense reconstruct",
            default=ReconstructArgs(images=tyro.MISSING, out=tyro.MISSING, config=base),
        )
    except (ValueError, OSError) as exc:  # a bad --config file, or a field the config rejects
        return fail(str(exc))

    def progress(stage: str, frac: float) -> None:
        if args.progress_jsonl:
            print(json.dumps({"stage": stage, "progress": round(float(frac), 4)}), flush=True)

    try:
        sensors = view_sensors(len(args.images), args.dolp, args.aolp, args.lidar_depth)
        written = reconstruct_files(list(args.images), args.out, args.config, progress=progress, sensors=sensors)
    except (ValueError, FileNotFoundError) as exc:
        return fail(str(exc))
    if args.progress_jsonl:
        print(json.dumps({"done": True, "outputs": written}), flush=True)
    else:
        for k, v in written.items():
            print(f"{k}: {v}")
    return 0
