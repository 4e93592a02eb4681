"""Fuzz the camera file readers: core.dataset_format.read_camera_file / read_cameras (a dataset object's
``cameras.json``), model.reconstruction.known_poses.read_world_from_cam (``polysense reconstruct --poses``:
polysense ``cameras.json`` or nerfstudio ``transforms.json``) and the add-on's reconstruction_import
.read_cameras_json (a reconstruction's ``cameras.json``).

Seeds: both documents written by core.dataset_format.cameras_json / transforms_json for three orbit cameras.
Mutations: JSON edits anywhere in the tree (wrong types, NaN / inf / 1e308, huge ints, ragged and wrongly
shaped matrices, deleted keys, duplicated views), text splices (nesting deeper than the recursion limit,
BOMs, invalid UTF-8, truncation). A result must hold finite [4,4] poses, finite [3,3] intrinsics and
positive integer sizes, and the unmutated seeds must read back as the cameras written.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from fuzz_seeds import camera_docs
from fuzz_support import (
    NAME_KINDS,
    ContractViolation,
    assert_finite,
    fresh_folder,
    fuzz_settings,
    json_text,
    odd_name,
    run_reader,
    scratch_dir,
)
from hypothesis import given
from hypothesis import strategies as st

from polysense.addon.reconstruction_import import read_cameras_json
from polysense.core import dataset_format
from polysense.core.cameras import Camera
from polysense.model.reconstruction.known_poses import read_world_from_cam

pytestmark = pytest.mark.slow  # the quick form is a few seconds to a minute: make test runs it, test-quick not
WORK = scratch_dir("cams")


@st.composite
def camera_files(draw):
    """(file name, bytes, whether it is the seed unchanged)."""
    cams, transforms = camera_docs()
    kind = draw(st.sampled_from(("cameras.json", "transforms.json")))
    doc = cams if kind == "cameras.json" else transforms
    data = draw(json_text(doc, max_ops=3))
    return kind, data, data == json.dumps(doc, indent=1).encode()


def _check_camera(where: str, cam) -> None:
    if not isinstance(cam, Camera):
        raise ContractViolation(f"{where}: camera is {type(cam).__name__}")
    K, T = np.asarray(cam.K_px), np.asarray(cam.world_from_cam)
    if K.shape != (3, 3) or T.shape != (4, 4) or K.dtype.kind != "f" or T.dtype.kind != "f":
        raise ContractViolation(f"{where}: K {K.shape} {K.dtype}, world_from_cam {T.shape} {T.dtype}")
    assert_finite(f"{where} K", K)
    assert_finite(f"{where} world_from_cam", T)
    if not (isinstance(cam.width, int) and isinstance(cam.height, int) and cam.width >= 1 and cam.height >= 1):
        raise ContractViolation(f"{where}: size {cam.width!r} x {cam.height!r}")


def check_views(views) -> None:
    for i, v in enumerate(views):
        T = np.asarray(v.world_from_cam)
        if T.shape != (4, 4) or T.dtype.kind != "f":
            raise ContractViolation(f"view {i}: world_from_cam {T.shape} {T.dtype}")
        assert_finite(f"view {i} world_from_cam", T)
        if v.camera is not None:
            _check_camera(f"view {i}", v.camera)
        if not isinstance(v.image, str) or not all(
            isinstance(k, str) and isinstance(x, str) for k, x in v.files.items()
        ):
            raise ContractViolation(f"view {i}: image {v.image!r} files {v.files!r}")


@fuzz_settings(quick=300, long=12000)
@given(case=camera_files(), name_kind=NAME_KINDS)
def test_read_camera_file(case, name_kind):
    kind, data, valid = case
    folder = fresh_folder(WORK / "case", odd_name("object", "", name_kind))
    path = folder / kind
    path.write_bytes(data)
    views = run_reader(lambda: dataset_format.read_camera_file(path), [path], check_views, valid_input=valid)
    if valid:
        cams, _ = camera_docs()
        for v, ref in zip(views, cams["views"]):
            np.testing.assert_allclose(v.world_from_cam, ref["world_from_cam"], atol=1e-12)
    if kind == "cameras.json":
        run_reader(
            lambda: dataset_format.read_cameras(folder),
            [path],
            lambda out: [_check_camera("read_cameras", c) for c in out[0]],
            valid_input=valid,
        )

        def check_addon(out):
            for i, v in enumerate(out):
                assert_finite(f"addon view {i}", np.concatenate([v["K"].ravel(), v["world_from_cam"].ravel()]))

        run_reader(lambda: read_cameras_json(path), [path], check_addon, valid_input=valid)


@fuzz_settings(quick=200, long=10000)
@given(case=camera_files(), name_kind=NAME_KINDS)
def test_read_world_from_cam(case, name_kind):
    kind, data, valid = case
    folder = fresh_folder(WORK / "poses", odd_name("shoot", "", name_kind))
    path = folder / odd_name("poses", ".json", name_kind)
    path.write_bytes(data)
    images = [folder / "rgb" / f"{i:04d}.png" for i in range(3)]

    def check(T):
        T = np.asarray(T)
        if T.shape != (3, 4, 4):
            raise ContractViolation(f"poses of shape {T.shape} for 3 images")
        assert_finite("poses", T)
        R = T[:, :3, :3]
        if not np.allclose(np.einsum("vji,vjk->vik", R, R), np.eye(3), atol=1e-3):
            raise ContractViolation("a pose is not a rotation")

    run_reader(lambda: read_world_from_cam(path, images), [path], check, valid_input=valid)
