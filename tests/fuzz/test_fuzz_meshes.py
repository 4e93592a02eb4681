"""Fuzz the mesh sources (generator.sources.load_file_asset: GLB / OBJ + MTL + texture / PLY / STL; FBX in
test_fuzz_fbx.py): what ``polysense generate --source FILE`` reads.

Seeds: a small textured sphere written by the generator's ground-truth writer (mesh.ply, mesh.glb) and by
trimesh's exporters (OBJ + MTL + PNG, binary and ASCII STL, ASCII PLY), plus the real assets of
``POLYSENSE_REAL_ASSETS`` when set. Mutations: NaN / inf / 1e309 vertex coordinates, degenerate, zero-area and
out-of-range faces, deleted and duplicated lines, element and triangle counts of 10^7 and 2^31 in a few hundred
bytes, glTF JSON edits (accessor counts, component types, buffer lengths, images), a missing or corrupt
MTL / texture, non-UTF-8 file names, then byte-level edits. A result must be a normalized asset (largest
side 1, centred), finite everywhere (vertices, UVs, colours, material factors), with faces in range.
"""

from __future__ import annotations

import json
import re
import struct

import numpy as np
import pytest
from fuzz_seeds import mesh_files, real_mesh_files
from fuzz_support import (
    NAME_KINDS,
    ContractViolation,
    assert_finite,
    fresh_folder,
    fuzz_settings,
    mutated_bytes,
    mutated_json,
    odd_name,
    run_reader,
    scratch_dir,
)
from hypothesis import given
from hypothesis import strategies as st

from polysense.generator.asset import MATERIAL_CATEGORIES, ObjectAsset
from polysense.generator.sources import load_file_asset

pytestmark = pytest.mark.slow  # the quick form is a few seconds to a minute: make test runs it, test-quick not
WORK = scratch_dir("mesh")
ODD_NUMBERS = ("nan", "inf", "-inf", "1e309", "-1e309", "3e38", "1e-320", "-0", "0", "99999999", "-5", "1.5.5", "")
COUNTS = (0, 1, 43, 81, 10**7, 2**31, 2**32 - 1)


def _text_edit(draw, text: str) -> str:
    lines = text.split("\n")
    for _ in range(draw(st.integers(1, 3))):
        k = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(("number", "number", "degenerate", "delete", "duplicate", "cut")))
        words = lines[k].split(" ")
        if op == "number" and len(words) > 1:
            words[draw(st.integers(1, len(words) - 1))] = draw(st.sampled_from(ODD_NUMBERS))
            lines[k] = " ".join(words)
        elif op == "degenerate" and len(words) >= 4 and words[0] in ("f", "3"):
            lines[k] = " ".join([words[0]] + [words[1]] * (len(words) - 1))
        elif op == "delete":
            del lines[k]
        elif op == "duplicate":
            lines.insert(k, lines[k])
        elif op == "cut":
            lines = lines[:k]
            break
    return "\n".join(lines)


