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


def _new_texture_image(bpy: Any, texture_rgb: np.ndarray, name: str) -> Any:
    """sRGB uint8 [H,W,3] (row 0 = top, v = 1) -> a packed-in-memory byte image (Blender rows start at the bottom)."""
    tex = np.asarray(texture_rgb)
    if tex.ndim != 3 or tex.shape[2] not in (3, 4) or tex.dtype != np.uint8:
        raise ValueError(f"bpy_scene: texture {name!r} must be uint8 [H,W,3], got {tex.dtype} {tex.shape}")
    h, w = tex.shape[:2]
    img = bpy.data.images.new(name, width=w, height=h, alpha=False, float_buffer=False)
    img.colorspace_settings.name = "sRGB"
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = tex[..., :3].astype(np.float32) / 255.0
    img.pixels.foreach_set(rgba[::-1].ravel())
    img.update()
    return img


def _new_material(bpy: Any, mat: Material, name: str, has_vertex_colors: bool, created: list) -> Any:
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
    if mat.texture_rgb is not None:
        img = _new_texture_image(bpy, mat.texture_rgb, f"{name}_tex")
        created.append(("images", img.name))
        tex = nt.nodes.new("ShaderNodeTexImage")
        tex.image = img
        tex.interpolation = "Linear"
        uv = nt.nodes.new("ShaderNodeUVMap")
        uv.uv_map = "UVMap"
        nt.links.new(uv.outputs["UV"], tex.inputs["Vector"])
        color_socket = tex.outputs["Color"]
    if has_vertex_colors:
        attr = nt.nodes.new("ShaderNodeVertexColor")
        attr.layer_name = "Col"
        color_socket = _multiply(nt, color_socket, attr.outputs["Color"])
    if color_socket is not None:
        base = nt.nodes.new("ShaderNodeRGB")
        base.outputs["Color"].default_value = (r, g, b, 1.0)
        color_socket = _multiply(nt, color_socket, base.outputs["Color"])
        nt.links.new(color_socket, bsdf.inputs["Base Color"])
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
