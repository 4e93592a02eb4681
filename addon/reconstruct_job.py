"""One Reconstruct click as a job: a thread running the model, its progress, cancellation and clean-up.

No bpy here, so tests drive it without a UI (timers do not fire in the bpy module). The Reconstruct
operator's ``invoke()`` starts a job and polls it from its modal timer (importing on ``done``, on the main
thread); ``execute()`` starts one and waits.

Files: the model writes into a hidden staging folder inside the output folder, and only a finished,
uncancelled run moves its files up into the output folder. A failed or cancelled run removes the staging
folder, and the output folder too when the job owns it (the panel's temporary folder), so it leaves no
partial results and no temporary files; nothing is imported because the job never reaches ``done``.
"""

from __future__ import annotations

import dataclasses
import os
import queue
import shutil
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

from .reconstruct_runner import ProgressFn, ReconstructCancelled

#: ``run(out_dir, progress, cancel) -> {output name: path}``: writes the results into ``out_dir``; raises
#: ReconstructCancelled once ``cancel`` is set (at the latest when it returns), ReconstructError on failure.
RunFn = Callable[[Path, ProgressFn, threading.Event], dict]
STAGING_PREFIX = ".polysense-partial-"


@dataclasses.dataclass(frozen=True)
class JobState:
    phase: str  # "running" | "done" | "failed" | "cancelled"
    stage: str = ""  # the model's last progress stage ("" before the first)
    progress: float = 0.0  # that stage's fraction in [0, 1]
    outputs: dict | None = None  # {output name: path} in the output folder (phase "done")
    error: str = ""  # why it failed (phase "failed")

    @property
    def finished(self) -> bool:
        return self.phase != "running"


def run_staged(
    run: RunFn, out_dir: str | os.PathLike, progress: ProgressFn | None = None, cancel: threading.Event | None = None
) -> dict:
    """``run`` into a staging folder inside ``out_dir``; on success move its files into ``out_dir`` and return
    the outputs with their new paths. The staging folder is removed whatever happens."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cancel = cancel or threading.Event()
    staging = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=out_dir))
    try:
        outputs = run(staging, progress or (lambda stage, fraction: None), cancel)
        if cancel.is_set():
            raise ReconstructCancelled("cancelled")
        return _publish(staging, out_dir, outputs)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _publish(staging: Path, out_dir: Path, outputs: dict) -> dict:
    for path in sorted(staging.rglob("*")):
        if path.is_file():
            target = out_dir / path.relative_to(staging)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
    moved = {}
    for name, value in outputs.items():
        p = Path(value)
        p = p if p.is_absolute() else staging / p
        moved[name] = str(out_dir / p.relative_to(staging)) if p.is_relative_to(staging) else str(value)
    return moved


class ReconstructJob:
    """A reconstruction on a background thread. ``poll()`` (any thread, typically a UI timer) returns the
    latest :class:`JobState`; ``cancel()`` asks the run to stop; ``wait()`` blocks until it finished.

    ``owns_out_dir``: remove ``out_dir`` itself when the job fails or is cancelled (it was made for it)."""

    def __init__(self, run: RunFn, out_dir: str | os.PathLike, owns_out_dir: bool = False) -> None:
        self.out_dir = Path(out_dir)
        self.owns_out_dir = owns_out_dir
        self._run = run
        self._cancel = threading.Event()
        self._events: queue.Queue[JobState] = queue.Queue()
        self._state = JobState("running")
        self._thread: threading.Thread | None = None

    @property
    def cancel_requested(self) -> bool:
        return self._cancel.is_set()

    def start(self) -> ReconstructJob:
        if self._thread is not None:
            raise RuntimeError("a ReconstructJob runs once")
        self._thread = threading.Thread(target=self._work, daemon=True, name="polysense-reconstruct")
        self._thread.start()
        return self

    def cancel(self) -> None:
        self._cancel.set()

    def poll(self) -> JobState:
        """Drain the progress queue; the state after the latest event."""
        while True:
            try:
                self._state = self._events.get_nowait()
            except queue.Empty:
                return self._state

    def wait(self, timeout_s: float | None = None) -> JobState:
        if self._thread is not None:
            self._thread.join(timeout_s)
        return self.poll()

    def _work(self) -> None:
        def progress(stage: str, fraction: float) -> None:
            self._events.put(JobState("running", str(stage), max(0.0, min(1.0, float(fraction)))))

        try:
            outputs = run_staged(self._run, self.out_dir, progress, self._cancel)
            final = JobState("done", "done", 1.0, outputs=outputs)
        except ReconstructCancelled:
            final = JobState("cancelled", "cancelled")
        except Exception as exc:  # reported to the user by whoever polls
            final = JobState("cancelled", "cancelled") if self._cancel.is_set() else JobState("failed", error=str(exc))
        if final.phase != "done" and self.owns_out_dir:
            shutil.rmtree(self.out_dir, ignore_errors=True)
        self._events.put(final)  # last, after the clean-up: a finished state means the files are settled
