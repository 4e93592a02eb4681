"""Every failure the fuzz suite found, as a named test with its minimal input (docs/reliability.md lists them).

Each test states what the reader did before its fix; all of them run in plain Python except the add-on's,
which run in one bpy process (bpy_fuzz_driver.py ``regressions``).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from fuzz_seeds import camera_docs, dataset_folder, exr_bytes, gaussian_ply, mesh_files, tiny_checkpoint
from fuzz_support import _CasePeak

from polysense.core import dataset_format, exr_io
from polysense.core import gaussian_ply as gp
from polysense.core.errors import InputError
from polysense.core.image_io import load_image

NON_UTF8 = os.fsdecode(b"caf\xe9-\xff")  # a Latin-1 file name, not valid UTF-8 (surrogate-escaped on Linux)


def _write(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


# --- 3DGS PLY ---------------------------------------------------------------------------------------------


def test_ply_errors_are_input_errors(tmp_path):
    """Every reader error was a bare ValueError: no one exception type for bad files."""
    path = _write(tmp_path / "g.ply", gaussian_ply()[:-10])
    with pytest.raises(InputError, match=r"g.ply: truncated: header declares 6 vertices"):
        gp.read_gaussian_ply(path)


def _with_value(prop: str, value: float) -> bytes:
    seed = gaussian_ply()
    head, body = seed.split(b"end_header\n", 1)
    names = [ln.split()[-1] for ln in head.decode().split("\n") if ln.startswith("property")]
    values = np.frombuffer(body, "<f4").copy().reshape(-1, len(names))
    values[2, names.index(prop)] = value
    return head + b"end_header\n" + values.tobytes()


@pytest.mark.parametrize("prop", ["x", "opacity", "scale_1", "rot_0", "f_dc_2"])
def test_ply_nan_property_is_refused(tmp_path, prop):
    """A NaN in a 3DGS property was returned as read and reached the add-on's display attributes."""
    path = _write(tmp_path / "g.ply", _with_value(prop, np.nan))
    with pytest.raises(InputError, match=rf"g.ply: 1 NaN.* values in properties \['{prop}'\]"):
        gp.read_gaussian_ply(path)


def test_ply_infinite_opacity_logit_still_reads(tmp_path):
    """+-inf opacity logits are exact limits (opacity 1 / 0), not corruption; inf elsewhere is refused."""
    path = _write(tmp_path / "g.ply", _with_value("opacity", np.inf))
    assert gp.read_gaussian_ply(path).opacities()[2] == 1.0
    _write(path, _with_value("scale_0", np.inf))
    with pytest.raises(InputError, match="NaN or infinite"):
        gp.read_gaussian_ply(path)


# --- images ------------------------------------------------------------------------------------------------


def _png_declaring(width: int, height: int) -> bytes:
    ihdr = b"IHDR" + struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    idat = b"IDAT" + zlib.compress(b"\x00\x00")
    chunk = lambda c: struct.pack(">I", len(c) - 4) + c + struct.pack(">I", zlib.crc32(c))  # noqa: E731
    return b"\x89PNG\r\n\x1a\n" + chunk(ihdr) + chunk(idat) + chunk(b"IEND")


def test_png_declaring_a_decompression_bomb_is_refused(tmp_path):
    """Pillow's DecompressionBombError (not a ValueError or OSError) escaped load_image for a header declaring
    more than 2 x 89.5 MP; now anything above MAX_IMAGE_PIXELS is refused from the header."""
    path = _write(tmp_path / "bomb.png", _png_declaring(40000, 40000))
    with pytest.raises(InputError, match=r"bomb.png: the header declares 40000x40000 pixels"):
        load_image(path)
    _write(path, _png_declaring(0, 3))
    with pytest.raises(InputError, match="empty 0x3 image"):
        load_image(path)


