"""The bpy adapter: builds a Blender scene from an :class:`ObjectAsset`, a :class:`LightRig` and cameras.

All ``bpy`` imports happen inside functions, so this module imports without Blender. Meshes are written
with ``foreach_set`` from numpy (no importers). Each object scene starts from a fresh studio (the
``studio.blend`` template when found, else :func:`studio_template.build_studio` on an empty scene), and
:func:`object_scene` removes every datablock it created on exit, so persistent worker processes do not
leak meshes, materials, images, lights or cameras between objects.

Frames: vertices are in the polysense world (Z up) which is Blender's world
(``frames.BLENDER_WORLD_FROM_WORLD`` is the identity); Blender camera and light axes are OpenGL's
(looking down local -Z), obtained with ``frames.world_from_cam_cv_to_gl``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from polysense.core import frames
from polysense.core.cameras import Camera
from polysense.generator import studio_template
from polysense.generator.asset import Material, ObjectAsset, Part
from polysense.generator.lights import Light, LightRig

TEMPLATE_ENV = "POLYSENSE_BLEND_TEMPLATES"
TEMPLATE_FILE = "studio.blend"


@contextlib.contextmanager
def quiet_stdout():
    """Send C-level stdout (Blender's render log) to /dev/null for the duration."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def find_studio_template() -> Path | None:
    """``$POLYSENSE_BLEND_TEMPLATES/studio.blend``, else ``<repo>/blend_templates/studio.blend``, else None."""
    env = os.environ.get(TEMPLATE_ENV, "")
    candidates = [Path(env) / TEMPLATE_FILE] if env else []
    candidates.append(Path(__file__).resolve().parent.parent / "blend_templates" / TEMPLATE_FILE)
    for c in candidates:
        if c.is_file():
            return c
    return None


def load_studio(template: str = "auto") -> str:
    """Reset bpy to a fresh studio scene; returns what was used: ``"blend:<path>"`` or ``"code"``.

    template: "auto" (the .blend when found, else code), "blend" (the .blend or a ValueError), "code".
    """
    import bpy

    if template not in ("auto", "blend", "code"):
        raise ValueError(f"bpy_scene: template must be 'auto', 'blend' or 'code', got {template!r}")
    path = find_studio_template() if template != "code" else None
    if template == "blend" and path is None:
        raise ValueError(f"bpy_scene: no {TEMPLATE_FILE} in ${TEMPLATE_ENV} or <repo>/blend_templates")
    if path is not None:
        with quiet_stdout():
            bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
        if studio_template.is_studio(bpy.context.scene):
            return f"blend:{path}"
        # A stale template (older STUDIO_VERSION): fall back to code rather than render a wrong scene.
    bpy.ops.wm.read_factory_settings(use_empty=True)
    studio_template.build_studio(bpy, bpy.context.scene)
    return "code"


@dataclasses.dataclass
class SceneHandles:
    """What :func:`object_scene` built; ``created`` lists (collection name, datablock name) to remove."""

    scene: Any
    camera_object: Any
    template: str
    created: list[tuple[str, str]] = dataclasses.field(default_factory=list)


# --- meshes and materials -----------------------------------------------------------------------------


def _new_mesh(bpy: Any, part: Part, name: str) -> Any:
    v = np.asarray(part.vertices_world, dtype=np.float64)
    f = np.asarray(part.faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"bpy_scene: part {name!r} needs vertices [V,3] and faces [F,3], got {v.shape}, {f.shape}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"bpy_scene: part {name!r} has face indices outside [0, {len(v)})")
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(v))
    me.vertices.foreach_set("co", v.astype(np.float32).ravel())
    me.loops.add(3 * len(f))
    me.loops.foreach_set("vertex_index", f.astype(np.int32).ravel())
    me.polygons.add(len(f))
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * len(f), 3, dtype=np.int32))
    me.polygons.foreach_set("loop_total", np.full(len(f), 3, dtype=np.int32))
    me.polygons.foreach_set("use_smooth", np.zeros(len(f), dtype=bool))  # flat: Normal pass = face normal
    loop_vertex = f.ravel()
    if part.uv is not None:
        uv = np.asarray(part.uv, dtype=np.float32)
        if uv.shape != (len(v), 2):
            raise ValueError(f"bpy_scene: part {name!r} uv must be [V,2]={len(v), 2}, got {uv.shape}")
        layer = me.uv_layers.new(name="UVMap")
        layer.data.foreach_set("uv", uv[loop_vertex].ravel())
    if part.vertex_colors_rgb is not None:
        col = np.asarray(part.vertex_colors_rgb, dtype=np.float32)
        if col.shape != (len(v), 3):
            raise ValueError(f"bpy_scene: part {name!r} vertex_colors_rgb must be [V,3], got {col.shape}")
        attr = me.color_attributes.new(name="Col", type="FLOAT_COLOR", domain="POINT")  # linear floats
        rgba = np.concatenate([col, np.ones((len(v), 1), np.float32)], axis=1)
        attr.data.foreach_set("color", rgba.ravel())
    me.validate(clean_customdata=False)
    me.update()
    return me


