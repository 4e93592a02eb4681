"""Fuzz the image readers: core.image_io.load_image (PNG / JPEG / EXR / BMP / TIFF / WEBP, what
``polysense reconstruct`` and the add-on's Reconstruct read) and core.exr_io.read_exr / read_depth_exr.

Seeds: images of odd sizes (1x1 to 17x13) in every layout a user may hand in (grey, grey+alpha, RGB, RGBA,
palette with and without transparency, 1/2/4/8/16-bit PNG through pypng, 8-bit through Pillow, 16-bit grey
TIFF, float TIFF, JPEG grey/RGB/CMYK, EXR RGB / RGBA / Y / a lone Z channel with NaN, inf and negative
values), written by core.exr_io.write_exr, pypng and Pillow. Mutations: byte-level edits favouring the header
(IHDR, JPEG markers, EXR attributes), truncation. Unmutated files must decode to the pixels written (pypng's
own decode for PNG, the values written for EXR, within 1/255 for 8 bits); every result is [H,W,3] float32
in [0, 1] with an optional [H,W] alpha in [0, 1], never NaN.
"""

from __future__ import annotations

import numpy as np
import pytest
from fuzz_seeds import exr_bytes, pil_bytes, png_bytes
from fuzz_support import (
    NAME_KINDS,
    ContractViolation,
    assert_finite,
    fuzz_settings,
    mutated_bytes,
    odd_name,
    run_reader,
    scratch_dir,
    write_case,
)
from hypothesis import given
from hypothesis import strategies as st

from polysense.core import exr_io
from polysense.core.image_io import linear_to_srgb, load_image

pytestmark = pytest.mark.slow  # the quick form is a few seconds to a minute: make test runs it, test-quick not
WORK = scratch_dir("img")
LAYOUTS = ("png_L", "png_LA", "png_RGB", "png_RGBA", "png_P", "png_P_trns", "png_1", "pypng", "tiff_I16",
           "tiff_F", "jpeg_L", "jpeg_RGB", "jpeg_CMYK", "bmp_RGB", "webp_RGBA", "exr_RGB", "exr_RGBA", "exr_Y",
           "exr_Z", "exr_YA")  # fmt: skip
EXR_VALUES = (np.nan, np.inf, -np.inf, -1.0, 0.0, 0.5, 1.0, 7.5, 1e30)
DECLARED_SIZES = ((0, 3), (3, 0), (65500, 65500), (100000, 1000), (2**31 - 1, 2**31 - 1), (40000, 40000))


def with_declared_size(data: bytes, width: int, height: int) -> bytes:
    """The same file with its header's image size replaced (PNG IHDR with a valid CRC, JPEG SOF, EXR
    dataWindow); other formats unchanged."""
    import struct
    import zlib

    out = bytearray(data)
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        out[16:24] = struct.pack(">II", width, height)
        out[29:33] = struct.pack(">I", zlib.crc32(bytes(out[12:29])))
    elif data[:2] == b"\xff\xd8":
        for marker in (b"\xff\xc0", b"\xff\xc2"):
            k = data.find(marker)
            if k > 0:
                out[k + 5 : k + 9] = struct.pack(">HH", min(height, 65535), min(width, 65535))
                break
    else:
        k = data.find(b"dataWindow\x00box2i\x00\x10\x00\x00\x00")
        if k >= 0:
            k += len(b"dataWindow\x00box2i\x00\x10\x00\x00\x00")
            out[k : k + 16] = struct.pack("<iiii", 0, 0, max(width - 1, -1), max(height - 1, -1))
    return bytes(out)


