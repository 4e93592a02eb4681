"""The studio rig and Cycles render settings as code: one source for the ``.blend`` template and the adapter.

``blend_templates/build_templates.py`` calls :func:`build_studio` on an empty scene and saves the result as
``blend_templates/studio.blend``; :mod:`polysense.generator.bpy_scene` loads that file when it can find it
and otherwise calls :func:`build_studio` itself (the pip wheel ships no ``.blend``), so both paths give the
same scene. Everything here takes ``bpy`` objects as arguments; ``bpy`` itself is never imported at module
level.

What the studio holds
    * a world named :data:`WORLD_NAME` whose Background node is a uniform colour (the light rig's ambient
      term; hidden from the camera by ``film_transparent`` but it lights the object) — the "backdrop";
    * one camera object :data:`CAMERA_NAME` (the adapter moves it per view);
    * a collection :data:`OBJECT_COLLECTION` that receives every per-object datablock;
    * Cycles on the CPU, no denoiser, no adaptive sampling (a fixed sample count is reproducible),
      ``film_transparent`` (alpha = coverage), colour management display sRGB / view "Standard" / look
      None / exposure 0 / gamma 1 (so display values are the plain sRGB OETF of linear radiance), the
      view-layer Z and Normal passes, multilayer float32 EXR output, compositor and sequencer off
      (Blender 5 removed ``scene.node_tree``; polysense never uses the compositor).
"""

from __future__ import annotations

from typing import Any

WORLD_NAME = "PolysenseWorld"
CAMERA_NAME = "PolysenseCamera"
OBJECT_COLLECTION = "PolysenseObject"
#: Marker stored on the scene so the adapter can tell a polysense studio from an arbitrary .blend.
STUDIO_MARKER = "polysense_studio_version"
STUDIO_VERSION = 1


def configure_render(
    scene: Any,
    *,
    samples: int = 32,
    threads: int = 0,
    seed: int = 0,
    filter_width_px: float = 1.5,
    max_bounces: int = 8,
    persistent_data: bool = True,
) -> None:
    """Cycles CPU settings on ``scene`` (a ``bpy.types.Scene``); called per render pass by the adapter.

    ``threads`` 0 means all cores. ``filter_width_px`` is the pixel filter width (Blackman-Harris); a tiny
    width (0.01) puts every camera ray at the pixel centre, as the data pass needs.
    """
    if samples < 1:
        raise ValueError(f"studio_template: samples must be >= 1, got {samples}")
    r = scene.render
    r.engine = "CYCLES"
    c = scene.cycles
    c.device = "CPU"
    c.samples = int(samples)
    c.preview_samples = int(samples)
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.seed = int(seed) & 0x7FFFFFFF
    c.use_animated_seed = False
    c.filter_width = float(filter_width_px)
    c.max_bounces = int(max_bounces)
    c.transparent_max_bounces = max(int(max_bounces), 8)
    c.use_auto_tile = False
    r.threads_mode = "AUTO" if threads == 0 else "FIXED"
    if threads:
        r.threads = int(threads)
    r.use_persistent_data = bool(persistent_data)
    r.film_transparent = True
    r.resolution_percentage = 100
    r.pixel_aspect_x = 1.0
    r.pixel_aspect_y = 1.0
    r.use_border = False
    r.use_compositing = False
    r.use_sequencer = False
    r.use_motion_blur = False
    configure_color_management(scene)
    configure_multilayer_exr_output(scene)


def configure_color_management(scene: Any) -> None:
    """Display sRGB, view "Standard", no look, exposure 0, gamma 1: display = sRGB OETF(linear)."""
    scene.display_settings.display_device = "sRGB"
    vs = scene.view_settings
    vs.view_transform = "Standard"
    vs.look = "None"
    vs.exposure = 0.0
    vs.gamma = 1.0
    vs.use_curve_mapping = False


def configure_multilayer_exr_output(scene: Any) -> None:
    """Still images go to float32 multilayer EXR (Blender 5: ``media_type`` must be set first)."""
    im = scene.render.image_settings
    if hasattr(im, "media_type"):  # Blender >= 5.0
        im.media_type = "MULTI_LAYER_IMAGE"
    im.file_format = "OPEN_EXR_MULTILAYER"
    im.color_depth = "32"
    im.exr_codec = "ZIP"
    im.color_mode = "RGBA"


def configure_data_passes(view_layer: Any) -> None:
    """Enable the Z (planar depth) and Normal (world space) passes on a ``bpy.types.ViewLayer``."""
    view_layer.use_pass_combined = True
    view_layer.use_pass_z = True
    view_layer.use_pass_normal = True


def configure_diffuse_passes(view_layer: Any, enabled: bool) -> None:
    """Diffuse Direct / Indirect / Color passes on a ``bpy.types.ViewLayer`` (the exposure rule reads them)."""
    view_layer.use_pass_diffuse_direct = bool(enabled)
    view_layer.use_pass_diffuse_indirect = bool(enabled)
    view_layer.use_pass_diffuse_color = bool(enabled)


def build_world(bpy: Any, scene: Any, ambient_rgb: tuple[float, float, float] = (0.2, 0.2, 0.2)) -> Any:
    """Create (or reuse) :data:`WORLD_NAME` with a uniform Background colour and assign it to ``scene``."""
    world = bpy.data.worlds.get(WORLD_NAME) or bpy.data.worlds.new(WORLD_NAME)
    if world.node_tree is None:  # Blender < 5 creates node-less worlds
        world.use_nodes = True
    nodes = world.node_tree.nodes
    nodes.clear()
    bg = nodes.new("ShaderNodeBackground")
    bg.name = "Ambient"
    out = nodes.new("ShaderNodeOutputWorld")
    world.node_tree.links.new(bg.outputs["Background"], out.inputs["Surface"])
    scene.world = world
    set_ambient(world, ambient_rgb)
    return world


def set_ambient(world: Any, ambient_rgb: tuple[float, float, float]) -> None:
    """Uniform environment radiance (linear RGB) of the studio world."""
    bg = world.node_tree.nodes.get("Ambient")
    if bg is None:
        raise ValueError(f"studio_template: world {world.name!r} has no 'Ambient' Background node")
    r, g, b = (float(x) for x in ambient_rgb)
    bg.inputs["Color"].default_value = (r, g, b, 1.0)
    bg.inputs["Strength"].default_value = 1.0


def build_studio(bpy: Any, scene: Any) -> None:
    """Turn an empty ``scene`` into the polysense studio (world, camera, object collection, settings)."""
    configure_render(scene)
    configure_data_passes(scene.view_layers[0])
    build_world(bpy, scene)
    cam_data = bpy.data.cameras.get(CAMERA_NAME) or bpy.data.cameras.new(CAMERA_NAME)
    cam_data.clip_start = 0.01
    cam_data.clip_end = 1000.0
    cam_data.sensor_fit = "HORIZONTAL"
    cam_obj = bpy.data.objects.get(CAMERA_NAME) or bpy.data.objects.new(CAMERA_NAME, cam_data)
    if cam_obj.name not in scene.collection.objects:
        scene.collection.objects.link(cam_obj)
    scene.camera = cam_obj
    coll = bpy.data.collections.get(OBJECT_COLLECTION) or bpy.data.collections.new(OBJECT_COLLECTION)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    scene[STUDIO_MARKER] = STUDIO_VERSION


def is_studio(scene: Any) -> bool:
    """True when ``scene`` was built by :func:`build_studio` with the current :data:`STUDIO_VERSION`."""
    return int(scene.get(STUDIO_MARKER, -1)) == STUDIO_VERSION