def _new_image(bpy: Any, pixels: np.ndarray, name: str, colorspace: str, alpha: np.ndarray | None = None) -> Any:
    """uint8 [H,W] or [H,W,3] (row 0 = top) plus an optional straight alpha [H,W] -> a byte image.

    ``colorspace`` "sRGB" for colours, "Non-Color" for data (metallic-roughness, normals, heights, alpha).
    Byte images hold the stored values unconverted, so [H,W] data is put in every channel."""
    px = np.asarray(pixels)
    if px.dtype != np.uint8 or px.ndim not in (2, 3) or (px.ndim == 3 and px.shape[2] != 3):
        raise ValueError(f"bpy_scene: image {name!r} must be uint8 [H,W] or [H,W,3], got {px.dtype} {px.shape}")
    if px.ndim == 2:
        px = np.repeat(px[..., None], 3, axis=2)
    h, w = px.shape[:2]
    if alpha is not None and np.asarray(alpha).shape != (h, w):
        raise ValueError(f"bpy_scene: image {name!r} alpha must be [H,W]={h, w}, got {np.asarray(alpha).shape}")
    img = bpy.data.images.new(name, width=w, height=h, alpha=alpha is not None, float_buffer=False)
    img.colorspace_settings.name = colorspace
    if alpha is not None:
        img.alpha_mode = "STRAIGHT"
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = px.astype(np.float32) / 255.0
    if alpha is not None:
        rgba[..., 3] = np.asarray(alpha, np.float32) / 255.0
    img.pixels.foreach_set(rgba[::-1].ravel())
    img.update()
    return img


def _image_node(bpy: Any, nt: Any, image: Any, created: list, interpolation: str = "Linear") -> Any:
    """An Image Texture node reading ``image`` through the part's "UVMap" layer."""
    created.append(("images", image.name))
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.interpolation = interpolation
    uv = nt.nodes.new("ShaderNodeUVMap")
    uv.uv_map = "UVMap"
    nt.links.new(uv.outputs["UV"], tex.inputs["Vector"])
    return tex


def _math(nt: Any, op: str, a: Any, b: Any) -> Any:
    """``a op b`` with a Math node; either side a socket or a number."""
    node = nt.nodes.new("ShaderNodeMath")
    node.operation = op
    for i, x in enumerate((a, b)):
        if isinstance(x, (int, float)):
            node.inputs[i].default_value = float(x)
        else:
            nt.links.new(x, node.inputs[i])
    return node.outputs["Value"]


