"""Run the polysense model for the Reconstruct panel: in Blender's Python, or in an external Python.

No bpy here: this runs on a worker thread (``invoke``) or inline (``execute``). Progress goes to a
``progress(stage: str, fraction: float)`` callback; ``cancel`` is a ``threading.Event`` checked between
steps (in-process: inside the model's progress callback; subprocess: the child is terminated).

External Python contract: ``python -m polysense.cli reconstruct IMG... -o OUT [--checkpoint P]
[--max-gaussians N] [--no-merge] [--poses FILE] --progress-jsonl`` prints one JSON object per line,
``{"stage": str, "progress": float}``, and finally ``{"done": true, "outputs": {...}}``. The persistent
worker (``python -m polysense.model.reconstruction.worker``, addon/model_worker.py) speaks the same lines
per request and is what the add-on uses by default.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import subprocess
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

ProgressFn = Callable[[str, float], None]
OUTPUT_KINDS = ("gaussians", "mesh", "cameras")


class ReconstructError(RuntimeError):
    """A reconstruction failed for a reason worth showing to the user."""


class ReconstructCancelled(ReconstructError):
    """The user cancelled."""


@dataclasses.dataclass(frozen=True)
class ReconstructOptions:
    """The panel's settings: the fields of the model's ``ReconstructConfig`` that the add-on sets, by the same
    names (:meth:`to_config`; every other setting keeps the model's default). Importing this needs no model."""

    checkpoint: str | None = None
    """Model weights; None uses the model's default."""
    outputs: tuple[str, ...] = OUTPUT_KINDS
    """Which results to produce/import: any of ``gaussians``, ``mesh``, ``cameras``."""
    max_gaussians: int | None = None
    """Gaussian budget; None uses the model's default."""
    merge: bool = True
    """Merge Gaussians across views."""
    poses: str | None = None
    """Known poses of the images (a polysense cameras.json or a nerfstudio transforms.json, in the dataset's
    units): they replace the model's registration. None: pose-free."""

    def to_config(self):
        """The model's ``polysense.model.reconstruction.config.ReconstructConfig`` of these options."""
        from polysense.model.reconstruction.config import ReconstructConfig

        return ReconstructConfig(
            checkpoint=self.checkpoint or None,
            outputs=tuple(self.outputs),
            max_gaussians=self.max_gaussians or None,
            merge=self.merge,
            poses=self.poses or None,
        )


def in_process_available() -> tuple[bool, str]:
    """Whether torch and ``polysense.model.reconstruction.reconstruct`` import in this Python, with the reason if not."""
    for module in ("torch", "polysense.model.reconstruction.reconstruct"):
        try:
            importlib.import_module(module)
        except Exception as exc:  # ImportError, or a native library failing to load
            return False, f"cannot import {module}: {exc}"
    return True, ""


def validate_inputs(image_paths: Sequence[str | os.PathLike], options: ReconstructOptions) -> list[str]:
    """Check the images and checkpoint exist and are readable; returns absolute image paths."""
    if not image_paths:
        raise ReconstructError("no input images: add image files or images from the blend file")
    out = []
    for p in image_paths:
        path = Path(p)
        if not path.is_file():
            raise ReconstructError(f"image not found: {path}")
        try:
            with open(path, "rb") as f:
                if not f.read(16):
                    raise ReconstructError(f"image is empty: {path}")
        except OSError as exc:
            raise ReconstructError(f"image unreadable: {path}: {exc}") from None
        out.append(str(path.resolve()))
    if options.checkpoint and not Path(options.checkpoint).is_file():
        raise ReconstructError(f"checkpoint not found: {options.checkpoint}")
    if options.poses and not Path(options.poses).is_file():
        raise ReconstructError(f"poses file not found: {options.poses}")
    bad = [o for o in options.outputs if o not in OUTPUT_KINDS]
    if bad or not options.outputs:
        raise ReconstructError(f"outputs must be a non-empty subset of {OUTPUT_KINDS}, got {options.outputs}")
    return out


def run_in_process(
    image_paths: Sequence[str], out_dir: str | os.PathLike, options: ReconstructOptions,
    progress: ProgressFn | None = None, cancel: threading.Event | None = None,
) -> dict:  # fmt: skip
    """Call ``polysense.model.reconstruction.reconstruct.reconstruct_files`` in this process."""
    from polysense.model.reconstruction.reconstruct import reconstruct_files

    def on_progress(stage: str, fraction: float) -> None:
        if cancel is not None and cancel.is_set():
            raise ReconstructCancelled("cancelled")
        if progress is not None:
            progress(stage, float(fraction))

    try:
        return dict(reconstruct_files(list(image_paths), out_dir, options.to_config(), progress=on_progress))
    except ReconstructError:
        raise
    except Exception as exc:
        raise ReconstructError(f"the model failed: {type(exc).__name__}: {exc}") from exc


def external_command(
    python: str, image_paths: Sequence[str], out_dir: str | os.PathLike, options: ReconstructOptions
) -> list[str]:
    """The subprocess command line for the external Python."""
    cmd = [
        python,
        "-m",
        "polysense.cli",
        "reconstruct",
        *image_paths,
        "-o",
        os.fspath(out_dir),
        "--progress-jsonl",
    ]
    if options.checkpoint:
        cmd += ["--checkpoint", options.checkpoint]
    if options.max_gaussians:
        cmd += ["--max-gaussians", str(int(options.max_gaussians))]
    if not options.merge:
        cmd.append("--no-merge")
    if options.poses:
        cmd += ["--poses", options.poses]
    cmd += ["--outputs", *options.outputs]
    return cmd


def check_external_python(python: str, timeout_s: float = 300.0) -> None:
    """Raise ReconstructError unless ``python`` exists and imports torch and polysense.model.reconstruction.reconstruct."""
    if not python:
        raise ReconstructError(
            "the model cannot run in Blender's Python (no torch) and no external Python is set in the "
            "Polysense add-on preferences"
        )
    if not Path(python).is_file() or not os.access(python, os.X_OK):
        raise ReconstructError(f"external Python not found or not executable: {python}")
    for module in ("torch", "polysense.model.reconstruction.reconstruct"):
        try:
            proc = subprocess.run([python, "-c", f"import {module}"], capture_output=True, text=True, timeout=timeout_s)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise ReconstructError(f"external Python {python} failed to start: {exc}") from None
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
            raise ReconstructError(f"external Python {python} cannot import {module}: {last}")


def parse_progress_line(line: str) -> dict | None:
    """One stdout line -> its JSON object, or None for a line that is not a JSON object."""
    line = line.strip()
    if not line.startswith("{"):
        return None
    try:
        obj = json.loads(line)
    except json.JSONDecodeError:
        return None
    return obj if isinstance(obj, dict) else None


def run_subprocess(
    python: str, image_paths: Sequence[str], out_dir: str | os.PathLike, options: ReconstructOptions,
    progress: ProgressFn | None = None, cancel: threading.Event | None = None,
) -> dict:  # fmt: skip
    """Run the model in the external Python, relaying its JSON-lines progress."""
    check_external_python(python)
    cmd = external_command(python, image_paths, out_dir, options)
    stderr_path = Path(out_dir) / "reconstruct_stderr.log"
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    with open(stderr_path, "w+") as stderr:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True, bufsize=1)
        stop = threading.Event()

        def watch_cancel() -> None:  # readline blocks: a watcher terminates the child on cancel
            while not stop.wait(0.1):
                if cancel is not None and cancel.is_set():
                    proc.terminate()
                    return

        watcher = threading.Thread(target=watch_cancel, daemon=True)
        watcher.start()
        outputs, error = None, None
        try:
            assert proc.stdout is not None
            for line in proc.stdout:
                msg = parse_progress_line(line)
                if msg is None:
                    continue
                if msg.get("done"):
                    outputs = dict(msg.get("outputs") or {})
                elif "error" in msg:
                    error = str(msg["error"])
                elif "stage" in msg and progress is not None:
                    progress(str(msg["stage"]), float(msg.get("progress", 0.0)))
            rc = proc.wait()
        finally:
            stop.set()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if cancel is not None and cancel.is_set():
            raise ReconstructCancelled("cancelled")
        stderr.seek(0)
        tail = "\n".join(stderr.read().strip().splitlines()[-5:])
    if rc != 0:
        raise ReconstructError(f"the model failed (exit code {rc}): {error or tail or 'no message'}")
    if outputs is None:
        raise ReconstructError(f"the model exited without reporting its outputs: {tail or 'no message'}")
    return outputs


def run_reconstruction(
    image_paths: Sequence[str | os.PathLike], out_dir: str | os.PathLike, options: ReconstructOptions,
    python: str = "", force_external: bool = False,
    progress: ProgressFn | None = None, cancel: threading.Event | None = None, keep_worker: bool = True,
) -> dict:  # fmt: skip
    """Validate inputs, then run in-process when possible (unless forced) or in ``python``: in the add-on's
    persistent model worker (addon/model_worker.py) with ``keep_worker``, else a one-shot subprocess."""
    images = validate_inputs(image_paths, options)
    if not force_external and in_process_available()[0]:
        return run_in_process(images, out_dir, options, progress, cancel)
    if keep_worker:
        from . import model_worker  # imports this module: loaded here, not at the top

        return model_worker.shared_worker(python).reconstruct(images, out_dir, options, progress, cancel)
    return run_subprocess(python, images, out_dir, options, progress, cancel)
