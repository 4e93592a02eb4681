"""3DGS PLY data <-> a Blender mesh object of loose vertices with per-point attributes (numpy foreach_set).

The mesh holds the Gaussians in the *file's* frame (for polysense output: the reference camera's OpenCV frame);
the object's (or its parent's) transform maps that frame into Blender, so export writes the local
coordinates back unchanged and every raw value round-trips bit-exactly.

Attributes on the POINT domain:

* raw fields, named as the PLY properties (``f_dc_0``, ``f_rest_17``, ``opacity``, ``scale_0``, ``rot_0``,
  ``nx`` ..., plus extras), so objects from Blender's native ``wm.ply_import`` export too. float32 -> FLOAT;
  integer types up to 32 bits -> INT (``uint`` bit-cast); ``double`` -> INT32_2D holding its 8 bytes.
  ``x y z`` go into ``position`` (and also raw when not float32).
* display fields (activated, local frame): ``gs_color`` (FLOAT_COLOR: RGB clipped to [0, 1], alpha =
  opacity), ``gs_opacity`` (FLOAT), ``gs_scale`` (FLOAT_VECTOR, sigma), ``gs_rotation`` (QUATERNION, wxyz).

The file's property layout is kept as JSON in the object's ``polysense_ply_layout`` custom property.
"""

from __future__ import annotations

import json

import numpy as np

from polysense.core import gaussian_ply as gp

LAYOUT_PROP = "polysense_ply_layout"
COMMENTS_PROP = "polysense_ply_comments"
DISPLAY_ATTRIBUTES = ("gs_color", "gs_opacity", "gs_scale", "gs_rotation")
_POSITION = ("x", "y", "z")


# --- pure encoding (no bpy) ---------------------------------------------------------------------


def attribute_type_for(code: str) -> str:
    """Blender attribute type storing a PLY property of numpy dtype ``code`` losslessly."""
    dt = np.dtype(code)
    if dt.kind == "f" and dt.itemsize == 4:
        return "FLOAT"
    if dt.kind in "iu" and dt.itemsize <= 4:
        return "INT"
    if dt.itemsize == 8:
        return "INT32_2D"
    raise ValueError(f"gaussian_object: no lossless attribute type for PLY dtype {code!r}")


def encode_column(values: np.ndarray, code: str) -> np.ndarray:
    """[N] column -> the flat buffer for ``foreach_set`` of its attribute type (bit-preserving)."""
    dt = np.dtype(code).newbyteorder("=")
    arr = np.ascontiguousarray(values, dtype=dt)
    kind = attribute_type_for(code)
    if kind == "FLOAT":
        return arr
    if kind == "INT":
        return arr.view(np.int32) if dt.itemsize == 4 else arr.astype(np.int32)
    return arr.view(np.int32)  # [2N] for INT32_2D


def decode_column(buffer: np.ndarray, code: str) -> np.ndarray:
    """Inverse of :func:`encode_column`: flat attribute buffer -> [N] column of dtype ``code``."""
    dt = np.dtype(code).newbyteorder("=")
    kind = attribute_type_for(code)
    if kind == "FLOAT":
        return buffer.astype(np.float32, copy=False)
    if kind == "INT":
        return buffer.view(dt) if dt.itemsize == 4 else buffer.astype(dt)
    return np.ascontiguousarray(buffer, dtype=np.int32).view(dt)


def display_fields(data: gp.GaussianPlyData) -> dict[str, np.ndarray]:
    """Activated display attributes as flat float32 buffers, keyed by attribute name."""
    opacity = data.opacities()
    rgba = np.empty((len(data), 4), np.float32)
    rgba[:, :3] = np.clip(data.colors_rgb(), 0.0, 1.0)
    rgba[:, 3] = opacity
    return {
        "gs_color": rgba.ravel(),
        "gs_opacity": opacity,
        "gs_scale": data.scales().ravel(),
        "gs_rotation": data.quats_wxyz().ravel(),
    }


# --- bpy adapter ----------------------------------------------------------------------------------

