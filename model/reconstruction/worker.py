"""A long-lived ``polysense reconstruct``: the model stays loaded and serves requests over JSON lines.

    python -m polysense.model.reconstruction.worker [--checkpoint PATH] [--device cpu]

The Blender add-on starts it once (addon/model_worker.py) so that only the first Reconstruct click pays for
importing torch and loading the checkpoint. One request is one ``polysense reconstruct`` call: the images, the
output folder and a :class:`~polysense.model.reconstruction.config.ReconstructConfig` (as ``to_dict`` writes
it, any subset of its keys), run through the same :func:`~polysense.model.reconstruction.reconstruct.
reconstruct_files`, so the same files and ``report.json``. What differs in ``report.json`` is what describes
the process rather than the reconstruction: ``timings_s.load_model`` is ~0 (the network was loaded at start,
or by the first request naming another checkpoint or device), ``peak_memory_mb`` is the worker's peak so far,
and ``checkpoint`` reads ``<in memory>`` when the request names none (the CLI then names the shipped file).

Protocol (UTF-8, one JSON object per line):

* stdout, once at start: ``{"ready": true, "pid": int, "checkpoint": str, "import_s": float, "load_s": float}``
  (or ``{"ready": false, "error": str}`` and exit code 2 when the checkpoint does not load).
* stdin, a request: ``{"id": int, "reconstruct": {"images": [str, ...], "out": str, "config": {...}}}``.
* stdout, per request: ``{"id", "stage", "progress"}`` lines as ``--progress-jsonl`` prints them, then
  ``{"id", "done": true, "outputs": {name: path}}`` or ``{"id", "done": false, "error": str, "cancelled": bool}``.
* stdin, ``{"id": int, "cancel": true}``: the request stops at its next progress step and answers
  ``cancelled``; a request cancelled while queued answers without running. The worker keeps serving.
* stdin closed (the client exited or crashed): the running request is cancelled and the worker exits.

Everything else a library prints goes to stderr: file descriptor 1 is re-pointed there at start, and the
protocol is written to a private duplicate of the original stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import IO

REQUEST_KEYS = frozenset({"images", "out", "config"})


class Cancelled(Exception):
    """Raised from the progress callback when the client cancels the running request."""


class _Channel:
    """The protocol's stdout: whole lines, flushed, from any thread."""

    def __init__(self, stream: IO[str]) -> None:
        self._stream, self._lock = stream, threading.Lock()

    def send(self, obj: dict) -> None:
        line = json.dumps(obj)
        with self._lock:
            self._stream.write(line + "\n")
            self._stream.flush()


class Worker:
    """Holds the network of the last (checkpoint, device) used; a request naming another one replaces it."""

    def __init__(self) -> None:
        self._key: tuple[str, str] | None = None
        self._reconstructor = None

    @property
    def checkpoint(self) -> str | None:
        """The loaded checkpoint's resolved path (None before the first load)."""
        return None if self._key is None else self._key[0]

    def reconstructor(self, config):
        """A loaded :class:`Reconstructor` for ``config``'s checkpoint and device (loaded on a change only)."""
        from polysense.model import checkpoint as ckpt
        from polysense.model.reconstruction.config import ReconstructConfig
        from polysense.model.reconstruction.reconstructor import Reconstructor

        checkpoint = Path(config.checkpoint or ckpt.DEFAULT_CHECKPOINT).resolve()
        key = (str(checkpoint), config.device)
        if key != self._key:
            self._reconstructor = None  # free the old network before loading the new one
            self._reconstructor = Reconstructor(ReconstructConfig(checkpoint=checkpoint, device=config.device))
            self._key = key
        return self._reconstructor

    def run(self, request: dict, progress) -> dict[str, str]:
        """One request -> ``reconstruct_files``'s ``{output name: path}``."""
        from polysense.model.reconstruction.config import ReconstructConfig
        from polysense.model.reconstruction.reconstruct import reconstruct_files

        unknown = set(request) - REQUEST_KEYS
        if unknown:
            raise ValueError(f"unknown request keys {sorted(unknown)}; expected a subset of {sorted(REQUEST_KEYS)}")
        images, out = request.get("images"), request.get("out")
        if not images or not isinstance(images, list) or not out:
            raise ValueError("a request needs 'images' (a non-empty list of paths) and 'out' (a folder)")
        config = ReconstructConfig.from_dict(request.get("config") or {})
        return reconstruct_files(
            [str(p) for p in images], out, config, progress, reconstructor=self.reconstructor(config)
        )


