"""The on-disk dataset format: one folder per object plus dataset-level manifest and error log.

Layout (``<root>`` is the dataset folder)::

    <root>/config.json            resolved GenerateConfig of the run
    <root>/manifest.jsonl         one JSON line per *finished* object ({"uid", "dir", ...})
    <root>/errors.jsonl           one JSON line per failed object ({"uid", "file", "error", ...})
    <root>/<uid>/cameras.json     views: K (3x3 px), world_from_cam (4x4, OpenCV), width, height, files
    <root>/<uid>/transforms.json  nerfstudio-style (OpenGL camera-to-world)
    <root>/<uid>/meta.json        source, uid, categories, normalization, seed, config, versions, sensors
    <root>/<uid>/mesh.ply         ground-truth normalized mesh, world frame (Z up)
    <root>/<uid>/<sensor files>   see README "Dataset format"

With ``--output-format webdataset`` the object folders are packed into ``<root>/shards/shard-NNNNNN.tar``
(``core/shards.py``) and each manifest record names its shard (``{"uid", "shard", ...}``, no ``dir``):
:func:`list_shards` lists them, :func:`list_objects` lists folders only.

An object folder is written under ``<root>/.tmp/`` and renamed into place when complete; it is listed in
the manifest only after the rename, so a listed object is always whole.

This module is the one reader and writer of ``cameras.json`` / ``transforms.json``: :func:`read_camera_file`
parses either format (the generator's output, a reconstruction's ``cameras.json``, or a user's poses file)
into :class:`CameraView` records; :func:`read_cameras` is its strict form for an object folder.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from polysense.core import atomic_write, frames
from polysense.core.cameras import Camera
from polysense.core.errors import InputError

FORMAT_VERSION = 1
CONVENTION = {
    "world": "right-handed, Z up; object normalized: largest bbox side 1, bbox centred at origin",
    "camera_axes": "OpenCV: +X right, +Y down, +Z forward",
    "world_from_cam": "4x4, maps camera (OpenCV) coordinates to world coordinates",
    "K": "3x3 pixels; pixel (i, j) centre at (i + 0.5, j + 0.5); origin top-left",
    "depth": "z-distance along the optical axis (not ray length), float32 EXR channel Z, +inf on background",
    "normal": "world-space unit normals, float32 EXR channels R,G,B = x,y,z, 0 on background",
    "quaternion": "wxyz",
}


def write_json_atomic(path: str | os.PathLike, obj) -> None:
    """``obj`` as indented JSON (numpy arrays and scalars, paths allowed), written atomically and fsynced."""
    atomic_write.write_json_atomic(path, obj, indent=1, default=_json_default, fsync=True)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o)}")


def cameras_json(cameras: list[Camera], view_files: dict[int, dict[str, str]], extra: dict | None = None) -> dict:
    views = []
    for i, cam in enumerate(cameras):
        views.append({"index": i, **cam.to_json(), "files": dict(sorted(view_files.get(i, {}).items()))})
    return {"format_version": FORMAT_VERSION, "convention": CONVENTION, "views": views, **(extra or {})}


def transforms_json(cameras: list[Camera], view_files: dict[int, dict[str, str]]) -> dict:
    """nerfstudio ``transforms.json``: per-frame intrinsics, OpenGL camera-to-world ``transform_matrix``."""
    out_frames = []
    for i, cam in enumerate(cameras):
        files = view_files.get(i, {})
        fr = {
            "file_path": files.get("rgb", ""),
            "transform_matrix": frames.world_from_cam_cv_to_gl(cam.world_from_cam).tolist(),
            "fl_x": float(cam.K_px[0, 0]),
            "fl_y": float(cam.K_px[1, 1]),
            "cx": float(cam.K_px[0, 2]),
            "cy": float(cam.K_px[1, 2]),
            "w": cam.width,
            "h": cam.height,
        }
        if "depth" in files:
            fr["depth_file_path"] = files["depth"]
        if "mask" in files:
            fr["mask_path"] = files["mask"]
        out_frames.append(fr)
    return {"camera_model": "OPENCV", "frames": out_frames}


@dataclasses.dataclass(frozen=True)
class CameraView:
    """One view of a camera file."""

    world_from_cam: np.ndarray  # [4, 4] OpenCV camera -> world
    image: str  # the view's image path as written in the file ("" when it names none)
    camera: Camera | None  # intrinsics and size too, where the file gives them (None: pose only)
    files: dict[str, str]  # cameras.json: every per-view file; transforms.json: the image's
    name: str | None = None  # cameras.json's optional view name


def _load_json(path: Path, what: str):
    """Decoded JSON of ``path``; FileNotFoundError when missing, InputError for anything that is not JSON."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:  # RecursionError: absurd nesting
        raise InputError(f"{path}: not a JSON {what} ({str(exc)[:200]})") from None
    except OSError as exc:
        raise InputError(f"{path}: unreadable {what} ({exc})") from None