_DISPLAY_TYPES = {"gs_color": ("FLOAT_COLOR", "color"), "gs_opacity": ("FLOAT", "value"),
                  "gs_scale": ("FLOAT_VECTOR", "vector"), "gs_rotation": ("QUATERNION", "value")}  # fmt: skip


def _new_attribute(mesh, name: str, kind: str, buffer: np.ndarray) -> None:
    if name in mesh.attributes:
        raise ValueError(f"gaussian_object: attribute name {name!r} clashes with a Blender attribute")
    attr = mesh.attributes.new(name, kind, "POINT")
    attr.data.foreach_set("vector" if kind == "FLOAT_VECTOR" else "color" if kind == "FLOAT_COLOR" else "value",
                          buffer)  # fmt: skip


def build_gaussian_mesh(data: gp.GaussianPlyData, name: str):
    """A new ``bpy.types.Mesh`` of N loose vertices carrying raw and display attributes."""
    import bpy

    layout = data.layout()
    mesh = bpy.data.meshes.new(name)
    try:
        n = len(data)
        mesh.vertices.add(n)
        positions = np.ascontiguousarray(data.positions, dtype=np.float32)
        if n:  # a mesh without vertices has no position attribute (a PLY may hold 0 Gaussians)
            mesh.attributes["position"].data.foreach_set("vector", positions.ravel())
        cols = data.columns()
        for prop, code in layout:
            if prop in _POSITION and np.dtype(code).str[1:] == "f4":
                continue
            _new_attribute(mesh, prop, attribute_type_for(code), encode_column(cols[prop], code))
        for attr_name, buffer in display_fields(data).items():
            if attr_name in mesh.attributes:  # a file property with our display name: keep the file's value
                continue
            _new_attribute(mesh, attr_name, _DISPLAY_TYPES[attr_name][0], buffer)
        mesh.update()
    except BaseException:
        bpy.data.meshes.remove(mesh)
        raise
    return mesh


def build_gaussian_object(data: gp.GaussianPlyData, name: str, display_mode: str = "AUTO"):
    """A new, unlinked object holding ``data`` with the Gaussian display modifier (see gaussian_display)."""
    import bpy

    from . import gaussian_display

    mesh = build_gaussian_mesh(data, name)
    obj = bpy.data.objects.new(name, mesh)
    obj[LAYOUT_PROP] = json.dumps([list(p) for p in data.layout()])
    obj[COMMENTS_PROP] = json.dumps(list(data.comments))
    gaussian_display.add_display_modifier(
        obj,
        points_only=gaussian_display.points_only_for(display_mode, len(data)),
        splats=gaussian_display.splats_for(display_mode),
    )
    return obj


def _read_attribute(mesh, name: str, n: int) -> np.ndarray:
    attr = mesh.attributes[name]
    kind = attr.data_type
    if kind == "FLOAT":
        buf = np.empty(n, np.float32)
        attr.data.foreach_get("value", buf)
    elif kind == "INT":
        buf = np.empty(n, np.int32)
        attr.data.foreach_get("value", buf)
    elif kind == "INT32_2D":
        buf = np.empty(2 * n, np.int32)
        attr.data.foreach_get("value", buf)
    elif kind == "INT8":
        buf = np.empty(n, np.int32)
        attr.data.foreach_get("value", buf)
    else:
        raise ValueError(f"attribute {name!r} has type {kind}, not a raw PLY property")
    return buf


