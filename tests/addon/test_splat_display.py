"""The splat display mode (addon/gaussian_display.py) against the reference rasterizer
(model/reconstruction/gaussian_render.py): the same Gaussians from the same camera, PSNR / SSIM
(bench/splat_fidelity.py). Thresholds sit 2-3 dB (0.01-0.02 SSIM) under the values measured when they were
set; Cycles renders these deterministically (emission and transparency only, one sample per pixel centre).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import require

from polysense.addon import gaussian_display as gd


def test_display_mode_flags():
    assert [gd.points_only_for(m, 10) for m in gd.DISPLAY_MODES] == [False, False, True, False]
    assert [gd.splats_for(m) for m in gd.DISPLAY_MODES] == [False, False, False, True]
    assert gd.points_only_for("AUTO", gd.AUTO_POINTS_THRESHOLD + 1)
    with pytest.raises(ValueError, match="unknown display mode"):
        gd.splats_for("DISCS")


def _needs():
    require("bpy")
    require("torch")
    require("skimage")
    from polysense.bench import splat_fidelity

    return splat_fidelity


@pytest.mark.blender
def test_splats_match_reference_on_random_gaussians(tmp_path):
    """40 anisotropic Gaussians, 64 px. Measured: viewer blend 41.1 dB / SSIM 0.994; linear blend (the
    default) 31.6 dB / 0.974, 41.9 dB against the reference blending in linear light too."""
    sf = _needs()
    from polysense.core import frames

    ply = sf.random_gaussians(tmp_path / "g.ply", 40, np.random.default_rng(0), spread=0.25, log_scale=-2.6)
    K = frames.K_from_fov(np.radians(50), 64, 64)
    world_from_cam = frames.look_at_world_from_cam_cv(np.array([0.3, -0.4, -2.2]), np.zeros(3))
    r = sf.compare(ply, K, world_from_cam, 64, 64, background=0.5)
    assert r["viewer_blend"]["psnr_db"] >= 38.0 and r["viewer_blend"]["ssim"] >= 0.98, r["viewer_blend"]
    assert r["standard"]["psnr_linear_blend_db"] >= 38.0, r["standard"]
    assert r["standard"]["psnr_db"] >= 29.0 and r["standard"]["ssim"] >= 0.96, r["standard"]
    background = r["reference"] == 0.5  # far from the Gaussians: both show the background exactly
    assert np.abs(r["viewer_blend"]["image"][background.all(-1)] - 0.5).max() < 2e-3


@pytest.mark.blender
@pytest.mark.slow
def test_splats_match_reference_on_a_reconstruction(tmp_path):
    """The shipped checkpoint's reconstruction of two 48 px views, seen from its reference camera at 3x the
    resolution (its Gaussians then cover pixels: at 1x many are sub-pixel, where the reference's 0.3 px^2
    dilation, 3DGS's, enlarges them and Cycles does not). Measured: viewer blend 37.8 dB / SSIM 0.996;
    linear blend 23.1 dB / 0.971, 39.1 dB against the linear-blend reference."""
    sf = _needs()
    from PIL import Image, ImageDraw

    from polysense.core import frames
    from polysense.model import checkpoint as ckpt

    images = []
    for i, (rgb, shift) in enumerate((((200, 80, 40), 0), ((60, 160, 200), 6))):
        img = Image.new("RGB", (48, 48), (255, 255, 255))
        draw = ImageDraw.Draw(img)
        draw.ellipse((10 + shift, 8, 38 + shift, 40), fill=rgb)
        draw.rectangle((18, 20, 30 + shift, 44), fill=(rgb[2], rgb[0], rgb[1]))
        img.save(tmp_path / f"view_{i}.png")
        images.append(str(tmp_path / f"view_{i}.png"))
    rec = tmp_path / "rec"
    cmd = [sys.executable, "-m", "polysense.cli.main", "reconstruct", *images, "-o", str(rec),
           "--checkpoint", str(ckpt.DEFAULT_CHECKPOINT), "--outputs", "gaussians", "cameras"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cameras = json.loads((rec / "cameras.json").read_text())
    view = cameras["views"][cameras["reference_view"]]
    K = frames.scale_K(np.array(view["K"]), 3.0, 3.0)
    r = sf.compare(rec / "gaussians.ply", K, np.array(view["world_from_cam"]), 3 * view["width"],
                   3 * view["height"], background=1.0)  # fmt: skip
    assert r["viewer_blend"]["psnr_db"] >= 35.0 and r["viewer_blend"]["ssim"] >= 0.98, r["viewer_blend"]
    assert r["standard"]["psnr_linear_blend_db"] >= 36.0, r["standard"]
    assert r["standard"]["psnr_db"] >= 21.0 and r["standard"]["ssim"] >= 0.95, r["standard"]
