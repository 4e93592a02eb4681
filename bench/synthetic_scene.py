"""Synthetic ground truth for the benches and the model tests, so that no trained model is needed.

Exact z-depth, world normals and a smooth colour field ray-cast (trimesh + embree) from deterministic orbit
cameras; pixel-aligned Gaussians are built from them in the first view's OpenCV frame exactly as the
network's pixel head lays them out (one per foreground pixel, footprint = depth / focal).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from polysense.core import frames
from polysense.model.gaussians import GaussianSet


def cube_mesh():
    """Unit cube centred at the origin (normalized: largest side 1)."""
    import trimesh

    return trimesh.creation.box(extents=(1.0, 1.0, 1.0))


def bumpy_sphere_mesh(bump: float = 0.06, freq: float = 9.0, subdivisions: int = 5):
    """A detailed shape: an icosphere with high-frequency radial bumps, rescaled so its largest side is 1."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.5)
    v = m.vertices
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    r = 0.5 + bump * np.sin(freq * np.pi * n[:, 0]) * np.sin(freq * np.pi * n[:, 1]) * np.sin(freq * np.pi * n[:, 2])
    v = n * r[:, None]
    v = v - 0.5 * (v.max(0) + v.min(0))
    v = v / (v.max(0) - v.min(0)).max()
    return trimesh.Trimesh(v, m.faces, process=False)


def smooth_color_world(points_world: np.ndarray) -> np.ndarray:
    """A gentle colour gradient over the object, [N,3] world points -> [N,3] RGB in [0, 1]."""
    return np.clip(0.5 + 0.2 * points_world, 0.0, 1.0)


