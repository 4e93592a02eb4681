"""A minimal glTF 2.0 writer for tests: one mesh primitive, one material, images embedded (GLB) or beside
the file (.gltf), so material cases (alpha modes, normal maps, emission, metallic-roughness textures) are
made in the test from a few numbers instead of being downloaded.
"""

from __future__ import annotations

import io
import json
import struct
from pathlib import Path

import numpy as np


def png_bytes(pixels: np.ndarray) -> bytes:
    """uint8 [H,W], [H,W,3] or [H,W,4] (row 0 = top) -> PNG bytes."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(pixels, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def quad(size: float = 1.0, mirror_u: bool = False) -> dict[str, np.ndarray]:
    """A square in the glTF XY plane facing +Z (counter-clockwise seen from +Z), u along +X (or -X when
    ``mirror_u``), v along +Y with glTF's texture origin at the top: uv (0, 0) is the top-left corner."""
    h = size / 2
    pos = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
    if mirror_u:
        uv[:, 0] = 1 - uv[:, 0]
    return {
        "POSITION": pos,
        "NORMAL": np.tile(np.array([[0, 0, 1]], np.float32), (4, 1)),
        "TEXCOORD_0": uv,
        "indices": np.array([0, 1, 2, 0, 2, 3], np.uint32),
    }


def write_gltf(
    path: Path,
    mesh: dict[str, np.ndarray],
    material: dict,
    images: list[np.ndarray | bytes | str] = (),
    extensions_used: tuple[str, ...] = (),
) -> Path:
    """Write ``mesh`` (attribute arrays + ``indices``) with ``material`` (a glTF material JSON object whose
    texture ``index`` i refers to ``images[i]``). ``path`` ending in .glb embeds images; .gltf writes
    pixel arrays as ``<stem>_<i>.png`` beside it; a ``str`` image is written as that URI unchanged (for
    missing-file cases)."""
    path = Path(path)
    glb = path.suffix.lower() == ".glb"
    blob = bytearray()
    views, accessors, attributes = [], [], {}

    def add_view(data: bytes, target: int | None = None) -> int:
        while len(blob) % 4:
            blob.append(0)
        view = {"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        blob.extend(data)
        views.append(view)
        return len(views) - 1

    for name in ("POSITION", "NORMAL", "TEXCOORD_0"):
        if name not in mesh:
            continue
        a = np.ascontiguousarray(mesh[name], np.float32)
        acc = {
            "bufferView": add_view(a.tobytes(), 34962),
            "componentType": 5126,
            "count": len(a),
            "type": {2: "VEC2", 3: "VEC3"}[a.shape[1]],
        }
        if name == "POSITION":
            acc["min"], acc["max"] = a.min(0).tolist(), a.max(0).tolist()
        accessors.append(acc)
        attributes[name] = len(accessors) - 1
    idx = np.ascontiguousarray(mesh["indices"], np.uint32)
    accessors.append(
        {"bufferView": add_view(idx.tobytes(), 34963), "componentType": 5125, "count": len(idx), "type": "SCALAR"}
    )
    gl_images = []
    for i, img in enumerate(images):
        if isinstance(img, str):
            gl_images.append({"uri": img})
        elif glb:
            data = img if isinstance(img, bytes) else png_bytes(img)
            gl_images.append({"bufferView": add_view(data), "mimeType": "image/png"})
        else:
            name = f"{path.stem}_{i}.png"
            (path.parent / name).write_bytes(img if isinstance(img, bytes) else png_bytes(img))
            gl_images.append({"uri": name})
    doc = {
        "asset": {"version": "2.0", "generator": "polysense tests"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": attributes, "indices": len(accessors) - 1, "material": 0}]}],
        "materials": [material],
        "accessors": accessors,
        "bufferViews": views,
    }
    if gl_images:
        doc["images"] = gl_images
        doc["textures"] = [{"source": i} for i in range(len(gl_images))]
        doc["samplers"] = [{}]
    if extensions_used:
        doc["extensionsUsed"] = list(extensions_used)
    while len(blob) % 4:
        blob.append(0)
    if glb:
        doc["buffers"] = [{"byteLength": len(blob)}]
        js = json.dumps(doc).encode()
        js += b" " * (-len(js) % 4)
        body = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(blob), b"BIN\x00") + bytes(blob)
        path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
    else:
        bin_name = f"{path.stem}.bin"
        (path.parent / bin_name).write_bytes(bytes(blob))
        doc["buffers"] = [{"byteLength": len(blob), "uri": bin_name}]
        path.write_text(json.dumps(doc))
    return path
