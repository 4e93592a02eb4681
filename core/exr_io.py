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

from polysense.core.atomic_write import atomic_path
from polysense.core.errors import InputError


def write_exr(path: str | os.PathLike, channels: dict[str, np.ndarray]) -> None:
    """Write float32 channels (each [H,W]) to an uncompressed-ZIP EXR, atomically (tmp + rename)."""
    import OpenEXR

    path = Path(path)
    arrays = {name: np.ascontiguousarray(a, dtype=np.float32) for name, a in channels.items()}
    shapes = {a.shape for a in arrays.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"{path}: all channels must share one [H,W] shape, got {shapes}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp, OpenEXR.File(header, arrays) as f:
        f.write(os.fsencode(tmp))  # bytes: a path that is not valid UTF-8 cannot pass as str


def read_exr(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read every channel of an EXR as float32 [H,W] arrays (values as stored: NaN and inf included).

    Raises InputError naming the file for a corrupt file, or one whose header declares more than
    ``image_io.MAX_IMAGE_PIXELS`` pixels in a part (checked from the header, before pixels are allocated)."""
    import OpenEXR

    from polysense.core.image_io import check_declared_size

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such EXR file")
    try:
        declared = []  # per part: (channel names, [H, W])
        with OpenEXR.File(os.fsencode(path), header_only=True) as f:
            for part in f.parts:
                lo, hi = (np.asarray(c, np.int64) for c in part.header["dataWindow"])
                width, height = int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)
                check_declared_size(path, width, height)
                declared.append(({c.name for c in part.header["channels"]}, (height, width)))
        out: dict[str, np.ndarray] = {}
        with OpenEXR.File(os.fsencode(path), separate_channels=True) as f:
            # The bindings print a warning and drop a part whose pixels fail to decode: compare with the header.
            read = [{name: c.pixels for name, c in part.channels.items()} for part in f.parts]
            for (names, shape), chans in zip(declared, read):
                if set(chans) != names:
                    raise InputError(f"{path}: pixel data unreadable (truncated or corrupt EXR)")
                for name, pixels in chans.items():
                    if np.shape(pixels) != shape:
                        raise InputError(f"{path}: channel {name!r} is subsampled {np.shape(pixels)}; not supported")
                    out[name] = np.array(pixels, dtype=np.float32)  # Blender 5 multilayer EXRs: one part per pass
            if len(read) != len(declared) or not out:
                raise InputError(f"{path}: pixel data unreadable (truncated or corrupt EXR, or no channels)")
        return out
    except InputError:
        raise
    except Exception as exc:  # OpenEXR raises plain RuntimeError/Exception on corrupt input
        raise InputError(f"{path}: not a readable EXR file ({exc})") from exc


def write_depth_exr(path: str | os.PathLike, depth_z: np.ndarray) -> None:
    """depth_z [H,W] float (z-distance, +inf background) -> EXR channel Z."""
    write_exr(path, {"Z": depth_z})


def read_depth_exr(path: str | os.PathLike) -> np.ndarray:
    chans = read_exr(path)
    if "Z" not in chans:
        raise InputError(f"{path}: depth EXR has no Z channel (channels: {sorted(chans)})")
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
        raise InputError(f"{path}: expected R, G, B channels, found {sorted(chans)}")
    return np.stack([chans[c] for c in names], axis=-1)