@st.composite
def images(draw):
    """(suffix, file bytes, expected (rgb, alpha) or None when no exact oracle applies)."""
    layout = draw(st.sampled_from(LAYOUTS))
    w, h = draw(st.integers(1, 17)), draw(st.integers(1, 13))
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    u8 = lambda c: rng.integers(0, 256, size=(h, w, c), dtype=np.uint8)  # noqa: E731
    kind, _, mode = layout.partition("_")
    expected = None
    if layout == "pypng":
        bitdepth = draw(st.sampled_from((1, 2, 4, 8, 16)))
        greyscale = bitdepth < 8 or draw(st.booleans())
        alpha = bitdepth >= 8 and draw(st.booleans())
        planes = (1 if greyscale else 3) + alpha
        arr = rng.integers(0, 1 << bitdepth, size=(h, w, planes))
        data = png_bytes(arr, bitdepth, greyscale, alpha)
        scaled = arr / float((1 << bitdepth) - 1)
        rgb = np.repeat(scaled[..., :1], 3, -1) if greyscale else scaled[..., :3]
        expected = (rgb, scaled[..., -1] if alpha else None)
        suffix = ".png"
    elif kind == "png":
        if mode in ("L", "1"):
            arr = u8(1)[..., 0] if mode == "L" else u8(1)[..., 0] > 127
            data = pil_bytes(arr, mode, "PNG")
            grey = arr.astype(np.float64) / (255.0 if mode == "L" else 1.0)
            expected = (np.repeat(grey[..., None], 3, -1), None)
        elif mode in ("P", "P_trns"):
            arr = rng.integers(0, 4, size=(h, w), dtype=np.uint8)
            palette = rng.integers(0, 256, size=(4, 3), dtype=np.uint8)
            from PIL import Image

            im = Image.fromarray(arr, "P")
            im.putpalette(palette.ravel().tolist())
            kw = {"transparency": 1} if mode == "P_trns" else {}
            import io

            buf = io.BytesIO()
            im.save(buf, format="PNG", **kw)
            data = buf.getvalue()
            rgb = palette[arr] / 255.0
            expected = (rgb, (arr != 1).astype(np.float64) if mode == "P_trns" else None)
        else:
            arr = u8(len(mode))
            data = pil_bytes(arr if len(mode) > 1 else arr[..., 0], mode, "PNG")
            f = arr / 255.0
            grey = mode.startswith("L")
            rgb = np.repeat(f[..., :1], 3, -1) if grey else f[..., :3]
            expected = (rgb, f[..., -1] if mode.endswith("A") else None)
        suffix = ".png"
    elif kind == "tiff":
        if mode == "I16":
            arr = rng.integers(0, 65536, size=(h, w)).astype(np.uint16)
            data = pil_bytes(arr, "I;16", "TIFF")
            expected = (np.repeat((arr / 65535.0)[..., None], 3, -1), None)
        else:
            arr = rng.uniform(-0.5, 1.5, size=(h, w)).astype(np.float32)
            data = pil_bytes(arr, "F", "TIFF")
            expected = (np.repeat(np.clip(arr, 0, 1)[..., None], 3, -1), None)
        suffix = ".tif"
    elif kind in ("jpeg", "bmp", "webp"):
        arr = u8({"L": 1, "RGB": 3, "CMYK": 4, "RGBA": 4}[mode])
        fmt = {"jpeg": "JPEG", "bmp": "BMP", "webp": "WEBP"}[kind]
        data = pil_bytes(
            arr if mode != "L" else arr[..., 0], mode, fmt, **({"lossless": True} if kind == "webp" else {})
        )
        if kind == "bmp":
            expected = (arr / 255.0, None)
        suffix = {"jpeg": ".jpg", "bmp": ".bmp", "webp": ".webp"}[kind]
    else:  # exr
        names = {"RGB": "RGB", "RGBA": "RGBA", "Y": "Y", "Z": "Z", "YA": "YA"}[mode]
        vals = rng.uniform(0, 1, size=(len(names), h, w)).astype(np.float32)
        for _ in range(draw(st.integers(0, 3))):
            vals[draw(st.integers(0, len(names) - 1)), draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1))] = draw(
                st.sampled_from(EXR_VALUES)
            )
        chans = dict(zip(names, vals))
        data = exr_bytes(chans)
        if "R" in chans:
            lin = np.stack([chans[c] for c in "RGB"], -1)
        else:
            lin = np.repeat(chans["Y" if "Y" in chans else "Z"][..., None], 3, -1)
        lin = np.nan_to_num(lin, nan=0.0, posinf=1.0, neginf=0.0)
        alpha = chans.get("A")
        expected = (linear_to_srgb(lin), None if alpha is None else np.clip(np.nan_to_num(alpha, nan=0.0), 0, 1))
        suffix = ".exr"
    mutated = data
    if draw(st.integers(0, 9)) == 0:  # the header's declared size: zero, huge (a decompression bomb), 2^31 - 1
        mutated = with_declared_size(data, *draw(st.sampled_from(DECLARED_SIZES)))
    ops = draw(st.sampled_from((0, 0, 1, 2, 4)))
    mutated = draw(mutated_bytes(mutated, hot=64, max_ops=ops))
    return suffix, mutated, expected if mutated == data else None, (h, w)


