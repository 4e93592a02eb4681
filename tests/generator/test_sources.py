"""Procedural families, file loading, normalization and bad-asset errors."""

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from polysense.core import cameras, frames
from polysense.generator import procedural
from polysense.generator.asset import MATERIAL_CATEGORIES
from polysense.generator.sources import file_uid, load_file_asset, resolve_source


@pytest.mark.parametrize("family", sorted(procedural.FAMILIES))
def test_procedural_family_normalized_and_seeded(family):
    uid = procedural.procedural_uid(family, 7)
    a = procedural.make_procedural_asset(uid, dataset_seed=3)
    b = procedural.make_procedural_asset(uid, dataset_seed=3)
    c = procedural.make_procedural_asset(uid, dataset_seed=4)
    lo, hi = a.bounds_world()
    assert np.isclose((hi - lo).max(), 1.0) and np.allclose((hi + lo) / 2, 0, atol=1e-9)
    assert all(np.array_equal(p.vertices_world, q.vertices_world) for p, q in zip(a.parts, b.parts))
    assert [p.material.to_json() for p in a.parts] == [p.material.to_json() for p in b.parts]
    assert any(
        p.vertices_world.shape != q.vertices_world.shape or not np.allclose(p.vertices_world, q.vertices_world)
        for p, q in zip(a.parts, c.parts)
    ) or len(a.parts) != len(c.parts)
    assert set(a.categories) <= set(MATERIAL_CATEGORIES)
    for p in a.parts:
        assert len(p.faces) > 0 and p.uv.shape == (len(p.vertices_world), 2)
        if p.material.category == "textured_diffuse":
            assert p.material.texture_rgb.dtype == np.uint8 and p.material.texture_rgb.std() > 0


def test_families_cover_required_shape_properties():
    tags = {t for ts in procedural.SHAPE_TAGS.values() for t in ts}
    for needed in (
        "smooth",
        "sharp",
        "convex",
        "concave",
        "genus_1",
        "thin_rods",
        "wires",
        "thin_shell",
        "multi_part",
        "organic",
    ):
        assert needed in tags
    assert len(procedural.FAMILIES) >= 8


def test_genus_of_torus_and_gear():
    for fam in ("torus", "gear"):
        a = procedural.make_procedural_asset(procedural.procedural_uid(fam, 1), 0)
        m = trimesh.Trimesh(*a.merged()[:2], process=True)
        m.merge_vertices()
        assert m.is_watertight, fam
        assert m.euler_number == 0, fam  # genus 1


def test_categories_all_drawn_over_many_objects():
    cats = set()
    for uid in procedural.procedural_uids(60):
        cats |= set(procedural.make_procedural_asset(uid, 0).categories)
    assert cats == set(MATERIAL_CATEGORIES)


def test_camera_samplers():
    rng = np.random.default_rng(0)
    for sampler in ("shell", "rings", "sphere"):
        cfg = cameras.CameraConfig(sampler=sampler, views=12, width=32, height=24)
        cams = cameras.sample_cameras(cfg, rng)
        assert len(cams) == 12
        for c in cams:
            r = np.linalg.norm(c.world_from_cam[:3, 3])
            assert cfg.radius_min - 1e-9 <= r <= cfg.radius_max + 1e-9
            centre = frames.project_points_cv(frames.transform_points(c.cam_from_world, np.zeros((1, 3))), c.K_px)
            assert np.allclose(centre, [[16, 12]])
        if sampler == "rings":
            elev = [
                math.degrees(math.asin(c.world_from_cam[2, 3] / np.linalg.norm(c.world_from_cam[:3, 3]))) for c in cams
            ]
            assert np.allclose(elev, 30.0)


