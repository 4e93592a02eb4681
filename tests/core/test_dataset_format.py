"""core/dataset_format.py: the one reader of cameras.json and transforms.json."""

from __future__ import annotations

import json

import numpy as np
import pytest

from polysense.core import dataset_format as fmt
from polysense.core import frames
from polysense.core.cameras import Camera


def _cameras(rng, n: int = 3) -> list[Camera]:
    K = np.array([[70.0, 0, 32], [0, 72.0, 30], [0, 0, 1]])
    eyes = rng.normal(size=(n, 3)) + [0, 0, 2.5]
    return [Camera(K, frames.look_at_world_from_cam_cv(e, [0, 0, 0]), 64, 60) for e in eyes]


def test_both_formats_give_the_same_views(tmp_path, rng):
    cams = _cameras(rng)
    files = {i: {"rgb": f"rgb/{i:04d}.png", "depth": f"depth/{i:04d}.exr"} for i in range(len(cams))}
    fmt.write_json_atomic(tmp_path / "cameras.json", fmt.cameras_json(cams, files))
    fmt.write_json_atomic(tmp_path / "transforms.json", fmt.transforms_json(cams, files))
    ours, nerf = fmt.read_camera_file(tmp_path / "cameras.json"), fmt.read_camera_file(tmp_path / "transforms.json")
    assert [v.image for v in ours] == [v.image for v in nerf] == [f["rgb"] for f in files.values()]
    for a, b, cam in zip(ours, nerf, cams):
        np.testing.assert_allclose(a.world_from_cam, cam.world_from_cam, atol=1e-12)
        np.testing.assert_allclose(b.world_from_cam, cam.world_from_cam, atol=1e-12)
        np.testing.assert_allclose(b.camera.K_px, cam.K_px)
        assert (b.camera.width, b.camera.height) == (cam.width, cam.height)
    assert ours[0].files == files[0] and nerf[0].files == {"rgb": files[0]["rgb"]}
    read, per_view = fmt.read_cameras(tmp_path)
    assert per_view == [files[i] for i in range(len(cams))]
    np.testing.assert_allclose(read[1].K_px, cams[1].K_px)


def test_pose_only_views_and_errors_name_the_file(tmp_path):
    pose_only = tmp_path / "poses.json"
    pose_only.write_text(json.dumps({"views": [{"world_from_cam": np.eye(4).tolist()}]}))
    (view,) = fmt.read_camera_file(pose_only)
    assert view.camera is None and view.image == ""
    obj = tmp_path / "obj"
    obj.mkdir()
    (obj / "cameras.json").write_text(pose_only.read_text())
    with pytest.raises(ValueError, match=r"obj/cameras.json: malformed cameras.json \(a view lacks K"):
        fmt.read_cameras(obj)
    bad = tmp_path / "bad.json"
    for doc, message in [
        ({"views": [{"K": 1}]}, "bad.json: view 0 has no world_from_cam"),
        ({"frames": [{"file_path": "a.png"}]}, "bad.json: frame 0 has no transform_matrix"),
        ({"cameras": []}, "bad.json: neither a polysense cameras.json"),
        (
            {"views": [{"world_from_cam": np.eye(4).tolist(), "K": np.eye(3).tolist(), "width": "x", "height": 1}]},
            "bad.json: view 0 has a bad K, width or height",
        ),
    ]:
        bad.write_text(json.dumps(doc))
        with pytest.raises(ValueError, match=message):
            fmt.read_camera_file(bad)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not a JSON poses file"):
        fmt.read_camera_file(bad)
    with pytest.raises(FileNotFoundError, match="missing.json: poses file not found"):
        fmt.read_camera_file(tmp_path / "missing.json")
