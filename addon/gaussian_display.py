"""Geometry Nodes display of Gaussians, built in code: oriented scaled ellipsoids, splats, or a light point mode.

Node group ``Polysense Gaussians`` (inputs: Geometry, ``Points Only``, ``Sigma Scale``, ``Splats``):

* ellipsoid mode: an ico sphere (radius 1) instanced on every point, rotated by ``gs_rotation`` and scaled
  by ``gs_scale * Sigma Scale``; the point attributes propagate to the instances.
* point mode (for millions of splats): ``Mesh to Points`` with radius = mean sigma * ``Sigma Scale``;
  viewport point clouds draw fast, and Cycles/EEVEE render them as spheres.

* splat mode (``Splats``, over the other two): a splat-faithful display. An ico sphere of radius
  ``SPLAT_EXTENT_SIGMAS`` (in sigmas) instanced like the ellipsoids but scaled by ``gs_scale`` alone, with
  material ``Polysense Gaussian Splat``, which makes each instance render as its Gaussian: at a shading
  point the instance's object coordinates ``o`` are in the Gaussian's whitened frame (sigma units), the
  view ray's direction in that frame ``v`` (the incoming vector transformed world -> object), and the
  ray's closest whitened distance to the centre is ``d^2 = |o|^2 - (o . v)^2 / |v|^2``; the front face shows
  ``gs_color`` with alpha ``opacity * exp(-d^2 / 2)`` (clamped to 0.99, as the reference rasterizer does)
  and the back face is fully transparent, so each Gaussian is blended once, with its own anisotropic
  falloff, in depth order along the ray. That is the 3DGS splat (model/reconstruction/gaussian_render.py
  projects the covariance to the image instead: the same value up to the perspective's local
  linearization). Colours are display (sRGB) values as in a 3DGS viewer, emitted in linear (the sRGB
  curve undone), so the Standard view transform shows them as stored, and overlaps blend in linear light;
  :func:`splat_render_settings` (``viewer_blend=True``) switches the scene to blending display values, as
  a viewer does. Cycles needs transparent bounces for the overlapping splats (also that function).

Material ``Polysense Gaussian``: emission of ``gs_color`` (the Gaussians' colour is baked radiance, so it
is shown unlit) mixed with transparency by the opacity (``gs_color`` alpha). The attribute is read both as
an instancer attribute (ellipsoids) and a geometry attribute (points); the missing one reads zero, so
their sum is the value in either mode. EEVEE uses dithered transparency (both materials): stochastic,
order independent, converging to the sorted blend with the render samples.
"""

from __future__ import annotations

NODE_GROUP_NAME = "Polysense Gaussians"
MATERIAL_NAME = "Polysense Gaussian"
SPLAT_MATERIAL_NAME = "Polysense Gaussian Splat"
MODIFIER_NAME = "Polysense Gaussians"
#: Above this many Gaussians, AUTO display uses the point mode.
AUTO_POINTS_THRESHOLD = 300_000
#: Ellipsoid radius in standard deviations (the visible body of a Gaussian).
DEFAULT_SIGMA_SCALE = 1.5
#: Splat instance radius in standard deviations: the falloff there is exp(-4.5) ~ 1 %.
SPLAT_EXTENT_SIGMAS = 3.0
#: Ico sphere subdivisions of a splat instance: 2 (80 faces) keeps the faces beyond 2.8 sigma.
SPLAT_SUBDIVISIONS = 2
#: Cycles transparent bounces :func:`splat_render_settings` asks for (each splat on a ray takes two).
SPLAT_TRANSPARENT_BOUNCES = 256
DISPLAY_MODES = ("AUTO", "ELLIPSOIDS", "POINTS", "SPLATS")
#: Scene custom property the splat material reads (1: emit stored colours unconverted; see splat_render_settings).
VIEWER_BLEND_PROP = "polysense_viewer_blend"
_VERSION = 2  # bump when the node setup changes; older groups are rebuilt


