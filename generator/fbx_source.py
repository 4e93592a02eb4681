"""FBX loading through Blender's importer (``bpy.ops.import_scene.fbx``): triangles + material info per part.

The importer applies the file's axis/unit conversion and node transforms; the vertices returned are in the
world frame of the Blender scene after import (Z up, the FBX's own up axis converted by the importer), so
``frames.SOURCE_UP_AXIS[".fbx"] == "Z"`` needs no further rotation. Modifiers are applied through the
evaluated depsgraph and polygons are triangulated with Blender's loop triangles.

Calling :func:`load_fbx_parts` resets the bpy state (factory settings, empty scene): run it before, not
while, a Cycles scene is set up in the same process.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from polysense.core import image_io
from polysense.core.errors import InputError


def _principled_info(material: Any) -> dict:
    """base_color (linear RGB), roughness, metallic, texture path (or None) of a Blender material."""
    info: dict = {
        "name": material.name if material else "",
        "base_color": [0.8, 0.8, 0.8],
        "roughness": 0.5,
        "metallic": 0.0,
        "texture": None,
    }
    if material is None:
        return info
    info["base_color"] = [float(c) for c in material.diffuse_color[:3]]
    if material.node_tree is None:
        return info
    bsdf = next((n for n in material.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
    if bsdf is None:
        return info
    info["base_color"] = [float(c) for c in bsdf.inputs["Base Color"].default_value[:3]]
    info["roughness"] = float(bsdf.inputs["Roughness"].default_value)
    info["metallic"] = float(bsdf.inputs["Metallic"].default_value)
    for link in bsdf.inputs["Base Color"].links:
        node = link.from_node
        if node.type == "TEX_IMAGE" and node.image is not None:
            import bpy

            info["texture"] = (
                str(Path(bpy.path.abspath(node.image.filepath)).resolve()) if node.image.filepath else None
            )
            info["texture_rgb"], problem = _image_pixels(node.image)
            if problem:
                info["warning"] = f"base colour texture {node.image.name!r} {problem}: flat colour used"
    return info


def _image_pixels(image: Any) -> tuple[np.ndarray | None, str]:
    """A Blender image (embedded in the FBX, or found beside it) as sRGB uint8 [H,W,3], row 0 = top (v = 1);
    or (None, what is wrong) when it has no pixels (a missing or unreadable file)."""
    try:
        w, h = (int(x) for x in image.size)  # loads the image; (0, 0) when Blender could not
        if w == 0 or h == 0:
            return None, "has no pixels (missing or unreadable)"
        px = np.empty(w * h * image.channels, np.float32)
        image.pixels.foreach_get(px)
    except (RuntimeError, ValueError) as exc:
        return None, f"does not load ({exc})"
    rgb = px.reshape(h, w, image.channels)[::-1, :, :3]
    if rgb.shape[2] == 1:
        rgb = np.repeat(rgb, 3, axis=2)
    if image.is_float:  # float images hold linear values; byte images the stored (sRGB) bytes
        rgb = image_io.linear_to_srgb(rgb, np.float64)
    return np.ascontiguousarray(np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)), ""


_FBX_MAGIC = b"Kaydara FBX Binary  \x00\x1a\x00"
_FBX_SCALAR_SIZES = {b"Z": 1, b"B": 1, b"C": 1, b"Y": 2, b"I": 4, b"F": 4, b"D": 8, b"L": 8}
_FBX_ARRAY_STRIDES = {b"b": 1, b"c": 1, b"i": 4, b"f": 4, b"l": 8, b"d": 8}
#: Largest ratio of decompressed to compressed bytes zlib can produce (~1032:1), with some slack.
_ZLIB_MAX_RATIO = 1100


def check_fbx_structure(path: Path) -> None:
    """Walk a binary FBX's node records the way Blender's parser will, without building anything, and raise
    InputError naming the file when a declared count or length does not fit in the file.

    Blender's parser (io_scene_fbx/parse_fbx.py) allocates ``[None] * property_count`` and a decompression buffer
    of the declared array length before reading them, so a few flipped bytes in a 16 KiB file made it allocate
    tens of GiB. Here: every record ends inside its parent, its properties fit in its property list, every
    string and array fits in the bytes left, and a compressed array declares no more than zlib could expand."""
    import struct

    data = Path(path).read_bytes()
    if not data.startswith(_FBX_MAGIC):
        return  # not a binary FBX: Blender's importer reports ASCII or unknown files itself
    if len(data) < len(_FBX_MAGIC) + 4:
        raise InputError(f"{path}: truncated FBX header")
    (version,) = struct.unpack_from("<I", data, len(_FBX_MAGIC))
    head, width = ("<IIIB", 13) if version < 7500 else ("<QQQB", 25)

    def fail(pos: int, problem: str) -> InputError:
        return InputError(f"{path}: corrupt FBX at byte {pos}: {problem}")

    # (position of the next record, end of the enclosing block, whether this is the top level)
    stack = [(len(_FBX_MAGIC) + 4, len(data), True)]
    while stack:
        pos, block_end, top = stack.pop()
        if pos + width > block_end:
            if top:
                raise fail(pos, "the file ends before the closing null record")
            raise fail(pos, "a nested block ends inside a record header")
        end, n_props, props_len, name_len = struct.unpack_from(head, data, pos)
        if end == 0:  # null record: end of this level
            if not top and data[pos : pos + width] != b"\x00" * width:
                raise fail(pos, "bad null record")
            continue
        props_start = pos + width + name_len
        if not props_start + props_len <= end <= block_end:
            raise fail(pos, f"record ends at {end}, outside its block ({props_start + props_len}..{block_end})")
        if n_props > props_len:
            raise fail(pos, f"{n_props} properties declared in {props_len} bytes")
        q, props_end = props_start, props_start + props_len
        for _ in range(n_props):
            if q >= props_end:
                raise fail(q, "property list shorter than its property count")
            code = data[q : q + 1]
            q += 1
            if code in _FBX_SCALAR_SIZES:
                q += _FBX_SCALAR_SIZES[code]
            elif code in (b"S", b"R"):
                if q + 4 > props_end:
                    raise fail(q, "string length past the property list")
                q += 4 + struct.unpack_from("<I", data, q)[0]
            elif code in _FBX_ARRAY_STRIDES:
                if q + 12 > props_end:
                    raise fail(q, "array header past the property list")
                length, encoding, comp_len = struct.unpack_from("<III", data, q)
                q += 12 + comp_len
                size = length * _FBX_ARRAY_STRIDES[code]
                if (encoding == 0 and size != comp_len) or (encoding == 1 and size > _ZLIB_MAX_RATIO * comp_len + 64):
                    raise fail(q, f"an array of {length} values declared in {comp_len} bytes (encoding {encoding})")
                if encoding not in (0, 1):
                    raise fail(q, f"unknown array encoding {encoding}")
            else:
                raise fail(q - 1, f"unknown property type {code!r}")
            if q > props_end:
                raise fail(q, "a property runs past the property list")
        if q != props_end:
            raise fail(q, "property list length does not match its properties")
        if top:
            stack.append((end, block_end, True))  # the next top-level record follows this one
        if props_end < end:  # nested records, closed by a null record just before ``end``
            if end - props_end < width:
                raise fail(props_end, "nested block too short for its null record")
            if props_end < end - width:
                stack.append((props_end, end - width, False))
            if data[end - width : end] != b"\x00" * width:
                raise fail(end - width, "nested block lacks its null record")
        if not top:
            # siblings: the next record at ``end`` within the same block, until the block is used up
            if end < block_end:
                stack.append((end, block_end, False))


def load_fbx_parts(path: Path) -> list[tuple[np.ndarray, np.ndarray, dict]]:
    """Import ``path`` in a clean scene; one part per (mesh object, material slot) that has triangles.

    Returns ``[(vertices [V,3] float64 world, faces [F,3] int64, info), ...]`` with info keys ``name``,
    ``object``, ``base_color`` (linear RGB), ``roughness``, ``metallic``, ``texture`` (absolute path or None);
    a part whose base colour is an image texture Blender could load (embedded in the FBX or beside it) also
    has ``texture_rgb`` (sRGB uint8 [H,W,3], row 0 = v = 1) and ``uv`` [V,2]; ``warning`` says why a texture
    was not used.
    Raises InputError naming the file when it is missing, unreadable or holds no triangles.
    """
    import bpy

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: FBX file does not exist")
    check_fbx_structure(path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    try:
        result = bpy.ops.import_scene.fbx(filepath=str(path))
    except Exception as exc:  # the importer raises RuntimeError (or worse) on corrupt files
        raise InputError(f"{path}: Blender's FBX importer failed ({exc})") from exc
    if "FINISHED" not in result:
        raise InputError(f"{path}: Blender's FBX importer returned {sorted(result)}")
    depsgraph = bpy.context.evaluated_depsgraph_get()
    parts: list[tuple[np.ndarray, np.ndarray, dict]] = []
    for ob in bpy.context.scene.objects:
        if ob.type != "MESH":
            continue
        ob_eval = ob.evaluated_get(depsgraph)
        me = ob_eval.to_mesh()
        try:
            me.calc_loop_triangles()
            n_v, n_t = len(me.vertices), len(me.loop_triangles)
            if n_v == 0 or n_t == 0:
                continue
            co = np.empty(3 * n_v, np.float64)
            me.vertices.foreach_get("co", co)
            co = co.reshape(-1, 3)
            world_from_local = np.array(ob_eval.matrix_world, dtype=np.float64)
            verts_world = co @ world_from_local[:3, :3].T + world_from_local[:3, 3]
            tris = np.empty(3 * n_t, np.int64)
            me.loop_triangles.foreach_get("vertices", tris)
            tris = tris.reshape(-1, 3)
            if np.linalg.det(world_from_local[:3, :3]) < 0:  # a mirroring node transform flips the winding
                tris = tris[:, ::-1].copy()
            mat_idx = np.empty(n_t, np.int64)
            me.loop_triangles.foreach_get("material_index", mat_idx)
            corner_uv = None  # [T,3,2] per triangle corner, from the active UV layer
            if me.uv_layers.active is not None:
                loops = np.empty(3 * n_t, np.int64)
                me.loop_triangles.foreach_get("loops", loops)
                loop_uv = np.empty(2 * len(me.loops), np.float32)
                me.uv_layers.active.data.foreach_get("uv", loop_uv)
                corner_uv = loop_uv.reshape(-1, 2)[loops].reshape(-1, 3, 2).astype(np.float64)
                if np.linalg.det(world_from_local[:3, :3]) < 0:
                    corner_uv = corner_uv[:, ::-1].copy()
            slots = [s.material for s in ob.material_slots] or [None]
            for m in np.unique(mat_idx):
                sel = tris[mat_idx == m]
                info = _principled_info(slots[int(m)] if int(m) < len(slots) else None)
                info["object"] = ob.name
                if info.get("texture_rgb") is not None and corner_uv is not None:
                    # a vertex per distinct (vertex, uv) pair: UV seams split vertices, as in glTF
                    uv_sel = corner_uv[mat_idx == m].reshape(-1, 2)
                    keys = np.concatenate([sel.reshape(-1, 1).astype(np.float64), uv_sel], axis=1)
                    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
                    info["uv"] = uniq[:, 1:].copy()
                    parts.append(
                        (verts_world[uniq[:, 0].astype(np.int64)], inverse.reshape(-1, 3).astype(np.int64), info)
                    )
                    continue
                info.pop("texture_rgb", None)
                used, inverse = np.unique(sel.ravel(), return_inverse=True)
                parts.append((verts_world[used].copy(), inverse.reshape(-1, 3).astype(np.int64), info))
        finally:
            ob_eval.to_mesh_clear()
    if not parts:
        raise InputError(f"{path}: FBX file contains no mesh triangles")
    return parts
