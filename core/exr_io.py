"""Float32 EXR files through the OpenEXR bindings (no Blender, no OpenCV).

Channel layouts used by polysense:
* depth: one channel ``Z`` (float32, z-distance in world units, +inf where nothing was hit);
* normals: ``R, G, B`` = world-space unit normal x, y, z (0 on background);
* colour / Stokes images: ``R, G, B`` (linear).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def write_exr(path: str | os.PathLike, channels: dict[str, np.ndarray]) -> None:
    """Write float32 channels (each [H,W]) to an uncompressed-ZIP EXR, atomically (tmp + rename)."""
    import OpenEXR

    path = Path(path)
    arrays = {name: np.ascontiguousarray(a, dtype=np.float32) for name, a in channels.items()}
    shapes = {a.shape for a in arrays.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"{path}: all channels must share one [H,W] shape, got {shapes}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    tmp = path.with_name(path.name + ".partial")
    with OpenEXR.File(header, arrays) as f:
        f.write(str(tmp))
    os.replace(tmp, path)


def read_exr(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read every channel of an EXR as float32 [H,W] arrays; raises ValueError naming the file."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such EXR file")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            out: dict[str, np.ndarray] = {}
            for part in f.parts:  # Blender 5 multilayer EXRs are multi-part: one part per pass
                for name, c in part.channels.items():
                    out[name] = np.array(c.pixels, dtype=np.float32)
            return out
    except Exception as exc:  # OpenEXR raises plain RuntimeError/Exception on corrupt input
        raise ValueError(f"{path}: not a readable EXR file ({exc})") from exc


def write_depth_exr(path: str | os.PathLike, depth_z: np.ndarray) -> None:
    """depth_z [H,W] float (z-distance, +inf background) -> EXR channel Z."""
    write_exr(path, {"Z": depth_z})


def read_depth_exr(path: str | os.PathLike) -> np.ndarray:
    chans = read_exr(path)
    if "Z" not in chans:
        raise ValueError(f"{path}: depth EXR has no Z channel (channels: {sorted(chans)})")
    return chans["Z"]


def write_rgb_exr(path: str | os.PathLike, image: np.ndarray) -> None:
    """[H,W,3] float -> EXR channels R, G, B (also used for normals: R,G,B = x,y,z)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"{path}: expected [H,W,3|4], got {image.shape}")
    names = "RGBA"[: image.shape[2]]
    write_exr(path, {c: image[..., i] for i, c in enumerate(names)})


def read_rgb_exr(path: str | os.PathLike) -> np.ndarray:
    """EXR with R, G, B (and optional A) -> [H,W,3|4] float32."""
    chans = read_exr(path)
    names = [c for c in "RGBA" if c in chans]
    if names[:3] != ["R", "G", "B"]:
        raise ValueError(f"{path}: expected R, G, B channels, found {sorted(chans)}")
    return np.stack([chans[c] for c in names], axis=-1)