def _new_material(bpy: Any, mat: Material, name: str, has_vertex_colors: bool, created: list) -> Any:
    """A Principled BSDF material: glTF metallic-roughness (see :class:`Material`) in Cycles nodes.

    Only what a material sets is built: a default procedural material is the BSDF with constant inputs
    (plus its texture or vertex colours), as it always was."""
    m = bpy.data.materials.new(name)
    created.append(("materials", m.name))
    if m.node_tree is None:  # Blender < 5 creates node-less materials
        m.use_nodes = True
    nt = m.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfPrincipled")
    nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    r, g, b = (float(x) for x in mat.base_color_rgb)
    bsdf.inputs["Base Color"].default_value = (r, g, b, 1.0)
    bsdf.inputs["Roughness"].default_value = float(np.clip(mat.roughness, 0.0, 1.0))
    bsdf.inputs["Metallic"].default_value = float(np.clip(mat.metallic, 0.0, 1.0))
    bsdf.inputs["IOR"].default_value = float(max(mat.ior, 1.0))
    bsdf.inputs["Transmission Weight"].default_value = float(np.clip(mat.transmission, 0.0, 1.0))
    color_socket = None  # the output multiplying the base colour, built from texture and vertex colours
    alpha_socket = None  # straight coverage from the base colour texture's alpha
    if mat.texture_rgb is not None:
        tex_rgb = np.asarray(mat.texture_rgb)
        if tex_rgb.ndim != 3 or tex_rgb.shape[2] not in (3, 4) or tex_rgb.dtype != np.uint8:
            raise ValueError(f"bpy_scene: texture {name!r} must be uint8 [H,W,3], got {tex_rgb.dtype} {tex_rgb.shape}")
        packed_alpha = mat.uses_alpha and mat.texture_alpha is not None
        packed_alpha = packed_alpha and np.asarray(mat.texture_alpha).shape == tex_rgb.shape[:2]
        img = _new_image(
            bpy, tex_rgb[..., :3], f"{name}_tex", "sRGB", alpha=mat.texture_alpha if packed_alpha else None
        )
        tex = _image_node(bpy, nt, img, created)
        color_socket = tex.outputs["Color"]
        if packed_alpha:
            alpha_socket = tex.outputs["Alpha"]
    if has_vertex_colors:
        attr = nt.nodes.new("ShaderNodeVertexColor")
        attr.layer_name = "Col"
        color_socket = _multiply(nt, color_socket, attr.outputs["Color"])
    if color_socket is not None:
        base = nt.nodes.new("ShaderNodeRGB")
        base.outputs["Color"].default_value = (r, g, b, 1.0)
        color_socket = _multiply(nt, color_socket, base.outputs["Color"])
        nt.links.new(color_socket, bsdf.inputs["Base Color"])
    if mat.uses_alpha:
        if mat.texture_alpha is not None and alpha_socket is None:
            a_img = _new_image(bpy, np.asarray(mat.texture_alpha), f"{name}_alpha", "Non-Color")
            alpha_socket = _image_node(bpy, nt, a_img, created).outputs["Color"]  # grey: any channel
        alpha = float(np.clip(mat.alpha, 0.0, 1.0))
        coverage = alpha if alpha_socket is None else _math(nt, "MULTIPLY", alpha_socket, alpha)
        if mat.alpha_mode == "MASK":  # glTF: opaque where alpha >= cutoff, else fully transparent
            cutoff = float(mat.alpha_cutoff)
            if isinstance(coverage, float):
                coverage = 1.0 if coverage >= cutoff else 0.0
            else:
                coverage = _math(nt, "SUBTRACT", 1.0, _math(nt, "LESS_THAN", coverage, cutoff))
        if isinstance(coverage, float):
            bsdf.inputs["Alpha"].default_value = coverage
        else:
            nt.links.new(coverage, bsdf.inputs["Alpha"])
    if mat.metallic_roughness_texture is not None:
        mr_img = _new_image(bpy, np.asarray(mat.metallic_roughness_texture), f"{name}_mr", "Non-Color")
        sep = nt.nodes.new("ShaderNodeSeparateColor")
        nt.links.new(_image_node(bpy, nt, mr_img, created).outputs["Color"], sep.inputs["Color"])
        rough = _math(nt, "MULTIPLY", sep.outputs["Green"], float(np.clip(mat.roughness, 0.0, 1.0)))
        metal = _math(nt, "MULTIPLY", sep.outputs["Blue"], float(np.clip(mat.metallic, 0.0, 1.0)))
        nt.links.new(rough, bsdf.inputs["Roughness"])
        nt.links.new(metal, bsdf.inputs["Metallic"])
    normal_socket = None
    if mat.normal_texture is not None:
        n_img = _new_image(bpy, np.asarray(mat.normal_texture), f"{name}_normal", "Non-Color")
        nmap = nt.nodes.new("ShaderNodeNormalMap")
        nmap.space = "TANGENT"
        nmap.uv_map = "UVMap"
        nmap.inputs["Strength"].default_value = float(max(mat.normal_scale, 0.0))
        nt.links.new(_image_node(bpy, nt, n_img, created).outputs["Color"], nmap.inputs["Color"])
        normal_socket = nmap.outputs["Normal"]
    if mat.bump_texture is not None:
        h_img = _new_image(bpy, np.asarray(mat.bump_texture), f"{name}_bump", "Non-Color")
        bump = nt.nodes.new("ShaderNodeBump")
        bump.inputs["Strength"].default_value = float(np.clip(mat.bump_strength, 0.0, 1.0))
        bump.inputs["Distance"].default_value = 0.02  # of the normalized object's unit size
        nt.links.new(_image_node(bpy, nt, h_img, created).outputs["Color"], bump.inputs["Height"])
        if normal_socket is not None:
            nt.links.new(normal_socket, bump.inputs["Normal"])
        normal_socket = bump.outputs["Normal"]
    if normal_socket is not None:
        nt.links.new(normal_socket, bsdf.inputs["Normal"])
    if mat.emits or mat.emission_texture is not None:
        e = np.maximum(np.asarray(mat.emission_rgb, dtype=np.float64), 0.0)
        strength = float(e.max())
        e_col = e / strength if strength > 0 else e
        bsdf.inputs["Emission Strength"].default_value = strength
        bsdf.inputs["Emission Color"].default_value = (*(float(c) for c in e_col), 1.0)
        if mat.emission_texture is not None:
            e_img = _new_image(bpy, np.asarray(mat.emission_texture), f"{name}_emission", "sRGB")
            e_rgb = nt.nodes.new("ShaderNodeRGB")
            e_rgb.outputs["Color"].default_value = (*(float(c) for c in e_col), 1.0)
            socket = _multiply(nt, _image_node(bpy, nt, e_img, created).outputs["Color"], e_rgb.outputs["Color"])
            nt.links.new(socket, bsdf.inputs["Emission Color"])
    if not mat.double_sided:  # single-sided: a back face lets the ray through, as a rasterizer culls it
        geo = nt.nodes.new("ShaderNodeNewGeometry")
        clear = nt.nodes.new("ShaderNodeBsdfTransparent")
        mix = nt.nodes.new("ShaderNodeMixShader")
        nt.links.new(geo.outputs["Backfacing"], mix.inputs["Fac"])
        nt.links.new(bsdf.outputs["BSDF"], mix.inputs[1])
        nt.links.new(clear.outputs["BSDF"], mix.inputs[2])
        nt.links.new(mix.outputs["Shader"], out.inputs["Surface"])
    return m


