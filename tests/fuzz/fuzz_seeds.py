"""Valid seed files the fuzz tests mutate, written by polysense's own writers (and real assets when given).

Every seed is small (a few KiB) so that one case costs milliseconds. ``POLYSENSE_REAL_ASSETS`` (a folder with
Duck.glb, BoxTextured.glb, fuze.obj + fuze.obj.mtl + texture, bunny.ply, teapot.stl) adds files nobody here
wrote; without it the suite still runs on the repo's outputs alone.
"""

from __future__ import annotations

import functools
import io
import os
from pathlib import Path

import numpy as np
from fuzz_support import scratch_dir

SEED_DIR = scratch_dir("seeds")


def real_assets() -> Path | None:
    path = os.environ.get("POLYSENSE_REAL_ASSETS", "")
    return Path(path) if path and Path(path).is_dir() else None


# --- 3DGS PLY ----------------------------------------------------------------------------------------


@functools.cache
def gaussian_ply(degree: int = 0, n: int = 6) -> bytes:
    """A 3DGS PLY of ``n`` Gaussians at SH ``degree`` from core.gaussian_ply.write_gaussian_ply."""
    from polysense.core import gaussian_ply as gp

    rng = np.random.default_rng(degree * 100 + n)
    q = rng.normal(size=(n, 4))
    sh = rng.normal(size=(n, 3, gp.F_REST_COUNT_FOR_DEGREE[degree] // 3)) if degree else None
    path = SEED_DIR / f"gaussians_d{degree}_n{n}.ply"
    gp.write_gaussian_ply(
        path,
        rng.normal(size=(n, 3)),
        rng.uniform(0.01, 0.1, size=(n, 3)),
        q / np.linalg.norm(q, axis=1, keepdims=True),
        rng.uniform(0.05, 0.95, size=n),
        rng.uniform(0, 1, size=(n, 3)),
        sh,
    )
    return path.read_bytes()


# --- images ------------------------------------------------------------------------------------------


def png_bytes(arr: np.ndarray, bitdepth: int, greyscale: bool, alpha: bool) -> bytes:
    """PNG through pypng (any of 1/2/4/8/16 bits, grey or RGB, with or without alpha); arr [H,W,C] ints."""
    import png

    h, w, c = arr.shape
    buf = io.BytesIO()
    writer = png.Writer(w, h, greyscale=greyscale, alpha=alpha, bitdepth=bitdepth)
    writer.write(buf, arr.reshape(h, w * c).tolist())
    return buf.getvalue()


def pil_bytes(arr: np.ndarray, mode: str, fmt: str, **kw) -> bytes:
    """PNG / JPEG / BMP / TIFF / WEBP through Pillow (what the generator's renderers write images with)."""
    from PIL import Image

    buf = io.BytesIO()
    if mode == "1":  # bilevel: Pillow packs bits itself from a bool array
        im = Image.fromarray(np.asarray(arr, bool))
    else:
        im = Image.frombytes(mode, (arr.shape[1], arr.shape[0]), np.ascontiguousarray(arr).tobytes())
    im.save(buf, format=fmt, **kw)
    return buf.getvalue()


def exr_bytes(channels: dict[str, np.ndarray]) -> bytes:
    """An EXR from core.exr_io.write_exr."""
    from polysense.core import exr_io

    path = SEED_DIR / "image.exr"
    exr_io.write_exr(path, channels)
    data = path.read_bytes()
    path.unlink()
    return data


# --- cameras.json / transforms.json ------------------------------------------------------------------


@functools.cache
def camera_docs(views: int = 3) -> tuple[dict, dict]:
    """(cameras.json, transforms.json) documents from core.dataset_format for ``views`` orbit cameras."""
    from polysense.core import dataset_format
    from polysense.core.cameras import CameraConfig, sample_cameras

    cams = sample_cameras(CameraConfig(views=views, width=16, height=12), np.random.default_rng(views))
    files = {i: {"rgb": f"rgb/{i:04d}.png", "depth": f"depth/{i:04d}.exr", "mask": f"mask/{i:04d}.png"}
             for i in range(views)}  # fmt: skip
    return dataset_format.cameras_json(cams, files), dataset_format.transforms_json(cams, files)


# --- meshes --------------------------------------------------------------------------------------------


@functools.cache
def mesh_files() -> dict[str, bytes]:
    """{file name: bytes}: a small textured object written by the generator's ground-truth writer (mesh.ply,
    mesh.glb) and by trimesh's exporters (OBJ + MTL + PNG texture, binary and ASCII STL, ASCII PLY)."""
    import trimesh

    from polysense.generator.asset import Material, ObjectAsset, Part
    from polysense.generator.object_pipeline import write_ground_truth_mesh

    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    v = np.asarray(sphere.vertices)
    uv = np.stack([0.5 + np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi), 0.5 + v[:, 2]], axis=1)
    tex = (np.random.default_rng(0).uniform(0, 255, size=(4, 4, 3))).astype(np.uint8)
    part = Part(v, np.asarray(sphere.faces, np.int64), Material("textured_diffuse", texture_rgb=tex), uv=uv)
    asset = ObjectAsset(uid="seed", source="fuzz", parts=(part,))
    out = SEED_DIR / "mesh"
    out.mkdir(exist_ok=True)
    write_ground_truth_mesh(asset, out, write_glb=True)
    files = {"mesh.ply": (out / "mesh.ply").read_bytes(), "mesh.glb": (out / "mesh.glb").read_bytes()}
    textured = trimesh.Trimesh(v, sphere.faces, process=False)
    from PIL import Image

    textured.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    obj_dir = SEED_DIR / "obj"
    obj_dir.mkdir(exist_ok=True)
    textured.export(obj_dir / "mesh.obj")
    for p in obj_dir.iterdir():
        files[p.name] = p.read_bytes()
    plain = trimesh.Trimesh(v, sphere.faces, process=False)
    files["mesh.stl"] = plain.export(file_type="stl")
    files["mesh_ascii.stl"] = plain.export(file_type="stl_ascii").encode()
    files["mesh_ascii.ply"] = plain.export(file_type="ply", encoding="ascii")
    return files


def real_mesh_files() -> dict[str, tuple[str, bytes, dict[str, bytes]]]:
    """Real assets: {label: (file name, bytes, {companion file name: bytes})} (empty without the folder)."""
    root = real_assets()
    if root is None:
        return {}
    out = {}
    for name in ("Duck.glb", "BoxTextured.glb", "bunny.ply", "teapot.stl"):
        if (root / name).is_file():
            out[name] = (name, (root / name).read_bytes(), {})
    if (root / "fuze.obj").is_file():
        companions = {
            p.name: p.read_bytes() for p in root.iterdir() if p.name.startswith("fuze") and p.name != "fuze.obj"
        }
        out["fuze.obj"] = ("fuze.obj", (root / "fuze.obj").read_bytes(), companions)
    return out


# --- checkpoints ------------------------------------------------------------------------------------------


@functools.cache
def tiny_checkpoint() -> tuple[bytes, bytes]:
    """(weights .safetensors bytes, config .json bytes) of the ``tiny`` preset's model, from save_model."""
    import torch

    from polysense.model import checkpoint as ckpt
    from polysense.model.network import ReconNet
    from polysense.model.training.train import preset

    torch.manual_seed(0)
    path = ckpt.save_model(SEED_DIR / "tiny.safetensors", ReconNet(preset("tiny").model), meta={"fuzz": True})
    return path.read_bytes(), ckpt.config_path(path).read_bytes()


# --- dataset folders ----------------------------------------------------------------------------------------


@functools.cache
def dataset_folder(views: int = 2, size: int = 8) -> dict[str, bytes]:
    """{relative path: bytes} of a one-object dataset in the generator's format (cameras.json, meta.json,
    rgb PNG, depth and normal EXR, mask PNG, points/surface.npz, manifest.jsonl), written with core's writers."""
    from PIL import Image

    from polysense.core import dataset_format, exr_io
    from polysense.core.cameras import CameraConfig, sample_cameras

    root = SEED_DIR / "dataset"
    obj = root / "obj-000"
    for sub in ("rgb", "depth", "normal", "mask", "points"):
        (obj / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(7)
    cams = sample_cameras(CameraConfig(views=views, width=size, height=size), rng)
    files = {}
    for v in range(views):
        name = f"{v:04d}"
        rgba = rng.integers(0, 256, size=(size, size, 4), dtype=np.uint8)
        Image.fromarray(rgba, "RGBA").save(obj / "rgb" / f"{name}.png")
        depth = rng.uniform(1.0, 2.0, size=(size, size)).astype(np.float32)
        depth[0, 0] = np.inf  # background pixel, as the renderers write it
        exr_io.write_depth_exr(obj / "depth" / f"{name}.exr", depth)
        normal = rng.normal(size=(size, size, 3)).astype(np.float32)
        exr_io.write_rgb_exr(obj / "normal" / f"{name}.exr", normal / np.linalg.norm(normal, axis=-1, keepdims=True))
        Image.fromarray((rgba[..., 3] > 127).astype(np.uint8) * 255, "L").save(obj / "mask" / f"{name}.png")
        files[v] = {"rgb": f"rgb/{name}.png", "depth": f"depth/{name}.exr", "normal": f"normal/{name}.exr",
                    "mask": f"mask/{name}.png"}  # fmt: skip
    np.savez(obj / "points" / "surface.npz", points_world=rng.uniform(-0.5, 0.5, size=(64, 3)).astype(np.float32))
    dataset_format.write_json_atomic(obj / "cameras.json", dataset_format.cameras_json(cams, files))
    meta = {"uid": "obj-000", "family": "box", "categories": ["textureless"], "seed": 0,
            "files": {"surface_points": "points/surface.npz"}}  # fmt: skip
    dataset_format.write_json_atomic(obj / "meta.json", meta)
    dataset_format.append_jsonl(root / "manifest.jsonl", {"uid": "obj-000", "dir": "obj-000"})
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
