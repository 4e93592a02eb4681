"""Materials of real mesh files: glTF metallic-roughness in full (alpha MASK/BLEND, normal maps with mirrored
UVs, emission, metallic-roughness textures, single-sided, transmission), OBJ/MTL maps and dissolve, the
warnings bad material input gives, and Cycles renders of each case.

The glTF cases are small equivalents of the Khronos sample assets (AlphaBlendModeTest's MASK cut-off and
BLEND coverage, NormalTangentMirrorTest's mirrored tangent frame), written by ``gltf_writer`` in the test;
the real assets of ``$POLYSENSE_REAL_ASSETS`` are rendered too when present.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import require
from gltf_writer import png_bytes, quad, write_gltf

from polysense.core import exr_io, frames
from polysense.core.cameras import Camera
from polysense.generator.asset import Material, ObjectAsset, material_from_json
from polysense.generator.lights import Light, LightRig
from polysense.generator.sensor_api import SensorContext
from polysense.generator.sources import load_file_asset

SIZE_PX = 32
#: After normalization a glTF quad (facing glTF +Z) faces world -Y: this camera sees its front.
FRONT = (0.0, -2.0, 0.0)
BACK = (0.0, 2.0, 0.0)
LIT = LightRig((Light("point", (0.0, -3.0, 1.0), (1.0, 1.0, 1.0), 300.0),), (0.3, 0.3, 0.3))
DARK = LightRig((), (0.0, 0.0, 0.0))


def _camera(position_world) -> Camera:
    K = frames.K_from_fov(math.radians(40.0), SIZE_PX, SIZE_PX)
    return Camera(K, frames.look_at_world_from_cam_cv(position_world, (0.0, 0.0, 0.0)), SIZE_PX, SIZE_PX)


def _render(asset: ObjectAsset, out: Path, positions=(FRONT,), rig: LightRig = LIT, sensors=("rgb", "mask", "normal")):
    """Per view (RGBA uint8 [H,W,4], mask bool [H,W], world normals [H,W,3]) at 32 px, 4 spp, one thread."""
    require("bpy")
    from PIL import Image

    from polysense.generator import cycles_render

    out.mkdir(parents=True, exist_ok=True)
    cams = tuple(_camera(p) for p in positions)
    cfg = cycles_render.CyclesConfig(samples=4, threads=1)
    res = cycles_render.render(SensorContext(asset, cams, rig, out, 0), cfg, frozenset(sensors))
    views = []
    for i in range(len(cams)):
        f = res.view_files[i]
        rgba = np.array(Image.open(out / f["rgb"])) if "rgb" in f else None
        mask = np.array(Image.open(out / f["mask"])) == 255 if "mask" in f else None
        normal = exr_io.read_rgb_exr(out / f["normal"]) if "normal" in f else None
        views.append((rgba, mask, normal))
    return views


def _half_alpha_texture() -> np.ndarray:
    """8x8 RGBA: grey, alpha 0 on the left half (u < 0.5), 255 on the right half."""
    tex = np.full((8, 8, 4), 200, np.uint8)
    tex[:, :4, 3] = 0
    tex[:, 4:, 3] = 255
    return tex


# --- reading ------------------------------------------------------------------------------------------------


def test_gltf_metallic_roughness_fields_are_read(tmp_path):
    mr = np.zeros((4, 4, 3), np.uint8)
    mr[..., 1], mr[..., 2] = 64, 255
    material = {
        "name": "full",
        "alphaMode": "MASK",
        "alphaCutoff": 0.3,
        "doubleSided": True,
        "pbrMetallicRoughness": {
            "baseColorTexture": {"index": 0},
            "baseColorFactor": [1.0, 0.5, 0.25, 0.8],
            "metallicRoughnessTexture": {"index": 1},
            "metallicFactor": 0.9,
            "roughnessFactor": 0.7,
        },
        "normalTexture": {"index": 2, "scale": 0.6},
        "occlusionTexture": {"index": 1},
        "emissiveTexture": {"index": 3},
        "emissiveFactor": [1.0, 0.5, 0.0],
        "extensions": {
            "KHR_materials_emissive_strength": {"emissiveStrength": 2.0},
            "KHR_materials_transmission": {"transmissionFactor": 0.25},
            "KHR_materials_ior": {"ior": 1.33},
        },
    }
    images = [
        _half_alpha_texture(),
        mr,
        np.full((4, 4, 3), (128, 128, 255), np.uint8),
        np.full((4, 4, 3), 255, np.uint8),
    ]
    path = write_gltf(tmp_path / "full.glb", quad(), material, images)
    asset = load_file_asset(path)
    assert asset.warnings == ()
    m = asset.parts[0].material
    assert (m.alpha_mode, m.alpha_cutoff, m.double_sided) == ("MASK", pytest.approx(0.3), True)
    assert m.alpha == pytest.approx(0.8)
    np.testing.assert_array_equal(m.texture_alpha, _half_alpha_texture()[..., 3])
    np.testing.assert_allclose(m.base_color_rgb, [1.0, 0.5, 0.25])  # glTF factors are linear, kept exactly
    assert (m.metallic, m.roughness) == (pytest.approx(0.9), pytest.approx(0.7))
    np.testing.assert_array_equal(m.metallic_roughness_texture, mr)
    assert m.normal_texture is not None and m.normal_scale == pytest.approx(0.6)
    np.testing.assert_allclose(m.emission_rgb, [2.0, 1.0, 0.0])
    assert m.emission_texture is not None
    assert m.transmission == pytest.approx(0.25) and m.ior == pytest.approx(1.33)
    assert sorted(m.to_json()["maps"]) == ["alpha", "base_color", "emission", "metallic_roughness", "normal"]
    assert material_from_json(m.to_json()).to_json() == {**m.to_json(), "maps": [], "textured": False}


def test_opaque_gltf_ignores_texture_alpha_and_defaults_to_single_sided(tmp_path):
    path = write_gltf(
        tmp_path / "o.glb",
        quad(),
        {"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}},
        [_half_alpha_texture()],
    )
    m = load_file_asset(path).parts[0].material
    assert m.alpha_mode == "OPAQUE" and m.texture_alpha is None and not m.uses_alpha
    assert m.double_sided is False  # glTF's default


def test_bad_material_input_is_a_warning_naming_the_file_and_problem(tmp_path):
    material = {
        "name": "bad",
        "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 3.0, "roughnessFactor": -1.0},
        "normalTexture": {"index": 1, "texCoord": 1},
        "emissiveTexture": {"index": 2, "extensions": {"KHR_texture_transform": {"scale": [2, 2]}}},
        "emissiveFactor": [1, 1, 1],
    }
    images = ["no_such_texture.png", b"this is not a png", np.zeros((2, 2, 3), np.uint8)]
    asset = load_file_asset(write_gltf(tmp_path / "bad.gltf", quad(), material, images))
    text = "\n".join(asset.warnings)
    assert "'no_such_texture.png' could not be read" in text, text
    assert "normalTexture 'bad_1.png' could not be read" in text, text  # the undecodable bytes, by file name
    assert "metallic factor 3 is outside [0, 1]: 1 used" in text, text
    assert "roughness factor -1 is outside [0, 1]: 0 used" in text, text
    assert "normalTexture on TEXCOORD_1" in text and "emissiveTexture KHR_texture_transform" in text, text
    m = asset.parts[0].material
    assert (m.metallic, m.roughness) == (1.0, 0.0) and m.texture_rgb is None and m.normal_texture is None


def test_material_rejects_maps_of_the_wrong_type():
    with pytest.raises(ValueError, match="normal_texture must be uint8"):
        Material("textureless", normal_texture=np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="alpha mode"):
        Material("textureless", alpha_mode="CLIP")


def _write_obj_quad(folder: Path, mtl_lines: list[str]) -> Path:
    """An OBJ quad with UVs using one material ``m`` of ``quad.mtl`` (the given lines)."""
    obj = folder / "quad.obj"
    obj.write_text(
        "mtllib quad.mtl\nv -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nusemtl m\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"
    )
    (folder / "quad.mtl").write_text("newmtl m\nKd 1 1 1\n" + "\n".join(mtl_lines) + "\n")
    return obj


def test_obj_mtl_maps_and_dissolve(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "albedo map.png").write_bytes(png_bytes(rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)))
    (tmp_path / "normal.png").write_bytes(png_bytes(np.full((8, 8, 3), (128, 140, 250), np.uint8)))
    (tmp_path / "height.png").write_bytes(png_bytes(rng.integers(0, 255, (8, 8), dtype=np.uint8)))
    (tmp_path / "alpha.png").write_bytes(png_bytes(np.full((8, 8), 100, np.uint8)))
    obj = _write_obj_quad(tmp_path, ["map_Kd albedo map.png", "map_Bump -bm 0.5 normal.png", "d 0.4"])
    m = load_file_asset(obj).parts[0].material
    assert m.texture_rgb is not None and m.normal_texture is not None and m.bump_texture is None
    assert m.normal_scale == pytest.approx(0.5)  # map_Bump holding a normal map is read as one
    assert (m.alpha_mode, m.alpha) == ("BLEND", pytest.approx(0.4))
    m = load_file_asset(_write_obj_quad(tmp_path, ["bump height.png", "map_d alpha.png"])).parts[0].material
    assert m.bump_texture is not None and m.normal_texture is None
    assert m.alpha_mode == "BLEND" and int(m.texture_alpha.mean()) == 100
    m = load_file_asset(_write_obj_quad(tmp_path, ["norm height.png", "Tr 0.25"])).parts[0].material
    assert m.normal_texture is not None and m.alpha == pytest.approx(0.75)  # norm is always a normal map
    asset = load_file_asset(_write_obj_quad(tmp_path, ["map_Bump gone.png", "Tr 1"]))
    text = "\n".join(asset.warnings)
    assert "'gone.png' does not exist" in text and "Tr 1 would make the part invisible" in text, text
    assert asset.parts[0].material.alpha_mode == "OPAQUE"
    asset = load_file_asset(_write_obj_quad(tmp_path, ["d 7"]))
    assert any("MTL d (dissolve) 7 is outside [0, 1]" in w for w in asset.warnings), asset.warnings


# --- Blender ------------------------------------------------------------------------------------------------


@pytest.mark.blender
def test_default_material_builds_the_plain_principled_shader():
    """Procedural materials set no new field: their node tree is what it was (output + BSDF), so their
    renders stay byte-identical."""
    bpy = require("bpy")
    from polysense.generator import bpy_scene

    bpy.ops.wm.read_factory_settings(use_empty=True)
    created: list = []
    for mat in (Material("metal", metallic=1.0), Material("glass", transmission=1.0)):
        m = bpy_scene._new_material(bpy, mat, "probe", False, created)
        assert sorted(n.type for n in m.node_tree.nodes) == ["BSDF_PRINCIPLED", "OUTPUT_MATERIAL"]
    bpy_scene.remove_created(created)


@pytest.mark.blender
def test_alpha_mask_cutout_is_background_in_mask_and_rgb(tmp_path):
    material = {"alphaMode": "MASK", "alphaCutoff": 0.5, "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}
    asset = load_file_asset(write_gltf(tmp_path / "mask.glb", quad(), material, [_half_alpha_texture()]))
    ((rgba, mask, _),) = _render(asset, tmp_path / "out")
    cols = mask.any(axis=0).nonzero()[0]
    assert len(cols) >= 6, mask.astype(int)
    # The quad spans image columns ~5..26; the texture's u < 0.5 half (image left, world -X) is cut out.
    assert not mask[:, : SIZE_PX // 2 - 1].any() and mask[:, SIZE_PX // 2 + 1 :].any()
    assert (rgba[:, : SIZE_PX // 2 - 1, 3] == 0).all()
    assert (rgba[mask, 3] > 200).mean() > 0.9  # MASK is binary: the kept half is opaque


@pytest.mark.blender
def test_alpha_blend_straight_alpha_and_single_sided_back(tmp_path):
    material = {"alphaMode": "BLEND", "pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 0.5]}}
    asset = load_file_asset(write_gltf(tmp_path / "blend.glb", quad(), material))
    (front, front_mask, _), (back, back_mask, _) = _render(asset, tmp_path / "out", (FRONT, BACK))
    centre = front[8:24, 8:24]
    # coverage 0.5 in the PNG's straight alpha (a few pixels are off by a 4-spp sample's share)
    assert (np.abs(centre[..., 3].astype(int) - 128) <= 2).mean() > 0.95
    assert centre[..., :3].mean() > 150  # straight (not premultiplied) colour: a lit white surface
    assert front_mask[8:24, 8:24].all()  # coverage >= Cycles' 0.5 pass threshold
    assert not back_mask.any() and (back[..., 3] == 0).all()  # single-sided: the back face is not drawn
    two_sided = dict(material, doubleSided=True)
    asset = load_file_asset(write_gltf(tmp_path / "blend2.glb", quad(), two_sided))
    ((_, back_mask, _),) = _render(asset, tmp_path / "out2", (BACK,))
    assert back_mask[8:24, 8:24].all()


@pytest.mark.blender
def test_normal_map_tilts_the_normal_pass_along_the_tangent(tmp_path):
    """A uniform normal map tilted along +u: the rendered normal tilts towards world +X, towards -X when the
    UVs are mirrored (the tangent frame follows u, as NormalTangentMirrorTest checks), and not at scale 0."""
    tilt = np.array([0.6, 0.0, 0.8])
    nmap = np.full((4, 4, 3), np.round((0.5 + 0.5 * tilt) * 255), np.uint8)
    means = {}
    for name, mirror, scale in (("plain", False, 1.0), ("mirrored", True, 1.0), ("scale0", False, 0.0)):
        material = {"normalTexture": {"index": 0, "scale": scale}}
        asset = load_file_asset(write_gltf(tmp_path / f"{name}.glb", quad(mirror_u=mirror), material, [nmap]))
        ((_, mask, normal),) = _render(asset, tmp_path / name, sensors=("mask", "normal"))
        means[name] = normal[mask].mean(0)
    np.testing.assert_allclose(means["scale0"], [0.0, -1.0, 0.0], atol=1e-3)  # the face normal, world -Y
    np.testing.assert_allclose(means["plain"], [0.6, -0.8, 0.0], atol=0.03)
    np.testing.assert_allclose(means["mirrored"], [-0.6, -0.8, 0.0], atol=0.03)


@pytest.mark.blender
def test_emissive_patch_is_bright_without_lights(tmp_path):
    patch = np.zeros((8, 8, 3), np.uint8)
    patch[2:6, 2:6] = 255
    material = {
        "emissiveTexture": {"index": 0},
        "emissiveFactor": [1.0, 1.0, 1.0],
        "pbrMetallicRoughness": {"baseColorFactor": [0.5, 0.5, 0.5, 1.0]},
    }
    asset = load_file_asset(write_gltf(tmp_path / "emissive.glb", quad(), material, [patch]))
    ((rgba, mask, _),) = _render(asset, tmp_path / "out", rig=DARK, sensors=("rgb", "mask"))
    centre, corner = rgba[13:19, 13:19, :3], rgba[6:9, 6:9, :3]  # patch centre vs the quad's dark border
    assert mask[6:9, 6:9].all() and centre.min() > 200 and corner.max() < 10, (centre, corner)


@pytest.mark.blender
def test_metallic_roughness_texture_sets_per_texel_roughness_and_metallic(tmp_path):
    """Read back from the built Blender material: Roughness = G x roughnessFactor, Metallic = B x metallicFactor
    per texel (the glTF packing), through a Non-Color image of the texture's pixels."""
    bpy = require("bpy")
    from polysense.generator import bpy_scene

    mr = np.zeros((2, 2, 3), np.uint8)
    mr[:, 0, 1], mr[:, 1, 1] = 0, 255  # roughness 0 at u < 0.5, 1 at u > 0.5
    mr[0, :, 2], mr[1, :, 2] = 255, 0  # metallic 1 on the top row (v = 1), 0 below
    material = {"pbrMetallicRoughness": {"metallicRoughnessTexture": {"index": 0}, "roughnessFactor": 0.5}}
    asset = load_file_asset(write_gltf(tmp_path / "mr.glb", quad(), material, [mr]))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    created: list = []
    m = bpy_scene._new_material(bpy, asset.parts[0].material, "mr", False, created)
    bsdf = next(n for n in m.node_tree.nodes if n.type == "BSDF_PRINCIPLED")

    def texel_value(socket_name: str, u: float, v: float) -> float:
        math_node = bsdf.inputs[socket_name].links[0].from_node
        assert math_node.operation == "MULTIPLY"
        channel = math_node.inputs[0].links[0].from_socket.name  # the Separate Color output
        image = math_node.inputs[0].links[0].from_node.inputs[0].links[0].from_node.image
        assert image.colorspace_settings.name == "Non-Color"
        px = np.array(image.pixels[:]).reshape(image.size[1], image.size[0], 4)  # row 0 = v = 0
        c = {"Red": 0, "Green": 1, "Blue": 2}[channel]
        return px[int(v * image.size[1]), int(u * image.size[0]), c] * math_node.inputs[1].default_value

    assert texel_value("Roughness", 0.25, 0.5) == pytest.approx(0.0)
    assert texel_value("Roughness", 0.75, 0.5) == pytest.approx(0.5)
    assert texel_value("Metallic", 0.5, 0.75) == pytest.approx(1.0)  # metallicFactor defaults to 1
    assert texel_value("Metallic", 0.5, 0.25) == pytest.approx(0.0)
    bpy_scene.remove_created(created)


@pytest.mark.blender
def test_real_assets_render_with_their_materials(real_assets_dir, tmp_path):
    """Textured GLBs show their texture; fuze.obj's MTL says "Tr 1" (opaque, as MeshLab writes it): visible."""
    from scipy.ndimage import binary_erosion

    for name in ("BoxTextured.glb", "Duck.glb", "fuze.obj", "monkey.glb"):
        asset = load_file_asset(real_assets_dir / name)
        ((rgba, mask, _),) = _render(asset, tmp_path / name, ((1.2, -1.6, 0.9),), sensors=("rgb", "mask"))
        assert mask.mean() > 0.05, name  # fuze, a bottle, covers ~8 % of the view
        inner = binary_erosion(mask, iterations=1)
        assert (rgba[inner, 3] == 255).all(), name  # opaque materials: full coverage inside the silhouette
        if name != "monkey.glb":
            assert asset.parts[0].material.texture_rgb is not None, name
            assert rgba[mask, :3].std(axis=0).max() > 15, name