def test_exr_with_a_non_utf8_file_name_reads(tmp_path):
    """OpenEXR got the path as str, which it encodes as UTF-8: a valid EXR under a Latin-1 name was 'not a
    readable EXR file'."""
    path = _write(tmp_path / f"{NON_UTF8}.exr", exr_bytes({"Z": np.full((3, 2), 1.5, np.float32)}))
    np.testing.assert_array_equal(exr_io.read_depth_exr(path), np.full((3, 2), 1.5))
    exr_io.write_exr(tmp_path / f"{NON_UTF8}-out.exr", {"Z": np.zeros((2, 2))})  # the writer too


def test_truncated_exr_pixels_are_an_error_not_an_empty_image(tmp_path):
    """When pixel data fail to decode the bindings print a warning and return no channels: read_exr returned {}
    for a truncated file."""
    data = exr_bytes({c: np.eye(6, 3, dtype=np.float32) for c in "RGB"})
    path = _write(tmp_path / "cut.exr", data[:-1])
    with pytest.raises(InputError, match="cut.exr: pixel data unreadable"):
        exr_io.read_exr(path)


def test_exr_declaring_a_huge_data_window_is_refused_before_allocating(tmp_path):
    """A 400-byte EXR whose dataWindow says 65500 x 65500 made the bindings allocate a 16 GiB array per channel."""
    data = bytearray(exr_bytes({"Z": np.ones((4, 4), np.float32)}))
    k = data.find(b"dataWindow\x00box2i\x00\x10\x00\x00\x00") + len(b"dataWindow\x00box2i\x00\x10\x00\x00\x00")
    data[k : k + 16] = struct.pack("<iiii", 0, 0, 65499, 65499)
    path = _write(tmp_path / "huge.exr", bytes(data))
    peak = _CasePeak()
    with pytest.raises(InputError, match="huge.exr: the header declares 65500x65500 pixels"):
        exr_io.read_exr(path)
    assert peak.rise_mb() < 64


# --- mesh sources -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["mesh.ply", "mesh.glb", "mesh.obj", "mesh.stl", "mesh_ascii.ply"])
def test_mesh_with_a_non_utf8_file_name_loads(tmp_path, name):
    """trimesh names the geometry after the file and hashes the name as UTF-8: every format was refused."""
    from polysense.generator.sources import load_file_asset

    folder = tmp_path / NON_UTF8
    for other, data in mesh_files().items():
        _write(folder / other, data)
    path = folder / f"{NON_UTF8}{Path(name).suffix}"
    os.replace(folder / name, path)
    assert len(load_file_asset(path).parts[0].faces) == 80


def test_obj_vertex_with_two_coordinates(tmp_path):
    """An OBJ 'v' line with two numbers gave [V,2] vertices and a bare numpy ValueError in the axis change."""
    from polysense.generator.sources import load_file_asset

    path = _write(tmp_path / "flat.obj", b"v 0 0\nv 1 0\nv 0 1\nf 1 2 3\n")
    with pytest.raises(InputError, match=r"flat.obj: part 0 has vertices \(3, 2\)"):
        load_file_asset(path)


def test_mesh_whose_vertices_coincide(tmp_path):
    """All vertices at one point: normalization_transform's ValueError did not name the file."""
    from polysense.generator.sources import load_file_asset

    path = _write(tmp_path / "point.obj", b"v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n")
    with pytest.raises(InputError, match=r"point.obj: degenerate bounding box"):
        load_file_asset(path)


def test_obj_with_a_corrupt_texture_loads_flat(tmp_path):
    """A texture that does not decode failed the whole mesh inside trimesh (a missing one is a warning)."""
    from polysense.generator.sources import load_file_asset

    for name, data in mesh_files().items():
        _write(tmp_path / name, data)
    _write(tmp_path / "material_0.png", mesh_files()["material_0.png"][:60])
    asset = load_file_asset(tmp_path / "mesh.obj")
    assert asset.parts[0].material.texture_rgb is None
    assert any("material_0.png' does not decode" in w for w in asset.warnings), asset.warnings


def _glb_with(edit) -> bytes:
    data = mesh_files()["mesh.glb"]
    (n,) = struct.unpack_from("<I", data, 12)
    doc = json.loads(data[20 : 20 + n])
    edit(doc)
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + data[20 + n :]
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


