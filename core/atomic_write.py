"""Atomic file writes: a reader sees the old file or the whole new one, never a torn one.

Every writer of a file that a reader may open while it is written (dataset files, checkpoints, reports,
meshes) writes a temporary sibling and renames it over the target (``os.replace``: atomic on one
filesystem). If writing fails the temporary file is removed and the target is left as it was.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any


def partial_path(path: str | os.PathLike) -> Path:
    """The temporary sibling of ``path`` that :func:`atomic_path` writes (``<name>.partial``)."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write; when the block ends normally it replaces ``path``.

    For writers that want a file name (safetensors, EXR, PIL)::

        with atomic_path(out / "model.safetensors") as tmp:
            save_file(tensors, str(tmp))
    """
    path = Path(path)
    tmp = partial_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes, fsync: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (``fsync``: flushed to disk before the rename); returns ``path``."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str, fsync: bool = False) -> Path:
    """UTF-8 text version of :func:`write_bytes_atomic`."""
    return write_bytes_atomic(path, text.encode("utf-8"), fsync)


def write_json_atomic(
    path: str | os.PathLike,
    obj: Any,
    indent: int | None = 1,
    default: Callable[[Any], Any] | None = None,
    fsync: bool = False,
) -> Path:
    """``json.dumps(obj, indent=indent, default=default)`` written atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=indent, default=default), fsync)
