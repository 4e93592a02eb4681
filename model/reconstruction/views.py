"""View preparation: an input image -> what the network sees (the training recipe, see model/training/data.py).

Load as sRGB in [0, 1] (core/image_io.py), composite RGBA over the fixed grey background, pad to a square with
that grey, box-resize to the model's ``image_size``. :class:`PreparedView` keeps what is needed to map predicted
intrinsics back to the original image's pixel grid (undoing the resize and padding).

A sensor checkpoint's extra channels (:func:`sensor_channels`, from a :class:`ViewSensors`) are padded exactly as
the RGB is, with zeros ("no signal"), then resized like training resizes them: DoLP and AoLP nearest-centre,
then training's own formula (``polarization_channels``); a sparse LiDAR depth image reduced to the nearest
return per model pixel through training's projection (``sparse_depth_image``). Training centre-crops its
(square, in the datasets) views where inference pads, so for a square image both give the same channels.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from polysense.core.errors import InputError
from polysense.core.image_io import composite_on_background, load_image
from polysense.model.training.data import (
    FIXED_BACKGROUND_RGB,
    _read_single_channel_exr,
    polarization_channels,
    resize_area,
    resize_nearest,
    sparse_depth_image,
)

ImageInput = str | os.PathLike | np.ndarray | tuple[np.ndarray, np.ndarray | None]
SensorImage = str | os.PathLike | np.ndarray  # a single-channel EXR file or an [H, W] array


@dataclasses.dataclass(frozen=True)
class ViewSensors:
    """One view's sensor images, each at the view image's own pixel grid (H x W); None: not given."""

    dolp: SensorImage | None = None
    """Degree of linear polarization [H, W] in [0, 1] (the generator's ``polarization/*_dolp.exr``)."""
    aolp_rad: SensorImage | None = None
    """Angle of linear polarization [H, W], radians (the generator's ``polarization/*_aolp.exr``)."""
    lidar_depth_z: SensorImage | None = None
    """Sparse LiDAR depth image [H, W]: z-depth (dataset units, the view's OpenCV camera) of the return in each
    pixel; 0 or +inf where there is none."""

    def given(self) -> tuple[str, ...]:
        """The inputs given, by name (``dolp``, ``aolp``, ``lidar_depth``)."""
        names = {"dolp": self.dolp, "aolp": self.aolp_rad, "lidar_depth": self.lidar_depth_z}
        return tuple(k for k, v in names.items() if v is not None)


#: The inputs each sensor's channels are made from (names as :meth:`ViewSensors.given` and the CLI flags spell them).
SENSOR_INPUTS = {"polarization": ("dolp", "aolp"), "lidar": ("lidar_depth",)}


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
    extras: np.ndarray | None = None  # [S, S, E] sensor channels after RGB (model/training/data.py); None: RGB only


def prepare_view(
    img: ImageInput,
    size: int,
    index: int = 0,
    sensors: ViewSensors | None = None,
    channels: tuple[str, ...] = (),
) -> PreparedView:
    """Load/composite/pad/resize one image (path, [H,W,3|4] array in [0,1], or (rgb, alpha)); with ``channels``
    (a sensor checkpoint's sensors) also its extra channels from ``sensors`` (:func:`sensor_channels`)."""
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
    view = PreparedView(resize_area(canvas, size), w, h, left, top, side, source)
    if channels:
        view.extras = sensor_channels(sensors or ViewSensors(), channels, view, index)
    return view


def _sensor_image(value: SensorImage, what: str, view: PreparedView, index: int, depth: bool = False) -> np.ndarray:
    """``value`` as a float32 [H, W] array at the view's size, finite (``depth``: no NaN or negative values, inf
    allowed); else InputError naming the file (ValueError naming the array)."""
    if isinstance(value, (str, os.PathLike)):
        path = Path(value)
        if not path.is_file():
            raise InputError(f"{path}: no such {what} file (view {index}, {view.source})")
        arr, name, error = _read_single_channel_exr(path), str(path), InputError
    else:
        arr, name, error = np.asarray(value, np.float32), f"<{what} array of view {index}>", ValueError
        if arr.ndim == 3 and arr.shape[2] == 1:
            arr = arr[..., 0]
        if arr.ndim != 2:
            raise ValueError(f"{name}: {what} must be an [H, W] array, got shape {arr.shape}")
    if arr.shape != (view.height, view.width):
        raise error(
            f"{name}: {what} is {arr.shape[1]}x{arr.shape[0]} px, the image {view.source} is {view.width}x{view.height}"
        )
    if depth:
        bad = np.isnan(arr) | (arr < 0)
        problem = "NaN or negative values (0 or inf mark pixels without a return)"
    else:
        bad, problem = ~np.isfinite(arr), "NaN or infinite values"
    if bad.any():
        raise error(f"{name}: {what} holds {int(bad.sum())} {problem}")
    return arr


def _pad_square(arr: np.ndarray, view: PreparedView) -> np.ndarray:
    """[H, W] -> [side, side] placed as :func:`prepare_view` places the RGB, zeros elsewhere ("no signal")."""
    canvas = np.zeros((view.side, view.side), np.float32)
    canvas[view.pad_top : view.pad_top + view.height, view.pad_left : view.pad_left + view.width] = arr
    return canvas


def _lidar_channels(depth_z: np.ndarray, view: PreparedView, size: int) -> np.ndarray:
    """[size, size, 2] (depth_z / 4 of the nearest return, hit flag) from a padded [side, side] depth image.

    Each return becomes a point at its pixel centre (camera K = identity on the padded pixel grid) and goes
    through training's projection into the model's grid, so the nearest return per model pixel wins as it does
    for a scan's points (identical to training when ``side`` is a multiple of ``size``; otherwise a source pixel
    straddling a model-pixel border counts in the one its centre falls in)."""
    y, x = np.nonzero(np.isfinite(depth_z) & (depth_z > 0))
    z = depth_z[y, x].astype(np.float64)
    points_cam = np.stack([(x + 0.5) * z, (y + 0.5) * z, z], -1)
    K_model_px = np.diag([size / view.side, size / view.side, 1.0])
    return sparse_depth_image(points_cam, K_model_px, np.eye(4), size)


def sensor_channels(sensors: ViewSensors, channels: tuple[str, ...], view: PreparedView, index: int = 0) -> np.ndarray:
    """The extra input channels [S, S, E] of ``channels`` (sensor names, polarization before lidar) for a view
    prepared by :func:`prepare_view` (S its model size).

    Polarization: DoLP and AoLP padded with zeros as the RGB is, nearest-resized, then
    ``polarization_channels`` (DoLP, cos 2 AoLP DoLP, sin 2 AoLP DoLP). LiDAR: the depth image padded with 0
    (no return), then the nearest return per model pixel (:func:`_lidar_channels`). A missing, unreadable,
    wrongly sized or non-finite file (for depth: NaN or negative) raises InputError naming it."""
    size = view.image.shape[0]
    out = []
    for sensor in channels:
        if sensor not in SENSOR_INPUTS:
            raise ValueError(f"unknown sensor {sensor!r}; expected one of {list(SENSOR_INPUTS)}")
        missing = [n for n in SENSOR_INPUTS[sensor] if n not in sensors.given()]
        if missing:
            raise ValueError(f"view {index} ({view.source}): the {sensor} channels need {', '.join(missing)}")
        if sensor == "polarization":
            dolp = _sensor_image(sensors.dolp, "DoLP", view, index)
            aolp = _sensor_image(sensors.aolp_rad, "AoLP", view, index)
            resized = [resize_nearest(_pad_square(a, view), size) for a in (dolp, aolp)]
            out.append(polarization_channels(*resized))
        else:
            depth = _sensor_image(sensors.lidar_depth_z, "LiDAR depth", view, index, depth=True)
            out.append(_lidar_channels(_pad_square(depth, view), view, size))
    return np.concatenate(out, -1).astype(np.float32) if out else np.zeros((size, size, 0), np.float32)
