"""The add-on's side of the persistent model worker (polysense/model/reconstruction/worker.py).

No bpy here. :class:`ModelWorker` starts ``python -m polysense.model.reconstruction.worker`` in the external
Python on its first request (torch imported, checkpoint loaded once), sends later requests to the same
process, and starts a new one when the process has died. One request at a time; ``reconstruct`` blocks
(call it from a worker thread) and relays progress like :func:`reconstruct_runner.run_subprocess`.

Cancelling sends the worker a cancel line: it stops at its next progress step and keeps serving. A worker
that does not answer within ``cancel_grace_s`` is killed (the next request starts a fresh one).

Never left running: :func:`register` installs an ``atexit`` hook (Blender runs them on quit) and
:func:`unregister` stops the shared worker and removes the hook; a worker whose client is gone without
either (a crash) sees its stdin close and exits. Its stderr is kept in memory (the last lines, for error
messages), so a worker leaves no files behind.
"""

from __future__ import annotations

import atexit
import collections
import json
import os
import queue
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from .reconstruct_runner import (
    ProgressFn,
    ReconstructCancelled,
    ReconstructError,
    ReconstructOptions,
    check_external_python,
    parse_progress_line,
)

WORKER_MODULE = "polysense.model.reconstruction.worker"


def worker_command(python: str, checkpoint: str | None = None) -> list[str]:
    """The command line that starts a worker in ``python``."""
    return [python, "-m", WORKER_MODULE, *(["--checkpoint", checkpoint] if checkpoint else [])]


def request_for(image_paths: Sequence[str], out_dir: str | os.PathLike, options: ReconstructOptions) -> dict:
    """The worker request equivalent to ``reconstruct_runner.external_command`` for the same arguments: its
    ``config`` holds ReconstructConfig fields (the options carry the same names)."""
    config: dict = {"outputs": list(options.outputs), "merge": bool(options.merge)}
    if options.checkpoint:
        config["checkpoint"] = options.checkpoint
    if options.max_gaussians:
        config["max_gaussians"] = int(options.max_gaussians)
    if options.poses:
        config["poses"] = options.poses
    return {"images": [str(p) for p in image_paths], "out": os.fspath(out_dir), "config": config}


class _WorkerDied(ReconstructError):
    def __init__(self, message: str, answered: bool) -> None:
        super().__init__(message)
        self.answered = answered  # the worker had answered this request (so retrying could repeat its effect)