def _multiply(nt: Any, a: Any, b: Any) -> Any:
    if a is None:
        return b
    mix = nt.nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    mix.blend_type = "MULTIPLY"
    mix.inputs["Factor"].default_value = 1.0
    nt.links.new(a, mix.inputs["A"])
    nt.links.new(b, mix.inputs["B"])
    return mix.outputs["Result"]


def add_asset(bpy: Any, scene: Any, asset: ObjectAsset, created: list) -> list[Any]:
    """One mesh object + one material per part, linked into the studio's object collection."""
    if not asset.parts:
        raise ValueError(f"bpy_scene: asset {asset.uid!r} has no parts")
    coll = bpy.data.collections.get(studio_template.OBJECT_COLLECTION) or scene.collection
    objs = []
    for i, part in enumerate(asset.parts):
        name = f"part_{i:03d}"
        me = _new_mesh(bpy, part, name)
        created.append(("meshes", me.name))
        mat = _new_material(bpy, part.material, f"mat_{i:03d}", part.vertex_colors_rgb is not None, created)
        me.materials.append(mat)
        ob = bpy.data.objects.new(name, me)
        created.append(("objects", ob.name))
        coll.objects.link(ob)
        objs.append(ob)
    return objs


# --- lights and cameras -------------------------------------------------------------------------------


def _light_world_from_local(light: Light) -> np.ndarray:
    """Blender lights emit along local -Z (OpenGL camera axes): aim that axis at the origin."""
    world_from_cv = frames.look_at_world_from_cam_cv(np.asarray(light.position_world), np.zeros(3))
    return frames.world_from_cam_cv_to_gl(world_from_cv)