def test_glb_whose_texture_is_not_an_image_loads_flat(tmp_path):
    """'baseColorTexture': true (long run, on Duck.glb) reached the material code as a bool: AttributeError."""
    from polysense.generator.sources import load_file_asset

    def edit(doc):
        doc["materials"][0].setdefault("pbrMetallicRoughness", {})["baseColorTexture"] = True

    asset = load_file_asset(_write(tmp_path / "duck.glb", _glb_with(edit)))
    assert asset.parts[0].material.texture_rgb is None
    assert any("not an image" in w for w in asset.warnings), asset.warnings


def test_fbx_declaring_a_huge_property_count_is_refused_before_blender(tmp_path):
    """Nine bytes deleted after an FBX header made Blender's parser allocate [None] * 3 x 10^8 (23 GiB and the
    OOM killer); check_fbx_structure refuses it from the record header. Plain Python: no Blender needed."""
    from polysense.generator.fbx_source import check_fbx_structure

    head = b"Kaydara FBX Binary  \x00\x1a\x00" + struct.pack("<I", 7400)
    record = struct.pack("<IIIB", 301_989_888, 0x12FBC0DE, 4, 0) + b"\x00" * 4
    path = _write(tmp_path / "bomb.fbx", head + record + b"\x00" * 13)
    with pytest.raises(InputError, match=r"bomb.fbx: corrupt FBX at byte 27: record ends at 301989888"):
        check_fbx_structure(path)
    record = struct.pack("<IIIB", 27 + 13 + 4, 0x12FBC0DE, 4, 0) + b"\x00" * 4
    _write(path, head + record + b"\x00" * 13)
    with pytest.raises(InputError, match=r"properties declared in 4 bytes"):
        check_fbx_structure(path)


# --- checkpoints -------------------------------------------------------------------------------------------


def _checkpoint(tmp_path: Path, config=None, weights=None) -> Path:
    w, c = tiny_checkpoint()
    path = _write(tmp_path / "m.safetensors", w if weights is None else weights)
    _write(path.with_suffix(".json"), c if config is None else config)
    return path


@pytest.mark.parametrize(
    "config, message",
    [
        (b"[" * 100_000, "malformed checkpoint config"),  # RecursionError escaped
        (b'{"model_config": null}', "no 'model_config' object"),  # AttributeError escaped
        (None, "dim must be an integer"),  # "dim": "x": TypeError deep in the model's constructor
    ],
)
def test_checkpoint_config_errors(tmp_path, config, message):
    from polysense.model.checkpoint import load_model

    if config is None:
        doc = json.loads(tiny_checkpoint()[1])
        doc["model_config"]["dim"] = "x"
        config = json.dumps(doc).encode()
    path = _checkpoint(tmp_path, config=config)
    with pytest.raises(InputError, match=message):
        load_model(path)


def _weights_with(edit) -> bytes:
    w, _ = tiny_checkpoint()
    (n,) = struct.unpack_from("<Q", w, 0)
    header, body = json.loads(w[8 : 8 + n]), bytearray(w[8 + n :])
    edit(header, body)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + bytes(body)


def test_checkpoint_weight_of_the_wrong_shape(tmp_path):
    """A tensor whose shape the config's model does not have escaped load_state_dict as RuntimeError."""
    from polysense.model.checkpoint import load_model

    def edit(header, body):
        header["camera_head.0.weight"]["shape"] = [64, 16]  # same byte count as [32, 32]

    path = _checkpoint(tmp_path, weights=_weights_with(edit))
    with pytest.raises(InputError, match=r"tensor camera_head.0.weight has shape \[64, 16\]"):
        load_model(path)


def test_checkpoint_nan_weight_is_refused(tmp_path):
    """A NaN weight loaded silently and turned every reconstruction into NaN."""
    from polysense.model.checkpoint import load_model

    def edit(header, body):
        a, _ = header["camera_head.0.bias"]["data_offsets"]
        body[a : a + 4] = np.float32(np.nan).tobytes()

    path = _checkpoint(tmp_path, weights=_weights_with(edit))
    with pytest.raises(InputError, match="tensor camera_head.0.bias has 1 NaN or infinite values"):
        load_model(path)