class ModelWorker:
    """One external Python process serving reconstructions; (re)started on demand."""

    def __init__(
        self, python: str, start_timeout_s: float = 300.0, cancel_grace_s: float = 10.0, stderr_lines: int = 200
    ) -> None:
        self.python = python
        self.start_timeout_s = start_timeout_s
        self.cancel_grace_s = cancel_grace_s
        self.starts = 0
        """Processes started so far (a restart after a death counts)."""
        self.ready_info: dict = {}
        """The running worker's ready line: pid, checkpoint, import_s, load_s."""
        self._proc: subprocess.Popen | None = None
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._stderr: collections.deque[str] = collections.deque(maxlen=stderr_lines)
        self._request_lock = threading.Lock()  # one request at a time
        self._proc_lock = threading.Lock()  # start / stop / kill
        self._next_id = 0

    # --- process ---------------------------------------------------------------------------------

    @property
    def pid(self) -> int | None:
        proc = self._proc
        return proc.pid if proc is not None and proc.poll() is None else None

    @property
    def alive(self) -> bool:
        return self.pid is not None

    def stderr_tail(self, n: int = 5) -> str:
        return "\n".join(list(self._stderr)[-n:])

    def _spawn(self, checkpoint: str | None) -> subprocess.Popen:
        if not self.python:
            check_external_python(self.python)  # raises the "no external Python" message
        if not Path(self.python).is_file() or not os.access(self.python, os.X_OK):
            raise ReconstructError(f"external Python not found or not executable: {self.python}")
        self._lines, self._stderr = queue.Queue(), collections.deque(maxlen=self._stderr.maxlen)
        try:
            proc = subprocess.Popen(
                worker_command(self.python, checkpoint), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True, bufsize=1, encoding="utf-8", errors="replace",
            )  # fmt: skip
        except OSError as exc:
            raise ReconstructError(f"external Python {self.python} failed to start: {exc}") from None
        lines, stderr = self._lines, self._stderr

        def pump_stdout() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                lines.put(line)
            lines.put(None)  # EOF: the worker exited

        def pump_stderr() -> None:
            assert proc.stderr is not None
            for line in proc.stderr:
                stderr.append(line.rstrip("\n"))

        for target, name in ((pump_stdout, "stdout"), (pump_stderr, "stderr")):
            threading.Thread(target=target, daemon=True, name=f"polysense-worker-{name}").start()
        self.starts += 1
        return proc

    def _start(self, checkpoint: str | None, progress: ProgressFn | None, cancel: threading.Event | None) -> None:
        """Start a worker and wait for its ready line (honouring ``cancel``)."""
        with self._proc_lock:
            self._proc = proc = self._spawn(checkpoint)
        if progress is not None:
            progress("start_model", 0.0)
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            if cancel is not None and cancel.is_set():
                self.kill()
                raise ReconstructCancelled("cancelled")
            if time.monotonic() > deadline:
                self.kill()
                raise ReconstructError(f"the model worker did not start within {self.start_timeout_s:.0f} s")
            try:
                line = self._lines.get(timeout=0.05)
            except queue.Empty:
                continue
            if line is None:
                rc = proc.wait()
                self.kill()
                self._diagnose_start_failure(rc)
            msg = parse_progress_line(line)
            if msg is not None and "ready" in msg:
                if not msg["ready"]:
                    self.kill()
                    raise ReconstructError(f"the model worker could not load the model: {msg.get('error')}")
                self.ready_info = msg
                if progress is not None:
                    progress("start_model", 1.0)
                return

    def _diagnose_start_failure(self, rc: int) -> None:
        # the precise reason (no torch, no polysense) costs two interpreter starts: only paid on failure
        check_external_python(self.python)
        raise ReconstructError(
            f"the model worker exited at start (exit code {rc}): {self.stderr_tail() or 'no message'}"
        )

    def kill(self) -> None:
        """End the process now (SIGKILL); the next request starts a new one."""
        with self._proc_lock:
            proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.kill()
        if proc is not None:
            proc.wait()
            _close_pipes(proc)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close the worker's stdin (it cancels what it runs and exits); terminate, then kill, if it lingers."""
        with self._proc_lock:
            proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            if proc.stdin is not None:
                proc.stdin.close()
        except OSError:
            pass
        for signal_fn, wait_s in ((None, timeout_s), (proc.terminate, 2.0), (proc.kill, None)):
            if signal_fn is not None:
                signal_fn()
            try:
                proc.wait(wait_s)
                break
            except subprocess.TimeoutExpired:
                continue
        _close_pipes(proc)

    # --- requests -------------------------------------------------------------------------------

    def reconstruct(
        self, image_paths: Sequence[str], out_dir: str | os.PathLike, options: ReconstructOptions,
        progress: ProgressFn | None = None, cancel: threading.Event | None = None,
    ) -> dict:  # fmt: skip
        """Run one reconstruction in the worker; returns its ``{output name: path}``.

        A worker found dead, or dying before it answered this request, is restarted once."""
        request = request_for(image_paths, out_dir, options)
        with self._request_lock:
            for attempt in range(2):
                if not self.alive:
                    self._start(options.checkpoint, progress, cancel)
                try:
                    return self._request(request, progress, cancel)
                except _WorkerDied as exc:
                    if exc.answered or attempt == 1 or (cancel is not None and cancel.is_set()):
                        raise ReconstructError(str(exc)) from None
        raise AssertionError("unreachable")

    def _send(self, proc: subprocess.Popen, obj: dict) -> bool:
        try:
            assert proc.stdin is not None
            proc.stdin.write(json.dumps(obj) + "\n")
            proc.stdin.flush()
            return True
        except (OSError, ValueError):  # broken pipe, or stdin closed by stop()
            return False

    def _request(self, request: dict, progress: ProgressFn | None, cancel: threading.Event | None) -> dict:
        proc = self._proc
        if proc is None:
            raise _WorkerDied("the model worker was stopped", answered=False)
        self._next_id += 1
        rid = self._next_id
        answered = False
        if not self._send(proc, {"id": rid, "reconstruct": request}):
            self.kill()
            raise _WorkerDied("the model worker could not take the request", answered=False)
        cancel_sent_at: float | None = None
        while True:
            if cancel is not None and cancel.is_set() and cancel_sent_at is None:
                cancel_sent_at = time.monotonic()
                self._send(proc, {"id": rid, "cancel": True})
            if cancel_sent_at is not None and time.monotonic() - cancel_sent_at > self.cancel_grace_s:
                self.kill()  # it did not reach a progress step in time
                raise ReconstructCancelled("cancelled")
            try:
                line = self._lines.get(timeout=0.05)
            except queue.Empty:
                continue
            if line is None:
                rc = proc.wait()
                with self._proc_lock:
                    stopped = self._proc is not proc  # stop() or kill() took it away
                    if not stopped:
                        self._proc = None
                _close_pipes(proc)
                if cancel is not None and cancel.is_set():
                    raise ReconstructCancelled("cancelled")
                if stopped:
                    raise _WorkerDied("the model worker was stopped", answered=True)
                raise _WorkerDied(
                    f"the model worker died (exit code {rc}): {self.stderr_tail() or 'no message'}", answered
                )
            msg = parse_progress_line(line)
            if msg is None or msg.get("id") != rid:
                continue
            answered = True
            if "done" in msg:
                if msg["done"]:
                    return dict(msg.get("outputs") or {})
                if msg.get("cancelled"):
                    raise ReconstructCancelled("cancelled")
                raise ReconstructError(f"the model failed: {msg.get('error') or 'no message'}")
            if "stage" in msg and progress is not None:
                progress(str(msg["stage"]), float(msg.get("progress", 0.0)))


def _close_pipes(proc: subprocess.Popen) -> None:
    for stream in (proc.stdin, proc.stdout, proc.stderr):
        try:
            if stream is not None:
                stream.close()
        except OSError:
            pass


# --- the add-on's one worker ----------------------------------------------------------------------

_shared: ModelWorker | None = None
_shared_lock = threading.Lock()


def shared_worker(python: str, factory: Callable[[str], ModelWorker] = ModelWorker) -> ModelWorker:
    """The add-on's worker for ``python`` (a worker of another Python is stopped first)."""
    global _shared
    with _shared_lock:
        if _shared is not None and _shared.python != python:
            _shared.stop()
            _shared = None
        if _shared is None:
            _shared = factory(python)
        return _shared


def stop_shared_worker() -> None:
    """Stop the add-on's worker, if any (safe to call any number of times)."""
    global _shared
    with _shared_lock:
        worker, _shared = _shared, None
    if worker is not None:
        worker.stop()


def register() -> None:
    atexit.register(stop_shared_worker)


def unregister() -> None:
    stop_shared_worker()
    atexit.unregister(stop_shared_worker)
