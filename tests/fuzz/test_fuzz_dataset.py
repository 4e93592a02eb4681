"""Fuzz the dataset folder reader (model.training.data.ObjectDataset / load_object: what ``polysense train`` and
``polysense eval`` read): manifest.jsonl, each object's cameras.json and meta.json, and the per-view files.

Seed: a one-object, two-view dataset at 8x8 written with core's writers (RGBA PNG, depth and normal EXR,
mask PNG, points/surface.npz, cameras.json, meta.json, manifest.jsonl). Mutations: a per-view file deleted,
truncated, byte-edited, replaced by another view's or another kind's file (an EXR as the PNG), by an image of
another size or layout (grey, 16-bit), surface.npz replaced by garbage, a wrong key, NaN points or a
[N,2] array; JSON edits of cameras.json, meta.json and the manifest. A result must be finite where the
format says so (depth may be +inf on background, never NaN) and training items drawn from it too.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from fuzz_seeds import dataset_folder, exr_bytes, pil_bytes, png_bytes
from fuzz_support import (
    NAME_KINDS,
    ContractViolation,
    assert_finite,
    fresh_folder,
    fuzz_settings,
    json_text,
    mutated_bytes,
    odd_name,
    run_reader,
    scratch_dir,
)
from hypothesis import given
from hypothesis import strategies as st

pytestmark = pytest.mark.slow  # the quick form is a few seconds to a minute: make test runs it, test-quick not
WORK = scratch_dir("data")
VIEW_FILES = ("rgb/0000.png", "rgb/0001.png", "depth/0000.exr", "depth/0001.exr", "normal/0000.exr",
              "mask/0000.png", "points/surface.npz")  # fmt: skip


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


REPLACEMENTS = {
    "grey png": lambda: pil_bytes(np.full((8, 8), 200, np.uint8), "L", "PNG"),
    "16-bit png": lambda: png_bytes(np.full((8, 8, 3), 40000), 16, False, False),
    "small png": lambda: pil_bytes(np.zeros((5, 7, 4), np.uint8), "RGBA", "PNG"),
    "big png": lambda: pil_bytes(np.zeros((9, 16, 4), np.uint8), "RGBA", "PNG"),
    "nan depth": lambda: exr_bytes({"Z": np.full((8, 8), np.nan, np.float32)}),
    "small depth": lambda: exr_bytes({"Z": np.ones((3, 8), np.float32)}),
    "rgb exr": lambda: exr_bytes({c: np.ones((8, 8), np.float32) for c in "RGB"}),
    "nan normal": lambda: exr_bytes({c: np.full((8, 8), np.nan, np.float32) for c in "RGB"}),
    "npz nan": lambda: _npz(points_world=np.full((16, 3), np.nan, np.float32)),
    "npz 2d": lambda: _npz(points_world=np.zeros((16, 2), np.float32)),
    "npz empty": lambda: _npz(points_world=np.zeros((0, 3), np.float32)),
    "npz key": lambda: _npz(xyz=np.zeros((16, 3), np.float32)),
    "npz object": lambda: _npz(points_world=np.array([None, 1], dtype=object)),
    "garbage": lambda: b"\x00garbage" * 10,
    "empty": lambda: b"",
}


@st.composite
def dataset_cases(draw):
    files = dict(dataset_folder())
    seed = dict(files)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(("delete", "bytes", "replace", "swap", "json", "json")))
        if op == "json":
            name = draw(st.sampled_from(("obj-000/cameras.json", "obj-000/meta.json", "manifest.jsonl")))
            import json

            if name == "manifest.jsonl":  # one line per record: a document printed without newlines
                doc = json.loads(seed[name].decode().splitlines()[0])
                files[name] = draw(json_text(doc)).replace(b"\n", b" ") + b"\n"
            else:
                files[name] = draw(json_text(json.loads(seed[name])))
        else:
            name = "obj-000/" + draw(st.sampled_from(VIEW_FILES))
            if op == "delete":
                files.pop(name, None)
            elif op == "bytes" and name in files:
                files[name] = draw(mutated_bytes(files[name], hot=64, max_ops=3))
            elif op == "replace":
                files[name] = REPLACEMENTS[draw(st.sampled_from(sorted(REPLACEMENTS)))]()
            else:
                files[name] = files.get("obj-000/" + draw(st.sampled_from(VIEW_FILES)), b"")
    return files, files == seed


def validate(result) -> None:
    ds, item = result
    for obj in ds.objects:
        v = len(obj.K_px)
        s = obj.rgb_premul.shape[1]
        shapes = {"rgb_premul": (v, s, s, 3), "alpha": (v, s, s), "depth_z": (v, s, s), "normal_world": (v, s, s, 3),
                  "K_px": (v, 3, 3), "world_from_cam": (v, 4, 4)}  # fmt: skip
        for name, shape in shapes.items():
            if getattr(obj, name).shape != shape:
                raise ContractViolation(f"{name} has shape {getattr(obj, name).shape}, expected {shape}")
        for name in ("rgb_premul", "alpha", "normal_world", "K_px", "world_from_cam", "extras", "surface_world"):
            assert_finite(name, getattr(obj, name))
        assert_finite("depth_z", obj.depth_z, allow_inf=True)
        if obj.surface_world.ndim != 2 or obj.surface_world.shape[1] != 3 or not len(obj.surface_world):
            raise ContractViolation(f"surface points of shape {obj.surface_world.shape}")
    for name, arr in (item or {}).items():
        assert_finite(f"item {name}", arr)


@fuzz_settings(quick=200, long=10000)
@given(case=dataset_cases(), name_kind=NAME_KINDS)
def test_object_dataset(case, name_kind):
    from polysense.model.training.data import DataConfig, ObjectDataset

    files, valid = case
    root = fresh_folder(WORK / "case", odd_name("dataset", "", name_kind))
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    cfg = DataConfig(image_size=4, max_views=2, surface_points=16, colour_points=8, val_modulo=0)

    def read():
        ds = ObjectDataset(root, cfg, split="all")
        return ds, (ds[0, 3] if len(ds) else None)

    run_reader(read, [root], validate, valid_input=valid)
