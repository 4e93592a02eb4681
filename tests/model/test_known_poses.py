"""Known poses (`polysense reconstruct --poses`): both file formats, image matching, errors, the scale fit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from polysense.core import dataset_format, frames
from polysense.core.cameras import Camera
from polysense.model.reconstruction import known_poses as kp


def _cameras(n: int = 3, radius: float = 2.0) -> list[Camera]:
    K = np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]])
    out = []
    for k in range(n):
        az, el = 2 * np.pi * k / n + 0.3, np.radians(10.0 + 10 * k)
        eye = radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        out.append(Camera(K, frames.look_at_world_from_cam_cv(eye, np.zeros(3)), 64, 64))
    return out


def _write_both(tmp_path, cams):
    files = {i: {"rgb": f"rgb/{i:04d}.png"} for i in range(len(cams))}
    dataset_format.write_json_atomic(tmp_path / "cameras.json", dataset_format.cameras_json(cams, files))
    dataset_format.write_json_atomic(tmp_path / "transforms.json", dataset_format.transforms_json(cams, files))
    return [tmp_path / "rgb" / f"{i:04d}.png" for i in range(len(cams))]


def test_both_formats_give_the_opencv_poses_and_match_by_path_or_name(tmp_path):
    cams = _cameras()
    imgs = _write_both(tmp_path, cams)
    want = np.stack([c.world_from_cam for c in cams])
    for name in ("cameras.json", "transforms.json"):
        got = kp.read_world_from_cam(tmp_path / name, [imgs[2], imgs[0], imgs[1]])  # any order
        np.testing.assert_allclose(got, want[[2, 0, 1]], atol=1e-9)
    copied = tmp_path / "elsewhere" / "0001.png"  # not the listed path: matched by its (unique) file name
    np.testing.assert_allclose(kp.read_world_from_cam(tmp_path / "cameras.json", [copied]), want[[1]], atol=1e-9)
    rel = kp.relative_poses(want)
    np.testing.assert_allclose(rel[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(want[0] @ rel[2], want[2], atol=1e-12)


def test_intrinsics_come_from_either_format_scaled_to_the_image(tmp_path):
    cams = _cameras()
    imgs = _write_both(tmp_path, cams)
    for name in ("cameras.json", "transforms.json"):
        got = kp.read_intrinsics(tmp_path / name, [imgs[1], imgs[0]], [(64, 64), (128, 128)])
        np.testing.assert_allclose(got[0], cams[1].K_px, atol=1e-9)
        np.testing.assert_allclose(got[1], frames.scale_K(cams[0].K_px, 2.0, 2.0), atol=1e-9)  # a 2x larger image
        with pytest.raises(ValueError, match=rf"{name}: the camera of .*0000.png is 64x64 px, the image 128x64"):
            kp.read_intrinsics(tmp_path / name, [imgs[0]], [(128, 64)])
    data = json.loads((tmp_path / "transforms.json").read_text())
    for f in data["frames"]:
        for key in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
            f.pop(key, None)
            data.pop(key, None)
    (tmp_path / "poses_only.json").write_text(json.dumps(data))
    assert kp.read_intrinsics(tmp_path / "poses_only.json", imgs, [(64, 64)] * 3) is None


def test_bad_poses_files_are_named(tmp_path):
    imgs = _write_both(tmp_path, _cameras())
    with pytest.raises(ValueError, match=r"cameras.json: no view for image .*0009.png"):
        kp.read_world_from_cam(tmp_path / "cameras.json", [tmp_path / "rgb" / "0009.png"])
    with pytest.raises(FileNotFoundError, match="missing.json: poses file not found"):
        kp.read_world_from_cam(tmp_path / "missing.json", imgs)
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(ValueError, match="broken.json: not a JSON poses file"):
        kp.read_world_from_cam(tmp_path / "broken.json", imgs)
    (tmp_path / "other.json").write_text(json.dumps({"cameras": []}))
    with pytest.raises(ValueError, match="neither a polysense cameras.json"):
        kp.read_world_from_cam(tmp_path / "other.json", imgs)
    data = json.loads((tmp_path / "cameras.json").read_text())
    data["views"][1]["world_from_cam"][0][0] *= 2.0  # scaled: not a rigid transform
    (tmp_path / "scaled.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="scaled.json: the pose of rgb/0001.png has no rotation part"):
        kp.read_world_from_cam(tmp_path / "scaled.json", imgs)
    data = json.loads((tmp_path / "cameras.json").read_text())
    data["views"][2]["files"]["rgb"] = "other/0000.png"  # two views named 0000.png
    (tmp_path / "twice.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="2 views for image"):
        kp.read_world_from_cam(tmp_path / "twice.json", [tmp_path / "copy" / "0000.png"])


def _silhouettes(cams: list[Camera], pts_world: np.ndarray) -> np.ndarray:
    masks = np.zeros((len(cams), 64, 64), bool)
    for k, c in enumerate(cams):
        uv = frames.project_points_cv(frames.transform_points(c.cam_from_world, pts_world), c.K_px)
        u, v = np.floor(uv).astype(int).T
        ok = (u >= 0) & (u < 64) & (v >= 0) & (v < 64)
        masks[k, v[ok], u[ok]] = True
    return masks


def test_scale_fit_recovers_a_change_of_units():
    """An ellipsoid seen by three orbit cameras; the poses given in units 4x too large (and 3x too small) are
    scaled back to within 5 %, from the silhouettes of the exact points alone."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    pts = d / np.linalg.norm(d, axis=1, keepdims=True) * [0.5, 0.3, 0.2]
    cams = _cameras()
    masks = _silhouettes(cams, pts)
    own = []
    for c in cams:  # each view's visible-ish half in its own frame
        p = frames.transform_points(c.cam_from_world, pts)
        own.append(p[p[:, 2] < np.median(p[:, 2])])
    rel = kp.relative_poses(np.stack([c.world_from_cam for c in cams]))
    reference = frames.transform_points(cams[0].cam_from_world, pts)
    K = np.stack([c.K_px for c in cams])
    s, cost = kp.fit_translation_scale(rel, own, reference, K, masks)
    assert s == pytest.approx(1.0, rel=0.05) and cost < 0.05
    for units in (4.0, 1 / 3):
        s, _ = kp.fit_translation_scale(kp.scale_translations(rel, units), own, reference, K, masks)
        assert s * units == pytest.approx(1.0, rel=0.05)
    assert kp.silhouette_disagreement(kp.scale_translations(rel, 2.0), own, reference, K, masks) > 0.3
    assert kp.fit_translation_scale(rel[:1], own[:1], reference, K[:1], masks[:1]) == (1.0, 0.0)  # one view