def test_checkpoint_integer_weights_are_refused(tmp_path):
    """Integer tensors were cast to float by load_state_dict without a word."""
    from polysense.model.checkpoint import load_model

    def edit(header, body):
        header["camera_head.0.bias"]["dtype"] = "I32"

    path = _checkpoint(tmp_path, weights=_weights_with(edit))
    with pytest.raises(InputError, match="has dtype I32; weights must be floating point"):
        load_model(path)


def test_checkpoint_config_larger_than_its_weights_is_refused_while_building(tmp_path):
    """A config with dim 2048 beside the tiny model's 80k weights: the build stops at the first parameters."""
    from polysense.model.checkpoint import load_model

    doc = json.loads(tiny_checkpoint()[1])
    doc["model_config"].update(dim=2048, heads=2)
    path = _checkpoint(tmp_path, config=json.dumps(doc).encode())
    peak = _CasePeak()
    with pytest.raises(InputError, match="describes a model of more than the 80,375 weights"):
        load_model(path)
    assert peak.rise_mb() < 64


# --- camera files ------------------------------------------------------------------------------------------


def _cameras(edit) -> bytes:
    doc = json.loads(json.dumps(camera_docs()[0]))
    edit(doc)
    return json.dumps(doc).encode()


@pytest.mark.parametrize(
    "data, message",
    [
        (b'{"views": ' + b"[" * 100_000, "not a JSON poses file"),  # RecursionError escaped
        (_cameras(lambda d: d["views"].__setitem__(0, [1, 2])), "view 0 has no world_from_cam"),
        (_cameras(lambda d: d["views"][0].__setitem__("world_from_cam", [[1, 0, 0, 0]] * 3)), r"has shape \[3, 4\]"),
        (_cameras(lambda d: d["views"][0]["K"][0].__setitem__(0, float("nan"))), "K holds NaN"),
        (_cameras(lambda d: d["views"][0].__setitem__("width", 1e400)), "width is 'inf'"),  # OverflowError escaped
        (_cameras(lambda d: d["views"][0]["files"].__setitem__("rgb", "a\x00b.png")), "files must map names"),
        (_cameras(lambda d: d["views"][0]["K"][0].__setitem__(0, 1e308)), "K holds values beyond 1e"),  # inf focal
    ],
)
def test_camera_file_errors(tmp_path, data, message):
    """Each of these escaped as RecursionError / AttributeError / OverflowError, or returned NaN or [3,4] poses, or
    (fx = 1e308, long run) an infinite focal_frac in a training item."""
    path = _write(tmp_path / "cameras.json", data)
    with pytest.raises(InputError, match=message):
        dataset_format.read_camera_file(path)


def test_known_poses_errors_are_input_errors(tmp_path):
    """known_poses' own checks (scaled rotation, unmatched image) raised bare ValueErrors."""
    from polysense.model.reconstruction.known_poses import read_world_from_cam

    def scaled(d):
        d["views"][1]["world_from_cam"][0][0] *= 2

    path = _write(tmp_path / "poses.json", _cameras(scaled))
    with pytest.raises(InputError, match="poses.json: the pose of rgb/0001.png has no rotation part"):
        read_world_from_cam(path, [tmp_path / "rgb" / "0001.png"])


# --- dataset folders -----------------------------------------------------------------------------------------


def _dataset(tmp_path: Path, edit=None) -> Path:
    files = dict(dataset_folder())
    if edit:
        edit(files)
    for rel, data in files.items():
        _write(tmp_path / rel, data)
    return tmp_path