def _ply_edit(draw, data: bytes) -> bytes:
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode("ascii").split("\n")
    body = bytearray(data[end:])
    for _ in range(draw(st.integers(1, 2))):
        op = draw(st.sampled_from(("count", "type", "nan")))
        if op == "count":
            ks = [i for i, ln in enumerate(lines) if ln.startswith("element")]
            k = draw(st.sampled_from(ks))
            lines[k] = " ".join(lines[k].split()[:2] + [str(draw(st.sampled_from(COUNTS)))])
        elif op == "type":
            ks = [i for i, ln in enumerate(lines) if ln.startswith("property")]
            k = draw(st.sampled_from(ks))
            lines[k] = draw(st.sampled_from(("property double x", "property uchar y", "property list uint int vertex_indices",
                                             "property list uchar float vertex_indices", "property int z")))  # fmt: skip
        elif len(body) >= 12:
            pos = 4 * draw(st.integers(0, len(body) // 4 - 1))
            body[pos : pos + 4] = np.float32(draw(st.sampled_from((np.nan, np.inf, -np.inf, 3e38)))).tobytes()
    return "\n".join(lines).encode("ascii") + bytes(body)


def _stl_edit(draw, data: bytes) -> bytes:
    out = bytearray(data)
    if draw(st.booleans()):
        out[80:84] = struct.pack("<I", draw(st.sampled_from(COUNTS)))
    else:
        tri = draw(st.integers(0, (len(data) - 84) // 50 - 1))
        pos = 84 + 50 * tri + 12 + 4 * draw(st.integers(0, 8))  # a vertex coordinate (after the normal)
        out[pos : pos + 4] = np.float32(draw(st.sampled_from((np.nan, np.inf, -np.inf, 3e38)))).tobytes()
    return bytes(out)


def _glb_edit(draw, data: bytes) -> bytes:
    (json_len,) = struct.unpack_from("<I", data, 12)
    doc = json.loads(data[20 : 20 + json_len])
    rest = data[20 + json_len :]
    if draw(st.booleans()):
        acc = doc["accessors"][draw(st.integers(0, len(doc["accessors"]) - 1))]
        key = draw(st.sampled_from(("count", "componentType", "type", "byteOffset", "min", "max")))
        acc[key] = draw(st.sampled_from({"count": COUNTS, "componentType": (5120, 5121, 5123, 5125, 5126, 1, 9999),
                                         "type": ("SCALAR", "VEC2", "VEC4", "MAT4", "X"),
                                         "byteOffset": (0, 3, 2**31, -4),
                                         "min": ([float("nan")] * 3, [], "x"),
                                         "max": ([float("inf")] * 3, [0], None)}[key]))  # fmt: skip
    else:
        doc = draw(mutated_json(doc, max_ops=2))
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + rest
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


@st.composite
def mesh_cases(draw):
    """(main file name, {file name: bytes}) of one case."""
    seeds = mesh_files()
    real = real_mesh_files()
    choices = ["mesh.ply", "mesh.glb", "mesh.obj", "mesh.stl", "mesh_ascii.stl", "mesh_ascii.ply"]
    choices += [f"real:{k}" for k in real]
    which = draw(st.sampled_from(choices))
    if which.startswith("real:"):
        name, data, companions = real[which[5:]]
    else:
        name, data = which, seeds[which]
        companions = (
            {k: v for k, v in seeds.items() if k in ("material.mtl", "material_0.png")} if name == "mesh.obj" else {}
        )
    structured = draw(st.sampled_from(("none", "format", "format", "companion")))
    if structured == "format":
        if name.endswith((".obj", ".stl")) and not data[:80].strip().startswith(b"solid") and name.endswith(".stl"):
            data = _stl_edit(draw, data)
        elif name.endswith((".obj", "_ascii.stl", "_ascii.ply")) or data[:5] == b"solid":
            data = _text_edit(draw, data.decode("utf-8", "replace")).encode()
        elif name.endswith(".ply") and b"format ascii" not in data[:200]:
            data = _ply_edit(draw, data)
        elif name.endswith(".ply"):
            data = _text_edit(draw, data.decode("latin-1")).encode("latin-1")
        elif name.endswith(".glb"):
            data = _glb_edit(draw, data)
    elif structured == "companion" and companions:
        key = draw(st.sampled_from(sorted(companions)))
        companions = dict(companions)
        if draw(st.booleans()):
            del companions[key]
        else:
            companions[key] = draw(mutated_bytes(companions[key], hot=64, max_ops=3))
    hot = min(len(data), 400)
    mutated = draw(mutated_bytes(data, hot=hot, max_ops=draw(st.sampled_from((0, 0, 1, 3)))))
    stem = odd_name("mesh", "", draw(NAME_KINDS)) if not companions else name.rsplit(".", 1)[0]
    main = stem + "." + name.rsplit(".", 1)[1]
    return main, {main: mutated, **companions}, structured == "none" and mutated == data


def validate(asset: ObjectAsset) -> None:
    if not asset.parts:
        raise ContractViolation("an asset with no parts")
    allv = []
    for i, p in enumerate(asset.parts):
        v, f = p.vertices_world, p.faces
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or f.dtype.kind != "i" or not len(f):
            raise ContractViolation(f"part {i}: vertices {v.shape}, faces {f.shape} {f.dtype}")
        assert_finite(f"part {i} vertices", v)
        if f.min() < 0 or f.max() >= len(v):
            raise ContractViolation(f"part {i}: face index out of range")
        if p.uv is not None:
            if p.uv.shape != (len(v), 2):
                raise ContractViolation(f"part {i}: uv {p.uv.shape} for {len(v)} vertices")
            assert_finite(f"part {i} uv", p.uv)
        if p.vertex_colors_rgb is not None:
            assert_finite(f"part {i} vertex colours", p.vertex_colors_rgb)
        m = p.material
        assert m.category in MATERIAL_CATEGORIES
        assert_finite(f"part {i} material", [*m.base_color_rgb, m.roughness, m.metallic, m.ior, m.transmission])
        if m.texture_rgb is not None and (m.texture_rgb.dtype != np.uint8 or m.texture_rgb.ndim != 3):
            raise ContractViolation(f"part {i}: texture {m.texture_rgb.dtype} {m.texture_rgb.shape}")
        allv.append(v)
    v = np.concatenate(allv)
    extent = v.max(0) - v.min(0)
    if not np.isclose(extent.max(), 1.0, atol=1e-6) or np.abs(v.max(0) + v.min(0)).max() > 1e-6:
        raise ContractViolation(f"not normalized: extent {extent}, centre {(v.max(0) + v.min(0)) / 2}")
    assert_finite("world_from_source", asset.world_from_source)


@fuzz_settings(quick=300, long=15000)
@given(case=mesh_cases(), folder_kind=NAME_KINDS)
def test_load_file_asset(case, folder_kind):
    main, files, valid = case
    folder = fresh_folder(WORK / "case", odd_name("folder", "", folder_kind))
    for name, data in files.items():
        (folder / name).write_bytes(data)
    path = folder / main
    run_reader(lambda: load_file_asset(path), [path], validate, valid_input=valid)


def test_seed_files_load():
    """Every unmutated seed is read (the mutations start from files the reader accepts)."""
    folder = WORK / "seeds"
    folder.mkdir(exist_ok=True)
    for name, data in mesh_files().items():
        (folder / name).write_bytes(data)
    for name in ("mesh.ply", "mesh.glb", "mesh.obj", "mesh.stl", "mesh_ascii.stl", "mesh_ascii.ply"):
        validate(load_file_asset(folder / name))
    assert re.match(r"^solid", mesh_files()["mesh_ascii.stl"].decode())