def orbit_cameras(
    n_views: int, width_px: int, radius: float = 2.0, fov_x_deg: float = 49.1
) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic cameras around the origin: (K_px [3,3], world_from_cam [V,4,4] OpenCV).

    Azimuths step by the golden angle and elevations cycle through a fixed list, so any prefix of the
    sequence covers the object evenly.
    """
    K = frames.K_from_fov(math.radians(fov_x_deg), width_px, width_px)
    elevations = [25.0, 5.0, 40.0, 15.0, -10.0, 33.0, 0.0, 20.0]
    out = []
    for i in range(n_views):
        az = math.radians(30.0 + 137.50776 * i)
        el = math.radians(elevations[i % len(elevations)])
        eye = radius * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        out.append(frames.look_at_world_from_cam_cv(eye, np.zeros(3)))
    return K, np.stack(out)


@dataclasses.dataclass
class SyntheticViews:
    """Ray-cast ground truth of one mesh from V cameras (world frame = the mesh's frame)."""

    depth_z: np.ndarray  # [V,H,W] float32 z-distance, +inf on background
    normals_world: np.ndarray  # [V,H,W,3] unit normals, 0 on background
    colors_rgb: np.ndarray  # [V,H,W,3] in [0, 1]
    foreground: np.ndarray  # [V,H,W] float32 1/0
    K_px: np.ndarray  # [V,3,3]
    world_from_cam: np.ndarray  # [V,4,4] OpenCV

    @property
    def cam0_from_cam(self) -> np.ndarray:
        """[V,4,4] each camera in the first camera's OpenCV frame (view 0 = identity)."""
        return frames.ref_from_cam(self.world_from_cam[0], self.world_from_cam)


def raycast_views(mesh, K_px: np.ndarray, world_from_cam: np.ndarray, width_px: int) -> SyntheticViews:
    """Exact depth / normals / colours of ``mesh`` seen by each camera (square images of ``width_px``)."""
    h = w = width_px
    rays_cam = frames.pixel_rays_cam_cv(K_px, w, h).reshape(-1, 3)
    depth, normals, colors, fg = [], [], [], []
    for wfc in world_from_cam:
        dirs = frames.transform_directions(wfc, rays_cam)
        dirs_unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        origins = np.broadcast_to(wfc[:3, 3], dirs.shape).copy()
        loc, ray_idx, tri_idx = mesh.ray.intersects_location(origins, dirs_unit, multiple_hits=False)
        d = np.full(h * w, np.inf, np.float32)
        nrm = np.zeros((h * w, 3), np.float32)
        col = np.zeros((h * w, 3), np.float32)
        pts_cam = frames.transform_points(frames.invert_rigid(wfc), loc)
        d[ray_idx] = pts_cam[:, 2]
        nrm[ray_idx] = mesh.face_normals[tri_idx]
        col[ray_idx] = smooth_color_world(loc)
        depth.append(d.reshape(h, w))
        normals.append(nrm.reshape(h, w, 3))
        colors.append(col.reshape(h, w, 3))
        fg.append(np.isfinite(d).reshape(h, w).astype(np.float32))
    v = len(world_from_cam)
    return SyntheticViews(
        np.stack(depth),
        np.stack(normals),
        np.stack(colors),
        np.stack(fg),
        np.repeat(K_px[None], v, 0),
        np.asarray(world_from_cam),
    )


def _frames_from_normals(n: np.ndarray) -> np.ndarray:
    """[N,3] unit normals -> rotations [N,3,3] whose third column is the normal."""
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return np.stack([t1, t2, n], axis=-1)


def pixel_gaussians_from_views(
    views: SyntheticViews,
    view_ids: list[int] | None = None,
    depth_noise_rel: float = 0.0,
    rng: np.random.Generator | None = None,
) -> GaussianSet:
    """Pixel-aligned Gaussians (one per foreground pixel) of the chosen views, in view 0's OpenCV frame.

    Each is a flat disc (in-plane sigma 0.6 x footprint, normal sigma 0.05 x footprint) oriented by the
    exact normal, opacity 0.9, confidence 1, colour from the view. ``depth_noise_rel`` adds Gaussian
    relative depth noise (needs ``rng``) to imitate the disagreement of a network's per-view depths.
    """
    view_ids = list(range(len(views.depth_z))) if view_ids is None else view_ids
    cam0_from_world = frames.invert_rigid(views.world_from_cam[0])
    sets = []
    for vi in view_ids:
        d = views.depth_z[vi].astype(np.float64)
        mask = np.isfinite(d)
        if depth_noise_rel > 0:
            if rng is None:
                raise ValueError("synthetic_scene.py: depth_noise_rel > 0 needs an rng")
            d = d * (1.0 + depth_noise_rel * rng.standard_normal(d.shape))
        K = views.K_px[vi]
        pts_cam = frames.depth_z_to_points_cam_cv(np.where(mask, d, 0.0), K)[mask]
        cam0_from_cam = frames.ref_from_cam(views.world_from_cam[0], views.world_from_cam[vi])
        pts0 = frames.transform_points(cam0_from_cam, pts_cam)
        n0 = frames.transform_directions(cam0_from_world, views.normals_world[vi][mask].astype(np.float64))
        n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
        fp = d[mask] / K[0, 0]
        rot = _frames_from_normals(n0)
        m = len(pts0)
        sets.append(
            GaussianSet(
                means=torch.from_numpy(pts0).float(),
                quats_wxyz=torch.from_numpy(frames.matrix_to_quat_wxyz(rot)).float(),
                scales=torch.from_numpy(np.stack([0.6 * fp, 0.6 * fp, 0.05 * fp], -1)).float(),
                opacities=torch.full((m,), 0.9),
                colors_rgb=torch.from_numpy(views.colors_rgb[vi][mask]).float(),
                confidence=torch.ones(m),
                view_index=torch.full((m,), vi, dtype=torch.long),
                footprint=torch.from_numpy(fp).float(),
            )
        )
    return GaussianSet.cat(sets)


def query_gaussians_from_mesh(
    mesh, n: int, world_from_cam0: np.ndarray, rng: np.random.Generator, noise: float = 0.005
) -> GaussianSet:
    """Stand-ins for the network's learned 3D queries: n Gaussians on the whole surface (first-view frame),
    sized to tile it (in-plane sigma = 0.5 sqrt(area / n)), confidence 0.3, view_index -1, footprint 0."""
    import trimesh

    pts, face = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
    cam0_from_world = frames.invert_rigid(world_from_cam0)
    pts0 = frames.transform_points(cam0_from_world, pts) + noise * rng.standard_normal(pts.shape)
    n0 = frames.transform_directions(cam0_from_world, mesh.face_normals[face])
    s = 0.5 * math.sqrt(mesh.area / n)
    rot = _frames_from_normals(n0 / np.linalg.norm(n0, axis=1, keepdims=True))
    return GaussianSet(
        means=torch.from_numpy(pts0).float(),
        quats_wxyz=torch.from_numpy(frames.matrix_to_quat_wxyz(rot)).float(),
        scales=torch.tensor([[s, s, 0.1 * s]]).repeat(n, 1),
        opacities=torch.full((n,), 0.8),
        colors_rgb=torch.from_numpy(smooth_color_world(pts)).float(),
        confidence=torch.full((n,), 0.3),
        view_index=torch.full((n,), -1, dtype=torch.long),
        footprint=torch.zeros(n),
    )