def read_camera_file(path: str | os.PathLike) -> list[CameraView]:
    """The views of a polysense ``cameras.json`` (``views``) or a nerfstudio ``transforms.json`` (``frames``,
    OpenGL camera-to-world, converted to OpenCV). FileNotFoundError when missing, InputError naming the file
    and the problem when it is not one of the two."""
    path = Path(path)
    try:
        data = _load_json(path, "poses file")
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"{path}: poses file not found") from exc
    return parse_camera_file(path, data)


#: Largest magnitude of a pose or intrinsics entry: far beyond any real camera (UTM coordinates are ~1e7 m, focal
#: lengths ~1e4 px), small enough that the products the model takes stay inside float32 (an fx of 1e308 became an
#: infinite focal_frac in a training item).
_MAX_CAMERA_VALUE = 1e9


def _numbers(path: Path, where: str, value, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` (nested JSON lists) as a finite float64 array of ``shape``, or InputError."""
    flat, stack = [], [value]
    while stack and len(flat) <= 64:
        x = stack.pop()
        if isinstance(x, list):
            stack.extend(reversed(x))
        elif isinstance(x, (int, float)) and not isinstance(x, bool):
            flat.append(x)
        else:
            raise InputError(f"{path}: {where} holds {type(x).__name__} {str(x)[:40]!r}, not a number")
    try:
        arr = np.asarray(value, np.float64)
    except (ValueError, OverflowError) as exc:  # ragged nesting, ints beyond float range
        raise InputError(f"{path}: {where} is not a {'x'.join(map(str, shape))} matrix ({str(exc)[:80]})") from None
    if arr.shape != shape:
        raise InputError(f"{path}: {where} has shape {list(arr.shape)}, expected {list(shape)}")
    if not np.isfinite(arr).all():
        raise InputError(f"{path}: {where} holds NaN or infinite values")
    if np.abs(arr).max(initial=0.0) > _MAX_CAMERA_VALUE:
        raise InputError(f"{path}: {where} holds values beyond {_MAX_CAMERA_VALUE:g} (a corrupt or misread file)")
    return arr


def _pixels(path: Path, where: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 1 <= value <= 1 << 20 or value % 1:
        raise InputError(f"{path}: {where} is {str(value)[:40]!r}, not a positive whole number of pixels")
    return int(value)


def _camera(path: Path, where: str, K, world_from_cam: np.ndarray, width, height) -> Camera:
    K = _numbers(path, f"{where} K", K, (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{path}: {where} K has focal lengths {K[0, 0]}, {K[1, 1]}; they must be > 0")
    return Camera(K, world_from_cam, _pixels(path, f"{where} width", width), _pixels(path, f"{where} height", height))


def _is_path(value) -> bool:
    return isinstance(value, str) and "\x00" not in value


def _strings(path: Path, where: str, value) -> dict[str, str]:
    if not isinstance(value, dict) or not all(isinstance(k, str) and _is_path(v) for k, v in value.items()):
        raise InputError(f"{path}: {where} files must map names to paths (strings), got {str(value)[:60]!r}")
    return dict(value)


def parse_camera_file(path: Path, data: object) -> list[CameraView]:
    """:func:`read_camera_file` on already decoded JSON (``path`` only names the file in errors).

    Every pose is a finite [4,4] array, every K a finite [3,3] with positive focal lengths (entries at most 1e9 in
    magnitude), every size a positive whole number, every file map strings to strings; anything else raises
    InputError."""
    if isinstance(data, dict) and isinstance(data.get("views"), list):  # polysense cameras.json
        out = []
        for k, v in enumerate(data["views"]):
            if not isinstance(v, dict) or "world_from_cam" not in v:
                raise InputError(f"{path}: view {k} has no world_from_cam")
            T = _numbers(path, f"view {k} world_from_cam", v["world_from_cam"], (4, 4))
            files = _strings(path, f"view {k}", v.get("files", {}))
            camera = None
            if all(key in v for key in ("K", "width", "height")):
                try:
                    camera = _camera(path, f"view {k}", v["K"], T, v["width"], v["height"])
                except InputError as exc:
                    raise InputError(f"{path}: view {k} has a bad K, width or height ({exc})") from None
            name = v.get("name")
            out.append(CameraView(T, files.get("rgb", ""), camera, files, name if isinstance(name, str) else None))
        return out
    if isinstance(data, dict) and isinstance(data.get("frames"), list):  # nerfstudio transforms.json
        out = []
        for k, f in enumerate(data["frames"]):
            if not isinstance(f, dict) or "transform_matrix" not in f:
                raise InputError(f"{path}: frame {k} has no transform_matrix")
            gl = _numbers(path, f"frame {k} transform_matrix", f["transform_matrix"], (4, 4))
            T = frames.world_from_cam_gl_to_cv(gl)
            image = f.get("file_path", "")
            if not _is_path(image):
                raise InputError(f"{path}: frame {k} file_path is {str(image)[:40]!r}, not a path")
            out.append(CameraView(T, image, _transforms_camera(path, k, f, T), {"rgb": image} if image else {}))
        return out
    raise InputError(f"{path}: neither a polysense cameras.json ('views') nor a nerfstudio transforms.json ('frames')")


def _transforms_camera(path: Path, k: int, frame: dict, world_from_cam: np.ndarray) -> Camera | None:
    """A transforms.json frame's camera when it carries per-frame intrinsics (as :func:`transforms_json` writes)."""
    if not all(key in frame for key in ("fl_x", "fl_y", "cx", "cy", "w", "h")):
        return None
    K = [[frame["fl_x"], 0, frame["cx"]], [0, frame["fl_y"], frame["cy"]], [0, 0, 1]]
    try:
        return _camera(path, f"frame {k}", K, world_from_cam, frame["w"], frame["h"])
    except InputError as exc:
        raise InputError(f"{path}: frame {k} has bad intrinsics or size ({exc})") from None


def read_cameras(object_dir: str | os.PathLike) -> tuple[list[Camera], list[dict[str, str]]]:
    """Cameras and per-view file maps of one object folder (its cameras.json; every view must have K and size)."""
    path = Path(object_dir) / "cameras.json"
    views = parse_camera_file(path, _load_json(path, "cameras.json"))
    if any(v.camera is None for v in views):
        raise InputError(f"{path}: malformed cameras.json (a view lacks K, width or height)")
    return [v.camera for v in views], [v.files for v in views]


def append_jsonl(path: str | os.PathLike, record: dict | list[dict]) -> None:
    """Append one line (a list: one line per record, in one write) and fsync; a torn last line (killed
    mid-write) is ignored by :func:`read_jsonl`."""
    records = record if isinstance(record, list) else [record]
    line = "".join(json.dumps(r, default=_json_default) + "\n" for r in records)
    with open(path, "a") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The decoded lines of a JSON-lines file; a line that does not decode (a torn write from a killed run, cut
    inside a UTF-8 sequence or the JSON, or garbage) is skipped."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for raw in path.read_bytes().splitlines():
        raw = raw.strip()
        if not raw:
            continue
        try:
            out.append(json.loads(raw.decode("utf-8")))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
            continue
    return out


def _manifest(root: Path) -> list[tuple[str, Path]]:
    """(uid, object folder) of every manifest record; InputError naming the manifest for a record that decodes
    but is not an object with a string uid and dir (torn lines of a killed run are skipped by read_jsonl)."""
    path = root / "manifest.jsonl"
    out = []
    for r in read_jsonl(path):
        if isinstance(r, dict) and "shard" in r:  # an object of a shard: list_shards
            continue
        uid = r.get("uid") if isinstance(r, dict) else None
        folder = r.get("dir", uid) if isinstance(r, dict) else None
        if not isinstance(uid, str) or not isinstance(folder, str) or not folder or "\x00" in folder:
            raise InputError(f"{path}: a record is not {{'uid': str, 'dir': str}}: {str(r)[:80]!r}")
        out.append((uid, root / folder))
    return out


def _is_dir(path: Path, manifest: Path) -> bool:
    try:
        return path.is_dir()
    except OSError as exc:  # a dir the OS cannot even look up (ENAMETOOLONG, ...)
        raise InputError(f"{manifest}: a record's dir is not a usable path ({exc.strerror})") from None


def finished_uids(root: str | os.PathLike) -> set[str]:
    """uids listed in the manifest whose folder (or shard) exists (the only objects a reader should trust)."""
    root = Path(root)
    in_shards = {uid for shard, uids in list_shards(root) for uid in uids}
    return in_shards | {uid for uid, d in _manifest(root) if _is_dir(d, root / "manifest.jsonl")}


def list_shards(root: str | os.PathLike) -> list[tuple[Path, set[str]]]:
    """(shard file, uids to read from it) of a webdataset-format dataset (``core/shards.py``), in manifest order.

    A record ``{"uid", "shard": "shards/shard-NNNNNN.tar"}`` lists an object of a shard; the shard must exist.
    An object listed more than once (``--overwrite``, a resumed run) is read from its last record only.
    Empty for a folder-format dataset."""
    root = Path(root)
    path = root / "manifest.jsonl"
    last: dict[str, str] = {}
    for r in read_jsonl(path):
        shard = r.get("shard") if isinstance(r, dict) else None
        if shard is None:
            continue
        if not isinstance(shard, str) or not shard or "\x00" in shard or not isinstance(r.get("uid"), str):
            raise InputError(f"{path}: a shard record is not {{'uid': str, 'shard': str}}: {str(r)[:80]!r}")
        last.pop(r["uid"], None)  # re-insert: dict order becomes the order of last records
        last[r["uid"]] = shard
    out: dict[str, set[str]] = {}
    for uid, shard in last.items():
        out.setdefault(shard, set()).add(uid)
    shards = []
    for shard, uids in out.items():
        try:
            ok = (root / shard).is_file()
        except OSError as exc:
            raise InputError(f"{path}: a record's shard is not a usable path ({exc.strerror})") from None
        if ok:
            shards.append((root / shard, uids))
    return shards


def list_objects(root: str | os.PathLike) -> list[Path]:
    """Finished object folders of a dataset, in manifest order (duplicates from reruns collapsed)."""
    root = Path(root)
    seen, out = set(), []
    for uid, d in _manifest(root):
        if uid not in seen and _is_dir(d, root / "manifest.jsonl"):
            seen.add(uid)
            out.append(d)
    return out
