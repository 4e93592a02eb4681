"""Loading user images for the model: PNG / JPEG / EXR of any size and bit depth -> float RGB (+ alpha).

Colour space decision: the network is trained on the generator's 8-bit **sRGB-encoded** PNGs, so every image
is returned **sRGB-encoded** in [0, 1]. 8/16-bit PNG and JPEG are already sRGB-encoded and are only scaled (16-bit PNGs at full
precision through pypng: Pillow reduces 16-bit RGB to 8 bits);
EXR files hold linear radiance and are encoded with the sRGB transfer function (after clipping to [0, 1]).
Alpha, when the file has it, is returned separately (straight, not premultiplied) in [0, 1].

A bad file raises :class:`~polysense.core.errors.InputError` naming it; an image declaring more than
:data:`MAX_IMAGE_PIXELS` pixels is refused from its header, before any pixel memory is allocated.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from polysense.core.errors import InputError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".exr", ".bmp", ".tif", ".tiff", ".webp")
#: Largest image accepted (Pillow's decompression-bomb threshold, ~89 MP: a 12k x 7k photo): a float32 RGB copy
#: of it is ~1 GiB. Checked against the declared size in the file's header before decoding.
MAX_IMAGE_PIXELS = 89_478_485


def check_declared_size(path: str | os.PathLike, width: int, height: int) -> None:
    """Raise InputError when a header declares an empty image or one above MAX_IMAGE_PIXELS."""
    if width < 1 or height < 1:
        raise InputError(f"{os.fspath(path)}: the header declares an empty {width}x{height} image")
    if width * height > MAX_IMAGE_PIXELS:
        raise InputError(
            f"{os.fspath(path)}: the header declares {width}x{height} pixels, more than the {MAX_IMAGE_PIXELS:,} "
            "accepted (a decompression bomb or a corrupt header)"
        )


def linear_to_srgb(linear: np.ndarray, dtype=np.float32) -> np.ndarray:
    """sRGB transfer function (IEC 61966-2-1, what Blender's Standard view transform does) on values clipped
    to [0, 1], computed in ``dtype``. The one copy in the project: colour conventions live here."""
    x = np.clip(np.asarray(linear, dtype=dtype), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055).astype(dtype)


def srgb_to_linear(srgb: np.ndarray, dtype=np.float32) -> np.ndarray:
    """Inverse sRGB transfer function on values clipped to [0, 1], computed in ``dtype``."""
    x = np.clip(np.asarray(srgb, dtype=dtype), 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4)).astype(dtype)


def _load_exr(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    from polysense.core import exr_io

    chans = exr_io.read_exr(path)  # raises ValueError naming the file
    names = set(chans)
    if {"R", "G", "B"} <= names:
        rgb = np.stack([chans["R"], chans["G"], chans["B"]], axis=-1)
    elif "Y" in names:
        rgb = np.repeat(chans["Y"][..., None], 3, axis=-1)
    elif len(chans) == 1:
        rgb = np.repeat(next(iter(chans.values()))[..., None], 3, axis=-1)
    else:
        raise InputError(f"{path}: EXR has no R,G,B or Y channels (channels: {sorted(names)})")
    rgb = np.nan_to_num(rgb, nan=0.0, posinf=1.0, neginf=0.0)
    alpha = chans.get("A")
    if alpha is not None:
        alpha = np.clip(np.nan_to_num(alpha, nan=0.0), 0.0, 1.0).astype(np.float32)
    return linear_to_srgb(rgb), alpha


def _png_bit_depth(path: Path) -> int | None:
    """Bit depth from a PNG's IHDR chunk (None if the file is not a PNG); checks the declared size."""
    with open(path, "rb") as fh:
        head = fh.read(26)
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    check_declared_size(path, int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big"))
    return head[24]


def _load_png16(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """16-bit PNGs at full precision through pypng (Pillow reduces 16-bit RGB(A) to 8 bits)."""
    import png

    try:
        width, height, rows, info = png.Reader(filename=str(path)).asDirect()
        arr = np.vstack([np.asarray(r, dtype=np.uint16) for r in rows]).astype(np.float32)
    except (png.Error, OSError, ValueError, EOFError) as exc:  # a truncated/corrupt file
        raise InputError(f"{path}: not a readable image ({exc})") from exc
    planes = int(info["planes"])
    arr = arr.reshape(height, width, planes) / float((1 << int(info["bitdepth"])) - 1)
    grey = planes in (1, 2)
    rgb = np.repeat(arr[..., :1], 3, axis=-1) if grey else arr[..., :3]
    alpha = arr[..., -1] if planes in (2, 4) else None
    return np.ascontiguousarray(rgb), None if alpha is None else np.ascontiguousarray(alpha)


def _load_pil(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            check_declared_size(path, *im.size)
            im.load()
            mode = im.mode
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                arr = np.asarray(im, dtype=np.float64)
                peak = 65535.0 if mode.startswith("I;16") or arr.max(initial=0) > 255 else 255.0
                grey = np.clip(arr / peak, 0.0, 1.0).astype(np.float32)
                return np.repeat(grey[..., None], 3, axis=-1), None
            if mode == "F":
                grey = np.clip(np.asarray(im, dtype=np.float32), 0.0, 1.0)
                return np.repeat(grey[..., None], 3, axis=-1), None
            has_alpha = mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in im.info)
            im = im.convert("RGBA" if has_alpha else "RGB")
            arr = np.asarray(im, dtype=np.float32) / 255.0
    except InputError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise InputError(f"{path}: not a readable image ({exc})") from exc
    if has_alpha:
        return np.ascontiguousarray(arr[..., :3]), np.ascontiguousarray(arr[..., 3])
    return arr, None


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file, from its header where PIL reads it (nothing decoded), else by
    :func:`load_image` (EXR); the same errors as :func:`load_image`."""
    path = Path(path)
    if path.suffix.lower() != ".exr" and path.is_file() and path.stat().st_size > 0:
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as im:
                return int(im.size[0]), int(im.size[1])
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
            pass  # load_image names the problem
    rgb, _ = load_image(path)
    return int(rgb.shape[1]), int(rgb.shape[0])


def load_image(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Load one image file.

    Returns ``(rgb, alpha)``: rgb [H,W,3] float32 sRGB-encoded in [0,1]; alpha [H,W] float32 in [0,1] or None.
    Raises FileNotFoundError for a missing file and InputError naming the file for an unreadable/corrupt one.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such image file")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: empty image file")
    if path.suffix.lower() == ".exr":
        rgb, alpha = _load_exr(path)
    elif _png_bit_depth(path) == 16:
        rgb, alpha = _load_png16(path)
    else:
        rgb, alpha = _load_pil(path)
    if rgb.ndim != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise InputError(f"{path}: decoded to an unusable shape {rgb.shape}")
    if not np.isfinite(rgb).all():
        raise InputError(f"{path}: image contains non-finite values")
    return rgb.astype(np.float32), alpha


def composite_on_background(
    rgb: np.ndarray, alpha: np.ndarray | None, background_rgb: tuple[float, float, float]
) -> np.ndarray:
    """Straight-alpha composite [H,W,3] over a constant colour (in the image's own encoding)."""
    if alpha is None:
        return rgb
    bg = np.asarray(background_rgb, dtype=np.float32)
    return (rgb * alpha[..., None] + bg * (1.0 - alpha[..., None])).astype(np.float32)