def points_only_for(display_mode: str, count: int) -> bool:
    """Display mode (:data:`DISPLAY_MODES`) -> whether to use the point mode."""
    if display_mode == "AUTO":
        return count > AUTO_POINTS_THRESHOLD
    if display_mode in DISPLAY_MODES:
        return display_mode == "POINTS"
    raise ValueError(f"gaussian_display: unknown display mode {display_mode!r} ({', '.join(DISPLAY_MODES)})")


def splats_for(display_mode: str) -> bool:
    """Display mode (:data:`DISPLAY_MODES`) -> whether to use the splat mode."""
    if display_mode not in DISPLAY_MODES:
        raise ValueError(f"gaussian_display: unknown display mode {display_mode!r} ({', '.join(DISPLAY_MODES)})")
    return display_mode == "SPLATS"


def gaussian_material():
    """The shared material (created once per blend file)."""
    import bpy

    mat = bpy.data.materials.get(MATERIAL_NAME)
    if mat is not None and mat.get("polysense_version") == _VERSION:
        return mat
    if mat is None:
        mat = bpy.data.materials.new(MATERIAL_NAME)
    mat["polysense_version"] = _VERSION
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    attr_inst = nt.nodes.new("ShaderNodeAttribute")
    attr_inst.attribute_type, attr_inst.attribute_name = "INSTANCER", "gs_color"
    attr_geom = nt.nodes.new("ShaderNodeAttribute")
    attr_geom.attribute_type, attr_geom.attribute_name = "GEOMETRY", "gs_color"
    color = nt.nodes.new("ShaderNodeVectorMath")
    color.operation = "ADD"
    alpha = nt.nodes.new("ShaderNodeMath")
    alpha.operation, alpha.use_clamp = "ADD", True
    emission = nt.nodes.new("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = 1.0
    transparent = nt.nodes.new("ShaderNodeBsdfTransparent")
    mix = nt.nodes.new("ShaderNodeMixShader")
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    links = nt.links
    links.new(attr_inst.outputs["Color"], color.inputs[0])
    links.new(attr_geom.outputs["Color"], color.inputs[1])
    links.new(attr_inst.outputs["Alpha"], alpha.inputs[0])
    links.new(attr_geom.outputs["Alpha"], alpha.inputs[1])
    links.new(color.outputs["Vector"], emission.inputs["Color"])
    links.new(alpha.outputs["Value"], mix.inputs["Fac"])
    links.new(transparent.outputs["BSDF"], mix.inputs[1])
    links.new(emission.outputs["Emission"], mix.inputs[2])
    links.new(mix.outputs["Shader"], out.inputs["Surface"])
    for i, node in enumerate((attr_inst, attr_geom, color, emission, mix, out)):
        node.location = (200 * i - 600, 0)
    if hasattr(mat, "surface_render_method"):  # EEVEE (4.2+)
        mat.surface_render_method = "DITHERED"
    if hasattr(mat, "blend_method"):
        mat.blend_method = "HASHED"
    return mat


def _srgb_to_linear(nt, color_socket):
    """Node chain ((c + 0.055) / 1.055) ** 2.4 per channel: the sRGB curve undone (its linear toe, below
    0.04045, differs from this by under 2e-4)."""
    add = nt.nodes.new("ShaderNodeVectorMath")
    add.operation = "ADD"
    add.inputs[1].default_value = (0.055, 0.055, 0.055)
    scale = nt.nodes.new("ShaderNodeVectorMath")
    scale.operation = "SCALE"
    scale.inputs["Scale"].default_value = 1.0 / 1.055
    power = nt.nodes.new("ShaderNodeVectorMath")
    power.operation = "POWER"
    power.inputs[1].default_value = (2.4, 2.4, 2.4)
    nt.links.new(color_socket, add.inputs[0])
    nt.links.new(add.outputs["Vector"], scale.inputs[0])
    nt.links.new(scale.outputs["Vector"], power.inputs[0])
    return power.outputs["Vector"]


def splat_material():
    """The shared splat material (created once per blend file): see the module docstring."""
    import bpy

    mat = bpy.data.materials.get(SPLAT_MATERIAL_NAME)
    if mat is not None and mat.get("polysense_version") == _VERSION:
        return mat
    if mat is None:
        mat = bpy.data.materials.new(SPLAT_MATERIAL_NAME)
    mat["polysense_version"] = _VERSION
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    nodes, links = nt.nodes, nt.links

    def math(op, a=None, b=None):
        node = nodes.new("ShaderNodeMath")
        node.operation = op
        for i, x in enumerate((a, b)):
            if x is None:
                continue
            if isinstance(x, (int, float)):
                node.inputs[i].default_value = float(x)
            else:
                links.new(x, node.inputs[i])
        return node.outputs["Value"]

    def vmath(op, a, b=None, out="Vector"):
        node = nodes.new("ShaderNodeVectorMath")
        node.operation = op
        links.new(a, node.inputs[0])
        if b is not None:
            links.new(b, node.inputs[1])
        return node.outputs[out]

    coords = nodes.new("ShaderNodeTexCoord")  # Object: the instance's unit-Gaussian frame (sigma units)
    geometry = nodes.new("ShaderNodeNewGeometry")
    to_object = nodes.new("ShaderNodeVectorTransform")
    to_object.vector_type, to_object.convert_from, to_object.convert_to = "VECTOR", "WORLD", "OBJECT"
    links.new(geometry.outputs["Incoming"], to_object.inputs["Vector"])
    o = coords.outputs["Object"]
    v = vmath("NORMALIZE", to_object.outputs["Vector"])
    along = vmath("DOT_PRODUCT", o, v, out="Value")
    d2 = math("SUBTRACT", vmath("DOT_PRODUCT", o, o, out="Value"), math("MULTIPLY", along, along))
    falloff = math("EXPONENT", math("MULTIPLY", d2, -0.5))
    color = nodes.new("ShaderNodeAttribute")
    color.attribute_type, color.attribute_name = "INSTANCER", "gs_color"
    alpha = math("MINIMUM", math("MULTIPLY", color.outputs["Alpha"], falloff), 0.99)
    alpha = math("MULTIPLY", alpha, math("SUBTRACT", 1.0, geometry.outputs["Backfacing"]))
    viewer = nodes.new("ShaderNodeAttribute")  # scene property: 1 emits the stored values as they are
    viewer.attribute_type, viewer.attribute_name = "VIEW_LAYER", VIEWER_BLEND_PROP
    linear = _srgb_to_linear(nt, color.outputs["Color"])
    emitted = nodes.new("ShaderNodeVectorMath")
    emitted.operation = "MULTIPLY_ADD"  # linear + viewer * (stored - linear)
    links.new(vmath("SUBTRACT", color.outputs["Vector"], linear), emitted.inputs[0])
    links.new(viewer.outputs["Fac"], emitted.inputs[1])
    links.new(linear, emitted.inputs[2])
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = 1.0
    links.new(emitted.outputs["Vector"], emission.inputs["Color"])
    transparent = nodes.new("ShaderNodeBsdfTransparent")
    mix = nodes.new("ShaderNodeMixShader")
    out = nodes.new("ShaderNodeOutputMaterial")
    links.new(alpha, mix.inputs["Fac"])
    links.new(transparent.outputs["BSDF"], mix.inputs[1])
    links.new(emission.outputs["Emission"], mix.inputs[2])
    links.new(mix.outputs["Shader"], out.inputs["Surface"])
    for i, node in enumerate(nodes):
        node.location = (160 * (i % 8) - 800, -180 * (i // 8))
    out.location = (600, 0)
    if hasattr(mat, "surface_render_method"):  # EEVEE (4.2+)
        mat.surface_render_method = "DITHERED"
    if hasattr(mat, "blend_method"):
        mat.blend_method = "HASHED"
    return mat


def splat_render_settings(
    scene, transparent_bounces: int = SPLAT_TRANSPARENT_BOUNCES, viewer_blend: bool | None = None
) -> None:
    """Raise (never lower) the scene's Cycles transparent bounces so overlapping splats are not cut off (a
    ray that runs out of them ends black), and keep Russian roulette off them (it ends faint paths at random:
    noise where splats overlap).

    ``viewer_blend`` True: blend as a 3DGS viewer does, in display values: the splats emit their stored
    colours unconverted and the view transform becomes Raw, so the image is the viewer's (measured in
    docs/bench_addon.md), and everything else in the scene is shown unconverted too. False: linear
    emission, the Standard view (opaque splats show their stored colour, overlaps blend in linear light).
    None leaves both as they are."""
    cycles = getattr(scene, "cycles", None)
    if cycles is not None:
        cycles.transparent_max_bounces = max(cycles.transparent_max_bounces, transparent_bounces)
        cycles.min_transparent_bounces = max(cycles.min_transparent_bounces, transparent_bounces)
    if viewer_blend is not None:
        scene[VIEWER_BLEND_PROP] = 1.0 if viewer_blend else 0.0
        scene.view_settings.view_transform = "Raw" if viewer_blend else "Standard"


def gaussian_node_group():
    """The shared Geometry Nodes group (created once per blend file)."""
    import bpy

    ng = bpy.data.node_groups.get(NODE_GROUP_NAME)
    if ng is not None and ng.get("polysense_version") == _VERSION:
        return ng
    if ng is None:
        ng = bpy.data.node_groups.new(NODE_GROUP_NAME, "GeometryNodeTree")
    ng["polysense_version"] = _VERSION
    ng.nodes.clear()
    ng.interface.clear()
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    points_only = ng.interface.new_socket("Points Only", in_out="INPUT", socket_type="NodeSocketBool")
    points_only.default_value = False
    sigma = ng.interface.new_socket("Sigma Scale", in_out="INPUT", socket_type="NodeSocketFloat")
    sigma.default_value, sigma.min_value = DEFAULT_SIGMA_SCALE, 0.0
    splats = ng.interface.new_socket("Splats", in_out="INPUT", socket_type="NodeSocketBool")
    splats.default_value = False
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = ng.nodes, ng.links
    material = gaussian_material()

    gin = nodes.new("NodeGroupInput")
    gout = nodes.new("NodeGroupOutput")
    rot = nodes.new("GeometryNodeInputNamedAttribute")
    rot.data_type = "QUATERNION"
    rot.inputs["Name"].default_value = "gs_rotation"
    scale = nodes.new("GeometryNodeInputNamedAttribute")
    scale.data_type = "FLOAT_VECTOR"
    scale.inputs["Name"].default_value = "gs_scale"
    scaled = nodes.new("ShaderNodeVectorMath")
    scaled.operation = "SCALE"
    # ellipsoid branch
    sphere = nodes.new("GeometryNodeMeshIcoSphere")
    sphere.inputs["Radius"].default_value = 1.0
    sphere.inputs["Subdivisions"].default_value = 1
    smooth = nodes.new("GeometryNodeSetShadeSmooth")
    sphere_mat = nodes.new("GeometryNodeSetMaterial")
    sphere_mat.inputs["Material"].default_value = material
    instance = nodes.new("GeometryNodeInstanceOnPoints")
    # point branch
    mean_sigma = nodes.new("ShaderNodeVectorMath")
    mean_sigma.operation = "DOT_PRODUCT"
    mean_sigma.inputs[1].default_value = (1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0)
    radius = nodes.new("ShaderNodeMath")
    radius.operation = "MULTIPLY"
    to_points = nodes.new("GeometryNodeMeshToPoints")
    points_mat = nodes.new("GeometryNodeSetMaterial")
    points_mat.inputs["Material"].default_value = material
    switch = nodes.new("GeometryNodeSwitch")
    switch.input_type = "GEOMETRY"
    # splat branch: instances in sigma units (scale = gs_scale), the splat material
    splat_sphere = nodes.new("GeometryNodeMeshIcoSphere")
    splat_sphere.inputs["Radius"].default_value = SPLAT_EXTENT_SIGMAS
    splat_sphere.inputs["Subdivisions"].default_value = SPLAT_SUBDIVISIONS
    splat_mat = nodes.new("GeometryNodeSetMaterial")
    splat_mat.inputs["Material"].default_value = splat_material()
    splat_instance = nodes.new("GeometryNodeInstanceOnPoints")
    splat_switch = nodes.new("GeometryNodeSwitch")
    splat_switch.input_type = "GEOMETRY"

    links.new(scale.outputs["Attribute"], scaled.inputs[0])
    links.new(gin.outputs["Sigma Scale"], scaled.inputs["Scale"])
    links.new(sphere.outputs["Mesh"], smooth.inputs["Geometry"])
    links.new(smooth.outputs["Geometry"], sphere_mat.inputs["Geometry"])
    links.new(gin.outputs["Geometry"], instance.inputs["Points"])
    links.new(sphere_mat.outputs["Geometry"], instance.inputs["Instance"])
    links.new(rot.outputs["Attribute"], instance.inputs["Rotation"])
    links.new(scaled.outputs["Vector"], instance.inputs["Scale"])
    links.new(scale.outputs["Attribute"], mean_sigma.inputs[0])
    links.new(mean_sigma.outputs["Value"], radius.inputs[0])
    links.new(gin.outputs["Sigma Scale"], radius.inputs[1])
    links.new(gin.outputs["Geometry"], to_points.inputs["Mesh"])
    links.new(radius.outputs["Value"], to_points.inputs["Radius"])
    links.new(to_points.outputs["Points"], points_mat.inputs["Geometry"])
    links.new(gin.outputs["Points Only"], switch.inputs["Switch"])
    links.new(instance.outputs["Instances"], switch.inputs["False"])
    links.new(points_mat.outputs["Geometry"], switch.inputs["True"])
    links.new(splat_sphere.outputs["Mesh"], splat_mat.inputs["Geometry"])
    links.new(gin.outputs["Geometry"], splat_instance.inputs["Points"])
    links.new(splat_mat.outputs["Geometry"], splat_instance.inputs["Instance"])
    links.new(rot.outputs["Attribute"], splat_instance.inputs["Rotation"])
    links.new(scale.outputs["Attribute"], splat_instance.inputs["Scale"])
    links.new(gin.outputs["Splats"], splat_switch.inputs["Switch"])
    links.new(switch.outputs["Output"], splat_switch.inputs["False"])
    links.new(splat_instance.outputs["Instances"], splat_switch.inputs["True"])
    links.new(splat_switch.outputs["Output"], gout.inputs["Geometry"])
    layout_x = {gin: -800, rot: -600, scale: -600, scaled: -400, sphere: -600, smooth: -400, sphere_mat: -200,
                instance: 0, mean_sigma: -400, radius: -200, to_points: 0, points_mat: 200, switch: 400, gout: 800,
                splat_sphere: -400, splat_mat: -200, splat_instance: 0, splat_switch: 600}  # fmt: skip
    for node, x in layout_x.items():
        node.location = (x, -300 if node in (splat_sphere, splat_mat, splat_instance) else 0)
    return ng


def _socket_identifier(ng, name: str) -> str:
    for item in ng.interface.items_tree:
        if getattr(item, "in_out", None) == "INPUT" and item.name == name:
            return item.identifier
    raise KeyError(f"gaussian_display: node group has no input {name!r}")


def add_display_modifier(
    obj, points_only: bool = False, sigma_scale: float = DEFAULT_SIGMA_SCALE, splats: bool = False
):
    """Add (or update) the Gaussian display modifier on ``obj`` and give the object the material."""
    ng = gaussian_node_group()
    mod = obj.modifiers.get(MODIFIER_NAME) or obj.modifiers.new(MODIFIER_NAME, "NODES")
    mod.node_group = ng
    set_display(obj, points_only=points_only, sigma_scale=sigma_scale, splats=splats)
    return mod


def set_display(
    obj, points_only: bool | None = None, sigma_scale: float | None = None, splats: bool | None = None
) -> None:
    """Switch an object's display mode / ellipsoid size (``splats`` over the other two modes)."""
    mod = obj.modifiers[MODIFIER_NAME]
    if points_only is not None:
        mod[_socket_identifier(mod.node_group, "Points Only")] = bool(points_only)
    if sigma_scale is not None:
        mod[_socket_identifier(mod.node_group, "Sigma Scale")] = float(sigma_scale)
    if splats is not None:
        mod[_socket_identifier(mod.node_group, "Splats")] = bool(splats)
    obj.data.update()
