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

An object folder is written under ``<root>/.tmp/`` and renamed into place when complete; it is listed in
the manifest only after the rename, so a listed object is always whole.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from polysense.core import frames
from polysense.core.cameras import Camera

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
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, default=_json_default)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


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


def read_cameras(object_dir: str | os.PathLike) -> tuple[list[Camera], list[dict[str, str]]]:
    """Cameras and per-view file maps of one object folder."""
    path = Path(object_dir) / "cameras.json"
    try:
        data = json.loads(path.read_text())
        views = data["views"]
        return [Camera.from_json(v) for v in views], [v.get("files", {}) for v in views]
    except FileNotFoundError:
        raise
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"{path}: malformed cameras.json ({exc})") from exc


def append_jsonl(path: str | os.PathLike, record: dict) -> None:
    """Append one line and fsync; a torn last line (killed mid-write) is ignored by :func:`read_jsonl`."""
    line = json.dumps(record, default=_json_default) + "\n"
    with open(path, "a") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # torn write from a killed run
    return out


def finished_uids(root: str | os.PathLike) -> set[str]:
    """uids listed in the manifest whose folder exists (the only objects a reader should trust)."""
    root = Path(root)
    return {r["uid"] for r in read_jsonl(root / "manifest.jsonl") if (root / r.get("dir", r["uid"])).is_dir()}


def list_objects(root: str | os.PathLike) -> list[Path]:
    """Finished object folders of a dataset, in manifest order (duplicates from reruns collapsed)."""
    root = Path(root)
    seen, out = set(), []
    for r in read_jsonl(root / "manifest.jsonl"):
        d = root / r.get("dir", r["uid"])
        if r["uid"] not in seen and d.is_dir():
            seen.add(r["uid"])
            out.append(d)
    return out
