"""WebDataset shards: tar files that each hold the complete folders of several objects.

A dataset written with ``--output-format webdataset`` keeps ``config.json``, ``manifest.jsonl`` and
``errors.jsonl`` at its root and puts the objects into ``<root>/shards/shard-NNNNNN.tar``. A shard holds, for
each of its objects, every file of that object's folder (the same bytes the folder output writes), one tar
member per file, the members of one object consecutive and sorted by path.

Member names follow the WebDataset convention ``<key>.<extension>``: the key is the object's uid and the
"extension" is the file's path inside the object folder, both percent-encoded (``urllib.parse.quote`` with
no safe characters; the uid's dots are encoded too, since WebDataset ends the key at the first dot)::

    proc-blob-00000.cameras.json        <-  proc-blob-00000/cameras.json
    proc-blob-00000.rgb%2F0000.png      <-  proc-blob-00000/rgb/0000.png
    chair%2Ev2-1a2b3c4d5e6f7a8b.mesh.ply <- chair.v2-1a2b3c4d5e6f7a8b/mesh.ply

so ``webdataset.WebDataset(url)`` yields one sample per object whose ``__key__`` is the encoded uid and whose
keys are the encoded paths (its image decoders still see the real extension, ``png``, at the end).

Tar headers are fixed (mtime 0, mode 0644, owner 0/0, no user or group names, PAX format), so a shard's bytes
depend only on its objects' files. A shard is written under a ``.partial`` name and renamed into place
(:func:`polysense.core.atomic_write.atomic_path`): a killed writer leaves no half shard under the final name.

This module needs only the standard library; ``webdataset`` is not required to read or write shards.
"""

from __future__ import annotations

import io
import os
import tarfile
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path, PurePosixPath
from urllib.parse import quote, unquote

from polysense.core.atomic_write import atomic_path
from polysense.core.errors import InputError

SHARD_DIR = "shards"


def shard_name(index: int) -> str:
    """Path of shard ``index`` relative to the dataset root (``shards/shard-000042.tar``)."""
    return f"{SHARD_DIR}/shard-{index:06d}.tar"


def member_name(uid: str, relpath: str) -> str:
    """Tar member name of ``<uid>/<relpath>`` (see the module docstring)."""
    return quote(uid, safe="").replace(".", "%2E") + "." + quote(relpath, safe="")


def split_member_name(name: str) -> tuple[str, str]:
    """Inverse of :func:`member_name`: (uid, path inside the object folder); InputError for a name that is not
    one (no key, an absolute path, a ``..`` component)."""
    key, dot, ext = name.partition(".")
    uid, rel = unquote(key), unquote(ext)
    parts = PurePosixPath(rel).parts
    if (
        not dot
        or uid in ("", ".", "..")
        or not rel
        or "/" in uid
        or rel.startswith("/")
        or ".." in parts
        or "\x00" in uid + rel
    ):
        raise InputError(f"{name[:120]!r} is not a polysense shard member (<uid>.<path>, percent-encoded)")
    return uid, rel


def object_files(obj_dir: Path) -> list[str]:
    """Every file of an object folder, as sorted POSIX paths relative to it."""
    obj_dir = Path(obj_dir)
    return sorted(p.relative_to(obj_dir).as_posix() for p in obj_dir.rglob("*") if p.is_file())


def _tarinfo(name: str, size: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = size, 0, 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info


def write_shard(path: str | os.PathLike, objects: Iterable[tuple[str, Path]]) -> list[str]:
    """Write the folders ``objects`` ((uid, folder) pairs, in that order) into the tar ``path``, atomically and
    fsynced. Returns the uids written."""
    uids = []
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as raw:
            with tarfile.open(fileobj=raw, mode="w", format=tarfile.PAX_FORMAT) as tar:
                for uid, obj_dir in objects:
                    for rel in object_files(obj_dir):
                        data = (Path(obj_dir) / rel).read_bytes()
                        tar.addfile(_tarinfo(member_name(uid, rel), len(data)), io.BytesIO(data))
                    uids.append(uid)
            raw.flush()
            os.fsync(raw.fileno())
    return uids


def read_shard(path: str | os.PathLike) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(uid, {path inside the object folder: bytes}) for each object of a shard, in shard order.

    InputError naming the shard for a file that is not a tar, a member that is not a regular file or has a
    name :func:`split_member_name` refuses, or an object whose members are not consecutive."""
    path = Path(path)
    seen: set[str] = set()
    uid, files = None, {}
    try:
        with tarfile.open(path, mode="r:") as tar:
            for info in tar:
                if not info.isfile():
                    raise InputError(f"{path}: member {info.name[:120]!r} is not a regular file")
                try:
                    member_uid, rel = split_member_name(info.name)
                except InputError as exc:
                    raise InputError(f"{path}: {exc}") from None
                if member_uid != uid:
                    if uid is not None:
                        yield uid, files
                    if member_uid in seen:
                        raise InputError(f"{path}: the members of object {member_uid!r} are not consecutive")
                    seen.add(member_uid)
                    uid, files = member_uid, {}
                f = tar.extractfile(info)
                files[rel] = f.read() if f is not None else b""
    except (tarfile.TarError, EOFError) as exc:
        raise InputError(f"{path}: not a readable tar shard ({exc})") from None
    if uid is not None:
        yield uid, files


def write_object(files: dict[str, bytes], obj_dir: Path) -> Path:
    """Write one object's files (as :func:`read_shard` yields them) under ``obj_dir``; returns ``obj_dir``."""
    obj_dir = Path(obj_dir)
    for rel, data in files.items():
        dest = obj_dir / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes(data)
    return obj_dir


def extracted_objects(shard: str | os.PathLike, uids: set[str] | None = None) -> Iterator[tuple[str, Path]]:
    """(uid, folder) for each object of ``shard`` (only those in ``uids`` when given), each extracted into a
    temporary folder that exists until the next object is requested (or the iterator is closed)."""
    for uid, files in read_shard(shard):
        if uids is not None and uid not in uids:
            continue
        with tempfile.TemporaryDirectory(prefix="polysense_shard_") as tmp:
            yield uid, write_object(files, Path(tmp) / uid)