class _Inbox:
    """Reads stdin on a thread: requests go to a queue, cancels flag their request, EOF stops everything."""

    def __init__(self, stream: IO[str], channel: _Channel) -> None:
        self.requests: queue.Queue[dict | None] = queue.Queue()
        self.closed = threading.Event()
        self._stream, self._channel = stream, channel
        self._cancelled: set = set()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True, name="polysense-worker-stdin")
        self._thread.start()

    def is_cancelled(self, request_id) -> bool:
        with self._lock:
            return self.closed.is_set() or request_id in self._cancelled

    def forget(self, request_id) -> None:
        with self._lock:
            self._cancelled.discard(request_id)

    def _read(self) -> None:
        for line in self._stream:
            line = line.strip()
            if not line:
                continue
            try:
                msg = json.loads(line)
                if not isinstance(msg, dict):
                    raise ValueError("not a JSON object")
            except ValueError as exc:
                self._channel.send({"id": None, "done": False, "error": f"bad request line: {exc}", "cancelled": False})
                continue
            if msg.get("cancel"):
                with self._lock:
                    self._cancelled.add(msg.get("id"))
            else:
                self.requests.put(msg)
        self.closed.set()
        self.requests.put(None)


def serve(stdin: IO[str], channel: _Channel, worker: Worker) -> None:
    """Answer requests until stdin closes."""
    inbox = _Inbox(stdin, channel)
    while True:
        msg = inbox.requests.get()
        if msg is None:
            return
        rid = msg.get("id")
        if inbox.is_cancelled(rid):
            inbox.forget(rid)
            channel.send({"id": rid, "done": False, "error": "cancelled", "cancelled": True})
            continue
        request = msg.get("reconstruct")

        def progress(stage: str, frac: float, rid=rid) -> None:
            if inbox.is_cancelled(rid):
                raise Cancelled("cancelled")
            channel.send({"id": rid, "stage": stage, "progress": round(float(frac), 4)})

        try:
            if not isinstance(request, dict):
                raise ValueError("a request is {'id': ..., 'reconstruct': {...}}")
            written = worker.run(request, progress)
        except Cancelled:
            channel.send({"id": rid, "done": False, "error": "cancelled", "cancelled": True})
        except Exception as exc:  # the worker outlives a failed request; the traceback goes to the log
            traceback.print_exc(file=sys.stderr)
            channel.send({"id": rid, "done": False, "error": f"{type(exc).__name__}: {exc}", "cancelled": False})
        else:
            channel.send({"id": rid, "done": True, "outputs": written})
        finally:
            inbox.forget(rid)


def _private_stdout() -> IO[str]:
    """A stream on the original stdout; fd 1 (and ``sys.stdout``) then point at stderr."""
    sys.stdout.flush()
    proto = os.fdopen(os.dup(1), "w", encoding="utf-8", buffering=1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    return proto


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m polysense.model.reconstruction.worker", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--checkpoint", default=None, help="loaded at start (default: the shipped checkpoint)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    channel = _Channel(_private_stdout())
    t0 = time.perf_counter()
    worker = Worker()
    try:
        import polysense.model.reconstruction.reconstruct  # noqa: F401  (the import the CLI pays on every call)
        from polysense.model.reconstruction.config import ReconstructConfig

        import_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        config = ReconstructConfig(checkpoint=Path(args.checkpoint) if args.checkpoint else None, device=args.device)
        worker.reconstructor(config)
        load_s = time.perf_counter() - t1
    except Exception as exc:
        traceback.print_exc(file=sys.stderr)
        channel.send({"ready": False, "error": f"{type(exc).__name__}: {exc}"})
        return 2
    ready = {"ready": True, "pid": os.getpid(), "checkpoint": worker.checkpoint, "import_s": import_s, "load_s": load_s}
    channel.send(ready)
    serve(sys.stdin, channel, worker)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