def add_lights(bpy: Any, scene: Any, rig: LightRig, created: list) -> None:
    """Point / square area lights (power in W, area lights facing the origin); ambient = world colour."""
    from mathutils import Matrix

    for i, light in enumerate(rig.lights):
        if light.kind not in ("point", "area"):
            raise ValueError(f"bpy_scene: unknown light kind {light.kind!r}")
        data = bpy.data.lights.new(f"light_{i:02d}", type="POINT" if light.kind == "point" else "AREA")
        created.append(("lights", data.name))
        data.energy = float(light.power_w)
        data.color = tuple(float(c) for c in light.color_rgb)
        if light.kind == "area":
            data.shape = "SQUARE"
            data.size = float(max(light.size_m, 1e-3))
        else:
            data.shadow_soft_size = float(light.size_m)
        ob = bpy.data.objects.new(f"light_{i:02d}", data)
        created.append(("objects", ob.name))
        ob.matrix_world = Matrix(_light_world_from_local(light).tolist())
        scene.collection.objects.link(ob)
    world = scene.world or studio_template.build_world(bpy, scene)
    studio_template.set_ambient(world, rig.ambient_rgb)


def set_camera(scene: Any, camera_object: Any, camera: Camera) -> None:
    """Point the studio camera at one view: resolution, lens/shift from K, OpenGL-axes ``matrix_world``."""
    from mathutils import Matrix

    K = np.asarray(camera.K_px, dtype=np.float64)
    if abs(K[0, 0] - K[1, 1]) > 1e-6 * K[0, 0] or abs(K[0, 1]) > 1e-9:
        raise ValueError(f"bpy_scene: Blender cameras need square pixels and no skew, got K={K.tolist()}")
    scene.render.resolution_x = int(camera.width)
    scene.render.resolution_y = int(camera.height)
    lens = frames.blender_lens_from_K(K, camera.width, camera.height)
    cd = camera_object.data
    cd.type = "PERSP"
    cd.sensor_fit = lens["sensor_fit"]
    cd.sensor_width = lens["sensor_width_mm"]
    cd.lens = lens["lens_mm"]
    cd.shift_x = lens["shift_x"]
    cd.shift_y = lens["shift_y"]
    camera_object.matrix_world = Matrix(frames.world_from_cam_cv_to_gl(camera.world_from_cam).tolist())
    scene.camera = camera_object


# --- lifetime -----------------------------------------------------------------------------------------


def remove_created(created: list[tuple[str, str]]) -> int:
    """Remove the listed datablocks (objects first) and purge orphans; returns how many were removed."""
    import bpy

    order = {"objects": 0, "meshes": 1, "lights": 1, "cameras": 1, "materials": 2, "images": 3}
    n = 0
    for coll_name, name in sorted(created, key=lambda cn: order.get(cn[0], 9)):
        coll = getattr(bpy.data, coll_name)
        block = coll.get(name)
        if block is not None:
            coll.remove(block, do_unlink=True)
            n += 1
    created.clear()
    bpy.data.orphans_purge(do_local_ids=True, do_linked_ids=True, do_recursive=True)
    return n


def datablock_counts() -> dict[str, int]:
    """Counts of the datablock kinds an object scene creates (for leak checks)."""
    import bpy

    return {k: len(getattr(bpy.data, k)) for k in ("objects", "meshes", "materials", "images", "lights", "cameras")}


@contextlib.contextmanager
def object_scene(asset: ObjectAsset, rig: LightRig, template: str = "auto") -> Iterator[SceneHandles]:
    """Fresh studio + the asset's meshes/materials + lights; removes all of it again on exit.

    Use :func:`set_camera` with ``handles.camera_object`` for each view inside the block.
    """
    import bpy

    used = load_studio(template)
    scene = bpy.context.scene
    cam = bpy.data.objects.get(studio_template.CAMERA_NAME)
    if cam is None or cam.type != "CAMERA":
        raise ValueError(f"bpy_scene: studio scene ({used}) has no camera {studio_template.CAMERA_NAME!r}")
    handles = SceneHandles(scene=scene, camera_object=cam, template=used)
    try:
        add_asset(bpy, scene, asset, handles.created)
        add_lights(bpy, scene, rig, handles.created)
        yield handles
    finally:
        remove_created(handles.created)
