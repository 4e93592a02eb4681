"""Test fixture: a tiny dataset in the generator's on-disk format, rendered by exact ray casting.

Not the product: geometry is traced with trimesh's ray intersector through ``frames.pixel_rays_cam_cv``,
RGB is Lambert shading of the hit normal times a per-object colour, alpha is binary coverage.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from polysense.core import dataset_format, exr_io, frames
from polysense.core.cameras import CameraConfig, sample_cameras


def _normalize(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    lo, hi = mesh.bounds
    mesh = mesh.copy()
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(1.0 / float((hi - lo).max()))
    return mesh


FAMILY_MESHES = {
    "box": lambda: trimesh.creation.box(extents=(1.0, 0.6, 0.4)),
    "sphere": lambda: trimesh.creation.icosphere(subdivisions=2, radius=0.5),
    "cylinder": lambda: trimesh.creation.cylinder(radius=0.3, height=1.0, sections=24),
}


def render_view(
    mesh: trimesh.Trimesh, K_px: np.ndarray, world_from_cam: np.ndarray, width: int, height: int, color_rgb: np.ndarray
) -> dict[str, np.ndarray]:
    """Exact ray-cast render: rgba uint8 [H,W,4], depth_z [H,W] (+inf bg), normal_world [H,W,3], mask [H,W]."""
    rays_cam = frames.pixel_rays_cam_cv(K_px, width, height).reshape(-1, 3)  # [HW, 3], z = 1
    dirs_world = frames.transform_directions(world_from_cam, rays_cam)
    dirs_unit = dirs_world / np.linalg.norm(dirs_world, axis=1, keepdims=True)
    origins = np.repeat(world_from_cam[:3, 3][None], len(dirs_unit), axis=0)
    locs, ray_idx, tri_idx = mesh.ray.intersects_location(origins, dirs_unit, multiple_hits=False)
    depth = np.full(width * height, np.inf, dtype=np.float32)
    normal = np.zeros((width * height, 3), dtype=np.float32)
    cam_from_world = frames.invert_rigid(world_from_cam)
    if len(ray_idx):
        z = frames.transform_points(cam_from_world, locs)[:, 2]
        depth[ray_idx] = z
        normal[ray_idx] = mesh.face_normals[tri_idx]
    hit = np.isfinite(depth)
    light_world = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    shade = 0.25 + 0.75 * np.clip(normal @ light_world, 0.0, 1.0)
    rgb = np.clip(shade[:, None] * color_rgb[None], 0, 1)
    rgba = np.zeros((width * height, 4), dtype=np.uint8)
    rgba[:, :3] = np.round(rgb * 255).astype(np.uint8)
    rgba[:, 3] = np.where(hit, 255, 0)
    rgba[~hit, :3] = 0
    return {
        "rgba": rgba.reshape(height, width, 4),
        "depth_z": depth.reshape(height, width),
        "normal_world": normal.reshape(height, width, 3),
        "mask": (hit.reshape(height, width) * 255).astype(np.uint8),
    }


def write_fake_dataset(
    root: str | Path,
    families: tuple[str, ...] = ("box", "sphere", "cylinder"),
    views: int = 4,
    size: int = 32,
    seed: int = 0,
    splits: tuple[str, ...] | None = None,
) -> Path:
    """Write ``len(families)`` objects x ``views`` views at ``size``^2 under ``root``; returns root."""
    from PIL import Image

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i, family in enumerate(families):
        uid = f"fake-{family}-{i:03d}"
        obj = root / uid
        for sub in ("rgb", "depth", "normal", "mask", "points"):
            (obj / sub).mkdir(parents=True, exist_ok=True)
        mesh = _normalize(FAMILY_MESHES[family]())
        cams = sample_cameras(CameraConfig(views=views, width=size, height=size), rng)
        color = rng.uniform(0.3, 1.0, size=3)
        view_files: dict[int, dict[str, str]] = {}
        for v, cam in enumerate(cams):
            out = render_view(mesh, cam.K_px, cam.world_from_cam, size, size, color)
            name = f"{v:04d}"
            Image.fromarray(out["rgba"], "RGBA").save(obj / "rgb" / f"{name}.png")
            exr_io.write_depth_exr(obj / "depth" / f"{name}.exr", out["depth_z"])
            exr_io.write_rgb_exr(obj / "normal" / f"{name}.exr", out["normal_world"])
            Image.fromarray(out["mask"], "L").save(obj / "mask" / f"{name}.png")
            view_files[v] = {
                "rgb": f"rgb/{name}.png",
                "depth": f"depth/{name}.exr",
                "normal": f"normal/{name}.exr",
                "mask": f"mask/{name}.png",
            }
        pts, face_idx = trimesh.sample.sample_surface(mesh, 2048, seed=int(rng.integers(1 << 31)))
        np.savez(
            obj / "points" / "surface.npz",
            points_world=pts.astype(np.float32),
            normals_world=mesh.face_normals[face_idx].astype(np.float32),
        )
        mesh.export(obj / "mesh.ply")
        dataset_format.write_json_atomic(obj / "cameras.json", dataset_format.cameras_json(cams, view_files))
        meta = {
            "uid": uid,
            "family": family,
            "categories": ["textureless"],
            "seed": seed,
            "files": {"surface_points": "points/surface.npz", "mesh": "mesh.ply"},
        }
        if splits is not None:
            meta["split"] = splits[i]
        dataset_format.write_json_atomic(obj / "meta.json", meta)
        dataset_format.append_jsonl(root / "manifest.jsonl", {"uid": uid, "dir": uid})
    return root
