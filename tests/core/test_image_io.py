"""Image loading: PNG 8/16-bit, greyscale, RGBA, JPEG, EXR, corrupt files."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from polysense.core import exr_io
from polysense.core.image_io import composite_on_background, image_size, linear_to_srgb, load_image, srgb_to_linear


def test_png_rgb_8bit(tmp_path, rng):
    arr = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)
    Image.fromarray(arr).save(tmp_path / "a.png")
    rgb, alpha = load_image(tmp_path / "a.png")
    assert rgb.shape == (7, 9, 3) and rgb.dtype == np.float32 and alpha is None
    np.testing.assert_allclose(rgb, arr / 255.0, atol=1e-6)


def test_png_rgba_and_composite(tmp_path, rng):
    arr = rng.integers(0, 256, (5, 6, 4), dtype=np.uint8)
    Image.fromarray(arr, "RGBA").save(tmp_path / "a.png")
    rgb, alpha = load_image(tmp_path / "a.png")
    np.testing.assert_allclose(alpha, arr[..., 3] / 255.0, atol=1e-6)
    out = composite_on_background(rgb, alpha, (1.0, 0.0, 0.0))
    np.testing.assert_allclose(out[..., 1], rgb[..., 1] * alpha, atol=1e-6)


def test_png_grey_8_and_16bit(tmp_path, rng):
    g8 = rng.integers(0, 256, (4, 5), dtype=np.uint8)
    Image.fromarray(g8, "L").save(tmp_path / "g8.png")
    rgb, _ = load_image(tmp_path / "g8.png")
    np.testing.assert_allclose(rgb, np.repeat((g8 / 255.0)[..., None], 3, -1), atol=1e-6)
    g16 = rng.integers(0, 65536, (4, 5)).astype(np.uint16)
    Image.fromarray(g16).save(tmp_path / "g16.png")  # uint16 -> mode I;16
    rgb, _ = load_image(tmp_path / "g16.png")
    np.testing.assert_allclose(rgb[..., 0], g16 / 65535.0, atol=1e-5)
    assert rgb.max() <= 1.0


def test_jpeg(tmp_path):
    arr = np.full((16, 16, 3), (200, 100, 50), np.uint8)
    Image.fromarray(arr).save(tmp_path / "a.jpg", quality=95)
    rgb, alpha = load_image(tmp_path / "a.jpg")
    assert alpha is None
    np.testing.assert_allclose(rgb.mean((0, 1)), np.array([200, 100, 50]) / 255.0, atol=0.02)


def test_exr_is_linear_and_encoded_to_srgb(tmp_path):
    lin = np.zeros((3, 4, 4), np.float32)
    lin[..., 0], lin[..., 1], lin[..., 2], lin[..., 3] = 0.2, 0.5, 2.0, 0.5
    exr_io.write_rgb_exr(tmp_path / "a.exr", lin)
    rgb, alpha = load_image(tmp_path / "a.exr")
    np.testing.assert_allclose(rgb[0, 0], linear_to_srgb(np.array([0.2, 0.5, 1.0])), atol=1e-6)
    np.testing.assert_allclose(alpha, 0.5)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(np.array([0.01, 0.3, 0.9]))), [0.01, 0.3, 0.9], atol=1e-5)


@pytest.mark.parametrize(
    "name,data",
    [
        ("bad.png", b"\x89PNG\r\n\x1a\nnot really"),
        ("bad.jpg", b"\xff\xd8garbage"),
        ("bad.exr", b"v/1\x01junk"),
        ("empty.png", b""),
    ],
)
def test_corrupt_file_raises_value_error_naming_it(tmp_path, name, data):
    (tmp_path / name).write_bytes(data)
    with pytest.raises(ValueError, match=name):
        load_image(tmp_path / name)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.png"):
        load_image(tmp_path / "nope.png")


def test_png_16bit_rgb_and_rgba_keep_full_precision(tmp_path, rng):
    import png

    rgba = rng.integers(0, 65536, (6, 7, 4)).astype(np.uint16)
    png.from_array(rgba[..., :3].reshape(6, 21), "RGB;16").save(tmp_path / "rgb16.png")
    png.from_array(rgba.reshape(6, 28), "RGBA;16").save(tmp_path / "rgba16.png")
    rgb, alpha = load_image(tmp_path / "rgb16.png")
    assert alpha is None
    np.testing.assert_allclose(rgb, rgba[..., :3] / 65535.0, atol=1e-6)  # 8-bit would be off by up to 1/510
    rgb, alpha = load_image(tmp_path / "rgba16.png")
    np.testing.assert_allclose(rgb, rgba[..., :3] / 65535.0, atol=1e-6)
    np.testing.assert_allclose(alpha, rgba[..., 3] / 65535.0, atol=1e-6)
    (tmp_path / "cut16.png").write_bytes((tmp_path / "rgb16.png").read_bytes()[:60])  # truncated
    with pytest.raises(ValueError, match="cut16.png"):
        load_image(tmp_path / "cut16.png")


def test_image_size_reads_headers_and_matches_the_decoded_image(tmp_path, rng):
    Image.fromarray((rng.random((5, 7, 3)) * 255).astype(np.uint8)).save(tmp_path / "a.png")
    Image.fromarray((rng.random((6, 3, 3)) * 255).astype(np.uint8)).save(tmp_path / "b.jpg")
    exr_io.write_rgb_exr(tmp_path / "c.exr", np.full((2, 9, 3), 0.5, np.float32))
    for name in ("a.png", "b.jpg", "c.exr"):
        rgb, _ = load_image(tmp_path / name)
        assert image_size(tmp_path / name) == (rgb.shape[1], rgb.shape[0])
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(ValueError, match="bad.png"):
        image_size(tmp_path / "bad.png")
    with pytest.raises(FileNotFoundError, match="nope.png"):
        image_size(tmp_path / "nope.png")
