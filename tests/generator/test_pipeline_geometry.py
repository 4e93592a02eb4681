"""Issue-level checks of whole object folders written through Cycles: depth lands on the saved mesh,
normals agree with it, mask == finite depth; for procedural objects and real files nobody tuned for."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import require

from polysense.core import dataset_format as fmt
from polysense.core import exr_io, frames
from polysense.generator.config import GenerateConfig, RunConfig
from polysense.generator.object_pipeline import generate_object
from polysense.generator.sources import SourceItem, file_uid

pytestmark = pytest.mark.blender

CFG = dict(
    views=3,
    resolution=40,
    samples=4,
    sensors=("rgb", "depth", "normal", "mask"),
    write_glb=True,
    run=RunConfig(workers=0),
)


def _check_object(obj: Path) -> dict:
    """Back-project every view's depth and compare with mesh.ply; returns the measured numbers."""
    meta = json.loads((obj / "meta.json").read_text())
    mesh = trimesh.load(obj / meta["ground_truth_mesh"], process=False)
    size = float(np.ptp(mesh.vertices, axis=0).max())
    cams, files = fmt.read_cameras(obj)
    dists, angles, fg_total = [], [], 0
    for cam, f in zip(cams, files):
        depth = exr_io.read_depth_exr(obj / f["depth"])
        normal = exr_io.read_rgb_exr(obj / f["normal"])[..., :3]
        from PIL import Image

        mask = np.asarray(Image.open(obj / f["mask"])) > 127
        assert np.array_equal(mask, np.isfinite(depth)), "mask must equal 'depth is finite'"
        assert np.all(normal[~mask] == 0)
        pts = frames.depth_z_to_points_world(depth, cam.K_px, cam.world_from_cam)[mask]
        fg_total += len(pts)
        closest, d, tri = trimesh.proximity.closest_point(mesh, pts)
        dists.append(d / size)
        face_n = mesh.face_normals[tri]
        n = normal[mask]
        cos = np.abs(np.sum(face_n * n, axis=1))  # the pass may face either side of an open surface
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    d = np.concatenate(dists)
    a = np.concatenate(angles)
    return {"fg": fg_total, "frac_within": float(np.mean(d < 0.005)), "median_angle": float(np.median(a))}


def _assert_geometry(obj: Path) -> None:
    m = _check_object(obj)
    assert m["fg"] > 50, f"{obj.name}: object barely visible"
    assert m["frac_within"] >= 0.99, (obj.name, m)
    assert m["median_angle"] < 2.0, (obj.name, m)


@pytest.mark.parametrize("uid", ["proc-blob-00000", "proc-table-00005", "proc-cup-00004", "proc-wireframe-00006"])
def test_procedural_objects(tmp_path, uid):
    require("bpy")
    cfg = GenerateConfig(out=str(tmp_path), **CFG)
    generate_object(SourceItem(uid, "procedural"), cfg, tmp_path)
    _assert_geometry(tmp_path / uid)


def test_real_files(tmp_path, real_assets_dir):
    require("bpy")
    cfg = GenerateConfig(out=str(tmp_path), **CFG)
    names = ["Duck.glb", "BoxTextured.glb", "monkey.glb", "fuze.obj", "rabbit.obj", "bunny.ply", "teapot.stl"]
    for name in names:
        path = real_assets_dir / name
        item = SourceItem(file_uid(path), "file", str(path))
        generate_object(item, cfg, tmp_path)
        _assert_geometry(tmp_path / item.uid)


def test_multi_node_gltf(tmp_path):
    require("bpy")
    scene = trimesh.Scene()
    rot = trimesh.transformations.rotation_matrix(0.7, [0, 1, 0])
    rot[:3, 3] = [1.5, 0.3, 0.0]
    scene.add_geometry(trimesh.creation.box(extents=[1, 0.5, 0.5]), node_name="base")
    scene.add_geometry(trimesh.creation.icosphere(radius=0.4), node_name="ball", transform=rot)
    path = tmp_path / "multi.glb"
    scene.export(path)
    cfg = GenerateConfig(out=str(tmp_path), **CFG)
    item = SourceItem(file_uid(path), "file", str(path))
    generate_object(item, cfg, tmp_path)
    _assert_geometry(tmp_path / item.uid)


def test_same_seed_same_outputs(tmp_path):
    require("bpy")
    cfg = GenerateConfig(out=str(tmp_path), **CFG)
    uid = "proc-torus-00003"
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    generate_object(SourceItem(uid, "procedural"), cfg, a)
    generate_object(SourceItem(uid, "procedural"), cfg, b)
    _, files = fmt.read_cameras(a / uid)
    from PIL import Image

    for f in files:
        for key in ("depth", "normal"):
            assert np.array_equal(
                exr_io.read_exr(a / uid / f[key])["R" if key == "normal" else "Z"],
                exr_io.read_exr(b / uid / f[key])["R" if key == "normal" else "Z"],
            )
        assert (a / uid / f["mask"]).read_bytes() == (b / uid / f["mask"]).read_bytes()
        ra = np.asarray(Image.open(a / uid / f["rgb"]), dtype=float)
        rb = np.asarray(Image.open(b / uid / f["rgb"]), dtype=float)
        assert np.abs(ra - rb).mean() < 1.0  # identical seed: identical or within Cycles' noise
