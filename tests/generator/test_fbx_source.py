"""FBX loading through Blender's importer: geometry round trip, node transforms, materials, bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import require

pytestmark = pytest.mark.blender


def _export_test_fbx(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A box with two materials, rotated/scaled/translated by its node, exported as FBX.

    Returns the expected world vertices [8,3] and the object's world matrix [4,4]."""
    bpy = require("bpy")
    import trimesh
    from mathutils import Euler, Matrix

    bpy.ops.wm.read_factory_settings(use_empty=True)
    box = trimesh.creation.box((1.0, 0.6, 0.4))
    me = bpy.data.meshes.new("box")
    me.from_pydata(box.vertices.tolist(), [], box.faces.tolist())
    red = bpy.data.materials.new("red")
    bsdf = red.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (0.9, 0.1, 0.1, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.25
    blue = bpy.data.materials.new("blue")
    blue.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.1, 0.1, 0.9, 1.0)
    me.materials.append(red)
    me.materials.append(blue)
    idx = np.zeros(len(me.polygons), dtype=np.int32)
    idx[: len(idx) // 2] = 1
    me.polygons.foreach_set("material_index", idx)
    ob = bpy.data.objects.new("box", me)
    bpy.context.scene.collection.objects.link(ob)
    ob.matrix_world = (
        Matrix.Translation((0.3, -0.2, 0.5)) @ Euler((0.3, 0.2, 0.9)).to_matrix().to_4x4() @ Matrix.Scale(1.5, 4)
    )
    bpy.context.view_layer.update()
    world = np.array(ob.matrix_world)
    expected = box.vertices @ world[:3, :3].T + world[:3, 3]
    bpy.ops.export_scene.fbx(filepath=str(path), use_selection=False, apply_unit_scale=True)
    return expected, world


def test_fbx_round_trip_geometry_and_materials(tmp_path):
    require("bpy")
    from polysense.generator.fbx_source import load_fbx_parts

    path = tmp_path / "box.fbx"
    expected, _ = _export_test_fbx(path)
    parts = load_fbx_parts(path)
    assert len(parts) == 2, [p[2] for p in parts]
    verts = np.concatenate([p[0] for p in parts])
    faces = sum(len(p[1]) for p in parts)
    assert faces == 12  # 6 quads -> 12 triangles
    # Every imported vertex is one of the box's world-space corners (node transform applied).
    d = np.linalg.norm(verts[:, None, :] - expected[None, :, :], axis=-1).min(axis=1)
    assert d.max() < 1e-4, d.max()
    infos = {p[2]["name"].split(".")[0]: p[2] for p in parts}
    assert set(infos) == {"red", "blue"}
    np.testing.assert_allclose(infos["red"]["base_color"], [0.9, 0.1, 0.1], atol=1e-3)
    assert abs(infos["red"]["roughness"] - 0.25) < 0.05
    for v, f, _ in parts:
        assert f.dtype == np.int64 and f.min() >= 0 and f.max() < len(v)


def test_fbx_winding_is_outward(tmp_path):
    require("bpy")
    import trimesh

    from polysense.generator.fbx_source import load_fbx_parts

    path = tmp_path / "box.fbx"
    _export_test_fbx(path)
    parts = load_fbx_parts(path)
    offset, vs, fs = 0, [], []
    for v, f, _ in parts:
        vs.append(v)
        fs.append(f + offset)
        offset += len(v)
    mesh = trimesh.Trimesh(np.concatenate(vs), np.concatenate(fs), process=True)
    assert mesh.volume > 0  # consistent outward winding


def test_fbx_bad_files_raise_valueerror_naming_the_file(tmp_path):
    require("bpy")
    from polysense.generator.fbx_source import load_fbx_parts

    garbage = tmp_path / "garbage.fbx"
    garbage.write_bytes(b"this is not an fbx file" * 10)
    with pytest.raises(ValueError, match="garbage.fbx"):
        load_fbx_parts(garbage)
    with pytest.raises(ValueError, match="missing.fbx"):
        load_fbx_parts(tmp_path / "missing.fbx")


def test_fbx_embedded_texture_is_read_with_uvs(tmp_path):
    """An FBX exported with its texture embedded (path_mode COPY, embed_textures): the part carries the texture's
    pixels and per-vertex UVs that look up the colour each face was given (red left half, blue right half)."""
    bpy = require("bpy")
    from polysense.generator.sources import load_file_asset

    bpy.ops.wm.read_factory_settings(use_empty=True)
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:, :4, 0] = 255
    tex[:, 4:, 2] = 255
    png = tmp_path / "halves.png"
    from PIL import Image

    Image.fromarray(tex).save(png)
    me = bpy.data.meshes.new("quad")
    me.from_pydata([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [], [(0, 1, 2, 3)])
    uv = me.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", np.array([0, 0, 1, 0, 1, 1, 0, 1], np.float32))
    mat = bpy.data.materials.new("textured")
    nt = mat.node_tree
    img_node = nt.nodes.new("ShaderNodeTexImage")
    img_node.image = bpy.data.images.load(str(png))
    nt.links.new(img_node.outputs["Color"], nt.nodes["Principled BSDF"].inputs["Base Color"])
    me.materials.append(mat)
    ob = bpy.data.objects.new("quad", me)
    bpy.context.scene.collection.objects.link(ob)
    path = tmp_path / "sub" / "quad.fbx"
    path.parent.mkdir()
    bpy.ops.export_scene.fbx(filepath=str(path), path_mode="COPY", embed_textures=True)
    linked = tmp_path / "linked.fbx"
    bpy.ops.export_scene.fbx(filepath=str(linked), path_mode="ABSOLUTE")
    png.unlink()  # only the copy embedded in the FBX is left
    flat = load_file_asset(linked)  # references the deleted file
    assert flat.parts[0].material.texture_rgb is None
    assert any("halves.png" in w and "has no pixels" in w for w in flat.warnings), flat.warnings
    asset = load_file_asset(path)
    part = asset.parts[0]
    assert part.material.texture_rgb is not None and part.uv is not None, asset.warnings
    np.testing.assert_array_equal(part.material.texture_rgb, tex)
    assert part.uv.shape == (len(part.vertices_world), 2)
    left = part.vertices_world[:, 0] < 0  # world x < 0 has u = 0
    np.testing.assert_allclose(part.uv[left, 0], 0.0, atol=1e-6)
    np.testing.assert_allclose(part.uv[~left, 0], 1.0, atol=1e-6)
