"""The README's dataset figure: a column per sensor the dataset has, none for the ones it lacks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import require

from polysense.core import dataset_format as fmt
from polysense.core import exr_io
from polysense.core.cameras import CameraConfig, sample_cameras


def write_object(root: Path, uid: str, lidar: bool, polarization: bool) -> None:
    """One object folder with a 16-px view of RGB, depth, normal and mask (plus LiDAR / DoLP and AoLP)."""
    from PIL import Image

    obj = root / uid
    (obj / "views").mkdir(parents=True)
    cams = sample_cameras(CameraConfig(views=1, width=16, height=16), np.random.default_rng(0))
    fg = np.zeros((16, 16), bool)
    fg[4:12, 4:12] = True
    rgba = np.zeros((16, 16, 4), np.uint8)
    rgba[fg] = (200, 120, 60, 255)
    Image.fromarray(rgba, mode="RGBA").save(obj / "views/rgb.png")
    Image.fromarray(np.where(fg, 255, 0).astype(np.uint8), mode="L").save(obj / "views/mask.png")
    exr_io.write_depth_exr(obj / "views/depth.exr", np.where(fg, 2.0, np.inf).astype(np.float32))
    normal = np.zeros((16, 16, 3), np.float32)
    normal[fg] = (0.0, 0.0, 1.0)
    exr_io.write_rgb_exr(obj / "views/normal.exr", normal)
    files = {"rgb": "views/rgb.png", "depth": "views/depth.exr", "normal": "views/normal.exr", "mask": "views/mask.png"}
    if polarization:
        for name, value in (("dolp", 0.3), ("aolp", 1.0)):
            exr_io.write_exr(obj / f"views/{name}.exr", {"Y": np.full((16, 16), value, np.float32)})
            files[name] = f"views/{name}.exr"
    object_files = {}
    if lidar:
        (obj / "lidar").mkdir()
        np.savez(obj / "lidar/scan_00.npz", xyz_world=np.random.default_rng(1).normal(size=(50, 3)))
        object_files["lidar_scan_00_npz"] = "lidar/scan_00.npz"
    fmt.write_json_atomic(obj / "cameras.json", fmt.cameras_json(cams, {0: files}))
    meta = {"family": "test", "categories": ["textureless"], "files": object_files}
    (obj / "meta.json").write_text(json.dumps(meta))
    fmt.append_jsonl(root / "manifest.jsonl", {"uid": uid, "dir": uid})


@pytest.mark.parametrize(
    "lidar, polarization, expected",
    [
        (False, False, ["RGB", "depth z", "normal (world)", "mask"]),
        (True, False, ["RGB", "depth z", "normal (world)", "mask", "LiDAR scan (x-z)"]),
        (False, True, ["RGB", "depth z", "normal (world)", "mask", "DoLP", "AoLP"]),
    ],
)
def test_columns_are_the_sensors_present(tmp_path, lidar, polarization, expected):
    require("matplotlib").use("Agg")
    import matplotlib.pyplot as plt

    from polysense.demo import dataset_figure

    for i in range(2):
        write_object(tmp_path, f"obj{i}", lidar, polarization)
    fig, cols = dataset_figure.draw(fmt.list_objects(tmp_path))
    try:
        assert cols == expected
        assert len(fig.axes) == 2 * len(expected)
        # Every cell shows something: an image, or the LiDAR scatter.
        assert all(ax.images or ax.collections for ax in fig.axes)
        assert [ax.get_title() for ax in fig.axes[: len(expected)]] == expected
    finally:
        plt.close(fig)


def test_main_writes_the_figure(tmp_path, capsys):
    require("matplotlib")
    from polysense.demo import dataset_figure

    write_object(tmp_path / "ds", "obj0", lidar=False, polarization=False)
    out = tmp_path / "fig.png"
    assert dataset_figure.main([str(tmp_path / "ds"), "--out", str(out)]) == 0
    assert out.stat().st_size > 0
    assert "RGB, depth z, normal (world), mask)" in capsys.readouterr().out