def gaussian_data_from_object(obj) -> gp.GaussianPlyData:
    """Read an object's raw attributes back into :class:`GaussianPlyData` (local coordinates).

    Works for objects from this add-on (layout from ``polysense_ply_layout``) and from Blender's native
    ``wm.ply_import`` (canonical layout from the attribute names). Without raw attributes it falls back to
    the display attributes (``gs_*``) converted to pre-activation values.
    """
    if obj is None or obj.type != "MESH":
        raise ValueError(f"3DGS export: {getattr(obj, 'name', None)!r} is not a mesh object")
    mesh = obj.data
    n = len(mesh.vertices)
    positions = np.empty(3 * n, np.float32)
    if n:  # no position attribute without vertices
        mesh.attributes["position"].data.foreach_get("vector", positions)
    positions = positions.reshape(n, 3)
    names = set(mesh.attributes.keys())
    if LAYOUT_PROP in obj:
        layout = tuple((str(a), str(b)) for a, b in json.loads(obj[LAYOUT_PROP]))
    else:
        rest = sorted((k for k in names if k.startswith("f_rest_")), key=lambda s: (len(s), s))
        props = ["x", "y", "z"] + [k for k in ("nx", "ny", "nz") if k in names] + ["f_dc_0", "f_dc_1", "f_dc_2"]
        props += rest + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
        layout = tuple((p, "<f4") for p in props)
    required = [p for p, _ in layout if p not in _POSITION]
    if not all(p in names for p in required):
        if all(a in names for a in DISPLAY_ATTRIBUTES):
            return _from_display_attributes(mesh, positions)
        missing = sorted(p for p in required if p not in names)
        raise ValueError(f"3DGS export: object {obj.name!r} lacks the attributes {missing[:8]}")
    cols: dict[str, np.ndarray] = {}
    for prop, code in layout:
        if prop in _POSITION and prop not in names:
            cols[prop] = positions[:, _POSITION.index(prop)]
        else:
            cols[prop] = decode_column(_read_attribute(mesh, prop, n), code)
    comments = tuple(json.loads(obj[COMMENTS_PROP])) if COMMENTS_PROP in obj else ()
    return _data_from_columns(cols, layout, comments, obj.name)


def _data_from_columns(cols: dict[str, np.ndarray], layout, comments, name: str) -> gp.GaussianPlyData:
    def stack(keys):  # [N, k] view of a column-major block: columns stay contiguous for writing
        return np.stack([cols[k] for k in keys], axis=0).T

    n_rest = sum(1 for p, _ in layout if p.startswith("f_rest_"))
    if n_rest not in gp.SH_DEGREE_FOR_F_REST_COUNT:
        raise ValueError(f"3DGS export: object {name!r} has {n_rest} f_rest attributes (expected 0, 9, 24, 45)")
    k = n_rest // 3
    n = len(cols["x"])
    f_rest = (np.stack([cols[f"f_rest_{i}"] for i in range(n_rest)], axis=0).reshape(3, k, n).transpose(2, 0, 1)
              if k else np.zeros((n, 3, 0), np.float32))  # fmt: skip
    known = {"x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
             "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"} | {f"f_rest_{i}" for i in range(n_rest)}  # fmt: skip
    has_normals = all(k in cols for k in ("nx", "ny", "nz"))
    return gp.GaussianPlyData(
        positions=stack(["x", "y", "z"]),
        f_dc=stack(["f_dc_0", "f_dc_1", "f_dc_2"]),
        f_rest=f_rest,
        opacity_logit=cols["opacity"],
        log_scales=stack(["scale_0", "scale_1", "scale_2"]),
        rot_raw=stack(["rot_0", "rot_1", "rot_2", "rot_3"]),
        normals=stack(["nx", "ny", "nz"]) if has_normals else None,
        extra={p: cols[p] for p, _ in layout if p not in known},
        property_layout=tuple(layout),
        comments=tuple(comments),
    )


def _from_display_attributes(mesh, positions: np.ndarray) -> gp.GaussianPlyData:
    n = positions.shape[0]

    def get(name, width, key):
        buf = np.empty(n * width, np.float32)
        mesh.attributes[name].data.foreach_get(key, buf)
        return buf.reshape(n, width) if width > 1 else buf

    rgba = get("gs_color", 4, "color")
    return gp.gaussian_ply_data_from_activated(
        positions, get("gs_scale", 3, "vector"), get("gs_rotation", 4, "value"),
        get("gs_opacity", 1, "value"), rgba[:, :3],
    )  # fmt: skip