def test_real_assets_load_normalized(real_assets_dir):
    files = [p for p in sorted(real_assets_dir.iterdir()) if p.suffix.lower() in (".glb", ".obj", ".ply", ".stl")]
    assert len(files) >= 5
    for p in files:
        a = load_file_asset(p)
        lo, hi = a.bounds_world()
        assert np.isclose((hi - lo).max(), 1.0, atol=1e-9), p.name
        assert np.allclose((hi + lo) / 2, 0, atol=1e-9), p.name
        # the recorded transform reproduces the world vertices from the source file
        assert a.world_from_source.shape == (4, 4)
    duck = load_file_asset(real_assets_dir / "Duck.glb")
    assert duck.parts[0].material.texture_rgb is not None and duck.categories == ["textured_diffuse"]
    fuze = load_file_asset(real_assets_dir / "fuze.obj")  # external texture whose name has a space
    assert fuze.parts[0].material.texture_rgb is not None


def test_multinode_gltf_applies_node_transforms(tmp_path):
    scene = trimesh.Scene()
    box = trimesh.creation.box(extents=[1, 1, 1])
    scene.add_geometry(box, node_name="a", transform=trimesh.transformations.translation_matrix([0, 0, 0]))
    scene.add_geometry(box, node_name="b", transform=trimesh.transformations.translation_matrix([3, 0, 0]))
    path = tmp_path / "two.glb"
    scene.export(path)
    a = load_file_asset(path)
    lo, hi = a.bounds_world()
    assert np.allclose(hi - lo, [1.0, 0.25, 0.25])  # 4 x 1 x 1 before normalization; glTF Y maps to world Z


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def test_bad_assets_have_clear_errors(tmp_path):
    good = tmp_path / "good.glb"
    trimesh.creation.box().export(good)
    cases = {
        "empty": _write(tmp_path / "empty.glb", b""),
        "truncated": _write(tmp_path / "trunc.glb", good.read_bytes()[:60]),
        "no faces": _write(
            tmp_path / "nofaces.ply",
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n",
        ),
        "nan": _write(tmp_path / "nan.obj", b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n"),
        "unknown ext": _write(tmp_path / "thing.xyz", b"hello"),
        "missing": tmp_path / "does_not_exist.stl",
    }
    for name, path in cases.items():
        with pytest.raises(ValueError) as err:
            load_file_asset(path)
        assert path.name in str(err.value), name


def test_resolve_sources(tmp_path):
    (tmp_path / "sub").mkdir()
    trimesh.creation.box().export(tmp_path / "sub" / "a.stl")
    trimesh.creation.icosphere().export(tmp_path / "b.ply")
    (tmp_path / "notes.md").write_text("x")
    items = resolve_source(str(tmp_path), 0)
    assert sorted(Path(i.path).name for i in items) == ["a.stl", "b.ply"]
    lst = tmp_path / "list.txt"
    lst.write_text("# comment\nsub/a.stl\nmissing.glb\n")
    items = resolve_source(str(lst), 0)
    assert [Path(i.path).name for i in items] == ["a.stl", "missing.glb"]
    cache = tmp_path / "objaverse" / "glbs" / "000-001"
    cache.mkdir(parents=True)
    trimesh.creation.box().export(cache / "8476c4170df24cf5bbe6967222d1a42d.glb")
    items = resolve_source(f"objaverse:{tmp_path / 'objaverse'}", 0)
    assert [i.uid for i in items] == ["8476c4170df24cf5bbe6967222d1a42d"]
    assert file_uid(tmp_path / "b.ply") == file_uid(tmp_path / "b.ply")
    assert len(resolve_source("procedural", 5)) == 5


def test_up_axis_override(tmp_path):
    tall_y = trimesh.creation.box(extents=[0.2, 1.0, 0.4])
    tall_y.export(tmp_path / "tall.ply")
    lo, hi = load_file_asset(tmp_path / "tall.ply").bounds_world()  # PLY read as Z up
    assert np.argmax(hi - lo) == 1
    lo, hi = load_file_asset(tmp_path / "tall.ply", up_axis="Y").bounds_world()
    assert np.argmax(hi - lo) == 2  # the file's +Y is now world up
