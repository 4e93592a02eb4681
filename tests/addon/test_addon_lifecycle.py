"""Issue 22, item 4: install -> enable -> import -> reconstruct -> disable -> remove, 50 times in one Blender
process, leaves nothing behind (tests/addon/lifecycle_driver.py counts what it could leave, before and after).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import require

pytestmark = [pytest.mark.blender, pytest.mark.slow]
DRIVER = Path(__file__).with_name("lifecycle_driver.py")
REPO = Path(__file__).resolve().parents[2]
CYCLES = int(os.environ.get("POLYSENSE_ADDON_CYCLES", "50"))


def _inputs(tmp_path: Path) -> tuple[Path, Path, list[Path]]:
    """A tiny-preset checkpoint, a 3DGS PLY and two 48 px images of a disc on white."""
    import torch
    from PIL import Image

    from polysense.core import gaussian_ply as gp
    from polysense.model import checkpoint as ckpt
    from polysense.model.network import ReconNet
    from polysense.model.training.train import preset

    torch.manual_seed(0)
    weights = ckpt.save_model(tmp_path / "tiny.safetensors", ReconNet(preset("tiny").model))
    rng = np.random.default_rng(0)
    n = 200
    q = rng.normal(size=(n, 4))
    ply = gp.write_gaussian_ply(tmp_path / "splats.ply", rng.normal(size=(n, 3)), np.full((n, 3), 0.02),
                                q / np.linalg.norm(q, axis=1, keepdims=True), np.full(n, 0.7), rng.uniform(size=(n, 3)))  # fmt: skip
    yy, xx = np.mgrid[:48, :48]
    images = []
    for i, (cx, colour) in enumerate(((22, (200, 60, 30)), (26, (190, 70, 40)))):
        img = np.full((48, 48, 3), 255, np.uint8)
        img[(xx - cx) ** 2 + (yy - 24) ** 2 < 150] = colour
        images.append(tmp_path / f"view_{i}.png")
        Image.fromarray(img).save(images[-1])
    return weights, ply, images


def test_fifty_install_to_remove_cycles_leave_nothing_behind(tmp_path):
    require("bpy")
    require("torch")
    sys.path.insert(0, str(REPO / "addon"))
    try:
        import build_extension
    finally:
        sys.path.pop(0)
    zip_path = build_extension.build(tmp_path / "dist", copy_wheel_to_source=False)
    weights, ply, images = _inputs(tmp_path)
    user = tmp_path / "blender_user"
    user.mkdir()
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(user)}
    cmd = [sys.executable, str(DRIVER), str(zip_path), str(CYCLES), str(weights), str(ply), *map(str, images)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120 + 60 * CYCLES)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0 and "LIFECYCLE_DONE" in proc.stdout, out[-6000:]
    info = json.loads(out.split("LIFECYCLE_JSON ", 1)[1].splitlines()[0])
    print(f"\n{CYCLES} cycles, {np.median(info['per_cycle_s']):.1f} s each (median); counted before = after:")
    for key, value in info["after"].items():
        print(f"  {key}: {value}")
    assert info["before"] == info["after"]