def validate(expected, shape):
    def check(result) -> None:
        rgb, alpha = result
        if rgb.dtype != np.float32 or rgb.ndim != 3 or rgb.shape[2] != 3 or min(rgb.shape[:2]) < 1:
            raise ContractViolation(f"rgb has dtype {rgb.dtype} shape {rgb.shape}, expected float32 [H,W,3]")
        assert_finite("rgb", rgb)
        if rgb.min() < 0 or rgb.max() > 1:
            raise ContractViolation(f"rgb outside [0, 1]: {rgb.min()} .. {rgb.max()}")
        if alpha is not None:
            if alpha.shape != rgb.shape[:2]:
                raise ContractViolation(f"alpha shape {alpha.shape} does not match rgb {rgb.shape}")
            assert_finite("alpha", alpha)
            if alpha.min() < 0 or alpha.max() > 1:
                raise ContractViolation(f"alpha outside [0, 1]: {alpha.min()} .. {alpha.max()}")
        if expected is not None:
            if rgb.shape[:2] != shape:
                raise ContractViolation(f"decoded {rgb.shape[:2]}, the file holds {shape}")
            np.testing.assert_allclose(rgb, expected[0], atol=1 / 510, err_msg="rgb differs from the pixels written")
            if (alpha is None) != (expected[1] is None):
                raise ContractViolation(f"alpha {'lost' if alpha is None else 'invented'}")
            if alpha is not None:
                np.testing.assert_allclose(alpha, expected[1], atol=1 / 510, err_msg="alpha differs")

    return check


@fuzz_settings(quick=400, long=20000)
@given(case=images(), name_kind=NAME_KINDS)
def test_load_image(case, name_kind):
    suffix, data, expected, shape = case
    path = write_case(WORK / "case", odd_name("image", suffix, name_kind), data)
    run_reader(lambda: load_image(path), [path], validate(expected, shape), valid_input=expected is not None)


EXR_SEED_CHANNELS = ({"Z": np.full((5, 4), 1.5, np.float32)}, {c: np.eye(6, 3, dtype=np.float32) for c in "RGB"})


@fuzz_settings(quick=150, long=8000)
@given(which=st.sampled_from((0, 1)), ops=st.sampled_from((1, 2, 4)), data=st.data())
def test_read_exr(which, ops, data):
    seed = exr_bytes(EXR_SEED_CHANNELS[which])
    blob = data.draw(mutated_bytes(seed, hot=min(len(seed), 400), max_ops=ops))
    path = write_case(WORK / "exr", "depth.exr", blob)

    def check(chans):
        shapes = {a.shape for a in chans.values()}
        if not chans or len(shapes) != 1 or len(next(iter(shapes))) != 2:
            raise ContractViolation(f"channels of shapes {shapes}")
        for a in chans.values():
            if a.dtype != np.float32:
                raise ContractViolation(f"channel dtype {a.dtype}")

    chans = run_reader(lambda: exr_io.read_exr(path), [path], check)
    if chans is not None and which == 0:
        run_reader(lambda: exr_io.read_depth_exr(path), [path], lambda d: assert_finite("depth", d, allow_inf=True))
