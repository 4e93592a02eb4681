"""View preparation: an input image -> what the network sees (the training recipe, see model/training/data.py).

Load as sRGB in [0, 1] (core/image_io.py), composite RGBA over the fixed grey background, pad to a square with
that grey, box-resize to the model's ``image_size``. :class:`PreparedView` keeps what is needed to map predicted
intrinsics back to the original image's pixel grid (undoing the resize and padding).
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from polysense.core.image_io import composite_on_background, load_image
from polysense.model.training.data import FIXED_BACKGROUND_RGB, resize_area

ImageInput = str | os.PathLike | np.ndarray | tuple[np.ndarray, np.ndarray | None]


@dataclasses.dataclass
class PreparedView:
    """One input image after compositing, padding and resizing (what the network sees)."""

    image: np.ndarray  # [S, S, 3] sRGB in [0, 1]
    width: int  # original width (px)
    height: int  # original height (px)
    pad_left: int
    pad_top: int
    side: int  # padded square side in original pixels
    source: str  # file path or "<array i>"


def prepare_view(img: ImageInput, size: int, index: int = 0) -> PreparedView:
    """Load/composite/pad/resize one image (path, [H,W,3|4] array in [0,1], or (rgb, alpha))."""
    if isinstance(img, (str, os.PathLike)):
        rgb, alpha = load_image(img)
        source = str(img)
    elif isinstance(img, tuple):
        rgb, alpha = np.asarray(img[0], np.float32), img[1]
        source = f"<array {index}>"
    else:
        arr = np.asarray(img, dtype=np.float32)
        if arr.ndim == 2:
            arr = np.repeat(arr[..., None], 3, -1)
        if arr.ndim != 3 or arr.shape[2] not in (3, 4):
            raise ValueError(f"model/reconstruction/reconstruct.py: image {index} must be [H,W,3|4], got {arr.shape}")
        rgb, alpha = arr[..., :3], (arr[..., 3] if arr.shape[2] == 4 else None)
        source = f"<array {index}>"
    rgb = np.clip(np.nan_to_num(rgb, nan=0.0), 0.0, 1.0)
    rgb = composite_on_background(rgb, None if alpha is None else np.clip(alpha, 0, 1), FIXED_BACKGROUND_RGB)
    h, w = rgb.shape[:2]
    side = max(h, w)
    left, top = (side - w) // 2, (side - h) // 2
    canvas = np.empty((side, side, 3), np.float32)
    canvas[:] = np.asarray(FIXED_BACKGROUND_RGB, np.float32)
    canvas[top : top + h, left : left + w] = rgb
    return PreparedView(resize_area(canvas, size), w, h, left, top, side, source)