def _load(root: Path):
    from polysense.model.training.data import DataConfig, ObjectDataset

    return ObjectDataset(root, DataConfig(image_size=4, surface_points=16, colour_points=8, val_modulo=0), split="all")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda f: f.__setitem__("manifest.jsonl", b'{"dir": "obj-000"}\n'), "manifest.jsonl: a record is not"),
        (lambda f: f.pop("obj-000/depth/0001.exr"), "depth/0001.exr: missing per-view file"),
        (lambda f: f.__setitem__("obj-000/points/surface.npz", b"PK\x03\x04garbage"), "unreadable surface points"),
        (lambda f: f.__setitem__("obj-000/meta.json", b"[1, 2]"), "meta.json is a list, not an object"),
        (lambda f: f.__setitem__("obj-000/meta.json", b"{"), "not a JSON meta.json"),
        (
            lambda f: f.__setitem__("obj-000/depth/0000.exr", exr_bytes({"Z": np.full((8, 8), np.nan, np.float32)})),
            "depth/0000.exr: depth holds 64 NaN values",
        ),
        (
            lambda f: f.__setitem__("obj-000/rgb/0000.png", f["obj-000/mask/0000.png"][:0] + _png_8x5()),
            r"rgb/0000.png: the image is 8x5 px, cameras.json says 8x8",
        ),
    ],
)
def test_dataset_folder_errors(tmp_path, edit, message):
    """KeyError, FileNotFoundError, zipfile.BadZipFile, AttributeError, JSONDecodeError escaped, or NaN depth and a
    wrongly sized image reached the training items."""
    root = _dataset(tmp_path, edit)
    with pytest.raises(InputError, match=message):
        _load(root)


def _png_8x5() -> bytes:
    from fuzz_seeds import pil_bytes

    return pil_bytes(np.zeros((5, 8, 4), np.uint8), "RGBA", "PNG")


def test_manifest_dir_too_long_for_the_os(tmp_path):
    """A manifest dir of 5,000 characters (long run): Path.is_dir raised OSError ENAMETOOLONG."""

    def long_dir(files):
        files["manifest.jsonl"] = json.dumps({"uid": "x", "dir": "[" * 5000}).encode() + b"\n"

    with pytest.raises(InputError, match=r"manifest.jsonl: a record's dir is not a usable path \(File name too long"):
        _load(_dataset(tmp_path, long_dir))


def test_manifest_line_torn_inside_utf8_is_skipped(tmp_path):
    """A manifest line cut inside a UTF-8 sequence made read_text raise UnicodeDecodeError for the whole file."""

    def torn(files):
        files["manifest.jsonl"] += '{"uid": "caf\u00e9"'.encode()[:-2] + b"\n"

    assert len(_load(_dataset(tmp_path, torn))) == 1


def test_ply_body_bytes_a_header_needs():
    """The lower bound the add-on checks before Blender's PLY importer allocates what a header declares."""
    head = b"ply\nformat binary_little_endian 1.0\nelement vertex 42\nproperty float x\nproperty float y\n"
    head += b"property float z\nelement face 10000000\nproperty list uchar int vertex_indices\nend_header\n"
    assert gp.min_body_bytes(gp.parse_ply_header(head)) == 42 * 12 + 10_000_000 * 1


# --- the add-on (Blender) ---------------------------------------------------------------------------------------


@pytest.mark.blender
def test_addon_regressions(tmp_path):
    """In bpy: a 0-Gaussian PLY (KeyError: an empty mesh has no position attribute), a non-UTF-8 file name
    (TypeError from bpy's name), a corrupt mesh.ply in a reconstruction folder (Blender's RuntimeError escaped;
    a malformed header count aborted Blender; 'element face 10000000' in 2 KiB took 5 GiB), a valid folder
    under a non-UTF-8 name (refused)."""
    from conftest import require

    require("bpy")
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "user"), "POLYSENSE_FUZZ_WORK": str(tmp_path)}
    driver = Path(__file__).with_name("bpy_fuzz_driver.py")
    proc = subprocess.run([sys.executable, str(driver), "regressions", "0"], env=env, capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0 and "REGRESSIONS_OK" in proc.stdout, (proc.stdout + proc.stderr)[-4000:]
