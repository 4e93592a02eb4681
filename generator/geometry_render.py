"""Geometry-only sensor through pyrender (OpenGL, EGL offscreen): depth, world normals and masks, no Cycles.

Writes exactly the files and formats of :mod:`polysense.generator.cycles_render` (``depth/{i:04d}.exr``,
``normal/{i:04d}.exr``, ``mask/{i:04d}.png``), for previews and for datasets that need no RGB.

How it gets exact values out of a rasterizer
    One unlit (``RenderFlags.FLAT``) render per view paints each triangle with its index + 1 as a 24-bit
    colour; the world normal is the mesh's face normal looked up by that index, and the z-buffer gives the
    planar depth (pyrender converts it to linear z-distance; 24-bit buffer: error ≈ z² / (znear · 2^24)).
    pyrender always enables 4x multisampling outside its segmentation mode, which would blend the id
    colours of the (often sub-pixel) triangles meeting in a pixel; :func:`_single_sample_rasterization`
    suppresses that ``glEnable(GL_MULTISAMPLE)`` for the duration of the render (the same state pyrender's
    own segmentation mode uses), so each pixel is covered iff its centre is — as in the Cycles data pass —
    and holds exactly one triangle's colour and depth. Every decoded index is still checked (the
    back-projected point must lie on that triangle); pixels that fail fall back to the closest triangle
    (trimesh proximity, exact but slow; counted in ``fallback_pixels``).

The slow reference twin :func:`raycast_view` casts the pixel-centre rays with trimesh and is what the
tests compare this path against.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from polysense.core import exr_io, frames
from polysense.core.cameras import Camera
from polysense.generator.sensor_api import SensorContext, SensorOutput

GEOMETRY_SENSORS = frozenset({"depth", "normal", "mask"})


@dataclasses.dataclass(frozen=True)
class GeometryRenderConfig:
    """pyrender geometry pass settings."""

    znear: float | None = None
    """Near clip plane (world units); None: half the distance from the camera to the object's bounding sphere."""
    zfar: float | None = None
    """Far clip plane; None: twice the distance to the far side of the bounding sphere."""
    on_triangle_tol: float = 2e-3
    """A decoded triangle is accepted when the back-projected point is within this fraction of the object
    size of it (else the pixel's triangle is found by closest-point search)."""


@dataclasses.dataclass
class GeometryView:
    """One view's geometry: depth_z [H,W] (+inf background), normals [H,W,3] world, face index [H,W] (-1)."""

    depth_z: np.ndarray
    normal_world: np.ndarray
    face_index: np.ndarray
    fallback_pixels: int = 0
    """Foreground pixels whose triangle came from the closest-point fallback (fast path: few)."""


def _encode_face_ids(n_faces: int) -> np.ndarray:
    """Face index + 1 as RGB colours in [0,1] [F,3] (24 bits; 0 = background)."""
    if n_faces >= 2**24 - 1:
        raise ValueError(f"geometry_render: {n_faces} faces exceed the 24-bit face-id encoding")
    ids = np.arange(1, n_faces + 1, dtype=np.int64)
    rgb = np.stack([(ids >> 16) & 255, (ids >> 8) & 255, ids & 255], axis=1)
    return rgb.astype(np.float32) / 255.0


def _decode_face_ids(color_u8: np.ndarray) -> np.ndarray:
    """uint8 [H,W,3] -> face index [H,W] (-1 on background)."""
    c = color_u8.astype(np.int64)
    return ((c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]) - 1


def _clip_planes(cam: Camera, centre: np.ndarray, radius: float, cfg: GeometryRenderConfig) -> tuple[float, float]:
    dist = float(np.linalg.norm(cam.world_from_cam[:3, 3] - centre))
    znear = cfg.znear if cfg.znear is not None else max(0.5 * (dist - radius), 1e-3)
    zfar = cfg.zfar if cfg.zfar is not None else 2.0 * (dist + radius) + 1.0
    return float(znear), float(zfar)


def _points_on_triangles(points: np.ndarray, tri_vertices: np.ndarray, tol: float) -> np.ndarray:
    """Whether each point [N,3] lies within ``tol`` of its triangle [N,3,3] (plane distance and barycentrics)."""
    a, b, c = tri_vertices[:, 0], tri_vertices[:, 1], tri_vertices[:, 2]
    e0, e1, p = b - a, c - a, points - a
    n = np.cross(e0, e1)
    n_len = np.linalg.norm(n, axis=1)
    ok = n_len > 1e-20
    n_unit = n / np.maximum(n_len, 1e-20)[:, None]
    plane_dist = np.abs((p * n_unit).sum(1))
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = (p * e0).sum(1), (p * e1).sum(1)
    denom = np.maximum(d00 * d11 - d01 * d01, 1e-30)
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    u = 1.0 - v - w
    edge = np.sqrt(np.maximum(np.maximum(d00, d11), 1e-30))
    slack = tol / edge  # barycentric slack equivalent to a distance of tol
    inside = (u >= -slack) & (v >= -slack) & (w >= -slack)
    return ok & (plane_dist <= tol) & inside


@contextlib.contextmanager
def _single_sample_rasterization(pyrender_renderer_module) -> Iterator[None]:
    """Within the block, pyrender's ``glEnable(GL_MULTISAMPLE)`` is a no-op (single-sample rasterization).

    pyrender star-imports OpenGL, so its ``glEnable`` is a module global that can be wrapped and restored.
    """
    from OpenGL import GL

    original = pyrender_renderer_module.glEnable

    def gl_enable(cap):
        if cap == GL.GL_MULTISAMPLE:
            GL.glDisable(GL.GL_MULTISAMPLE)
            return None
        return original(cap)

    pyrender_renderer_module.glEnable = gl_enable
    try:
        yield
    finally:
        pyrender_renderer_module.glEnable = original


def _pyrender_view(renderer, pr, scene, cam_node, cam: Camera, mesh, face_normals, tol, znear, zfar) -> GeometryView:
    K = cam.K_px
    cam_node.camera = pr.IntrinsicsCamera(
        fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), znear=znear, zfar=zfar
    )
    scene.set_pose(cam_node, pose=frames.world_from_cam_cv_to_gl(cam.world_from_cam))
    with _single_sample_rasterization(sys.modules["pyrender.renderer"]):
        color, depth = renderer.render(scene, flags=pr.RenderFlags.FLAT | pr.RenderFlags.SKIP_CULL_FACES)
    depth_z = np.where(depth > 0, depth, np.inf).astype(np.float32)
    fg = np.isfinite(depth_z)
    face = _decode_face_ids(color[..., :3])
    face[~fg] = -1
    pts = frames.depth_z_to_points_world(np.where(fg, depth_z, 0.0), K, cam.world_from_cam)[fg]  # [N,3]
    f_fg = face[fg]
    valid = (f_fg >= 0) & (f_fg < len(mesh.faces))
    check = np.zeros(len(f_fg), dtype=bool)
    if valid.any():
        check[valid] = _points_on_triangles(pts[valid], mesh.triangles[f_fg[valid]], tol)
    if (~check).any():
        import trimesh

        _, _, tri = trimesh.proximity.closest_point(mesh, pts[~check])
        f_fg[~check] = tri
    face[fg] = f_fg
    normal = np.zeros(depth_z.shape + (3,), np.float32)
    normal[fg] = face_normals[f_fg]
    return GeometryView(depth_z=depth_z, normal_world=normal, face_index=face, fallback_pixels=int((~check).sum()))


def render_views(asset_mesh, cameras: tuple[Camera, ...], cfg: GeometryRenderConfig) -> list[GeometryView]:
    """Depth / normals / face ids for every camera through pyrender; ``asset_mesh`` is a ``trimesh.Trimesh``."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender as pr

    mesh = asset_mesh
    if len(mesh.faces) == 0:
        raise ValueError("geometry_render: the asset has no faces")
    tri = mesh.triangles.reshape(-1, 3).astype(np.float32)  # unindexed: one colour per triangle
    colors = np.repeat(_encode_face_ids(len(mesh.faces)), 3, axis=0)
    colors = np.concatenate([colors, np.ones((len(colors), 1), np.float32)], axis=1)
    material = pr.MetallicRoughnessMaterial(baseColorFactor=(1.0, 1.0, 1.0, 1.0), doubleSided=True)
    prim = pr.Primitive(positions=tri, color_0=colors, material=material, mode=pr.constants.GLTF.TRIANGLES)
    scene = pr.Scene(bg_color=(0.0, 0.0, 0.0, 0.0), ambient_light=(1.0, 1.0, 1.0))
    scene.add(pr.Mesh([prim]))
    cam_node = scene.add(pr.IntrinsicsCamera(1.0, 1.0, 0.5, 0.5))
    bounds = mesh.bounds
    centre = 0.5 * (bounds[0] + bounds[1])
    radius = 0.5 * float(np.linalg.norm(bounds[1] - bounds[0]))
    tol = cfg.on_triangle_tol * max(float((bounds[1] - bounds[0]).max()), 1e-9)
    face_normals = np.asarray(mesh.face_normals, dtype=np.float32)
    renderers: dict[tuple[int, int], object] = {}
    try:
        out = []
        for cam in cameras:
            key = (int(cam.width), int(cam.height))
            if key not in renderers:
                renderers[key] = pr.OffscreenRenderer(*key)
            znear, zfar = _clip_planes(cam, centre, radius, cfg)
            out.append(_pyrender_view(renderers[key], pr, scene, cam_node, cam, mesh, face_normals, tol, znear, zfar))
        return out
    finally:
        for r in renderers.values():
            r.delete()


def raycast_view(asset_mesh, cam: Camera) -> GeometryView:
    """Slow reference twin: trimesh ray casts through pixel centres (exact depth_z, face normals, face ids)."""
    import trimesh

    mesh = asset_mesh
    rays_cam = frames.pixel_rays_cam_cv(cam.K_px, cam.width, cam.height).reshape(-1, 3)  # z = 1
    dirs = frames.transform_directions(cam.world_from_cam, rays_cam)
    origins = np.broadcast_to(cam.world_from_cam[:3, 3], dirs.shape)
    intersector = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    locs, ray_idx, tri_idx = intersector.intersects_location(origins, dirs, multiple_hits=True)
    depth = np.full(len(dirs), np.inf)
    face = np.full(len(dirs), -1, dtype=np.int64)
    if len(ray_idx):
        z = frames.transform_points(cam.cam_from_world, locs)[:, 2]
        order = np.lexsort((z, ray_idx))  # nearest hit per ray first
        ray_s, z_s, tri_s = ray_idx[order], z[order], tri_idx[order]
        first = np.ones(len(ray_s), dtype=bool)
        first[1:] = ray_s[1:] != ray_s[:-1]
        depth[ray_s[first]] = z_s[first]
        face[ray_s[first]] = tri_s[first]
    normal = np.zeros((len(dirs), 3))
    normal[face >= 0] = mesh.face_normals[face[face >= 0]]
    h, w = cam.height, cam.width
    return GeometryView(
        depth.reshape(h, w).astype(np.float32), normal.reshape(h, w, 3).astype(np.float32), face.reshape(h, w)
    )


def render(ctx: SensorContext, cfg: GeometryRenderConfig, sensors: frozenset[str]) -> SensorOutput:
    """Write ``sensors`` ⊆ {"depth","normal","mask"} for every camera, in the Cycles path's files/format."""
    from PIL import Image

    sensors = frozenset(sensors)
    unknown = sensors - GEOMETRY_SENSORS
    if unknown:
        raise ValueError(
            f"geometry_render: unsupported sensors {sorted(unknown)}; supported {sorted(GEOMETRY_SENSORS)}"
        )
    if not ctx.cameras:
        raise ValueError("geometry_render: ctx.cameras is empty")
    t0 = time.perf_counter()
    views = render_views(ctx.asset.to_trimesh(), tuple(ctx.cameras), cfg)
    t_render = time.perf_counter() - t0
    out_dir = Path(ctx.out_dir)
    for s in sensors:
        (out_dir / s).mkdir(parents=True, exist_ok=True)
    view_files: dict[int, dict[str, str]] = {}
    for i, v in enumerate(views):
        files: dict[str, str] = {}
        fg = np.isfinite(v.depth_z)
        if "depth" in sensors:
            files["depth"] = f"depth/{i:04d}.exr"
            exr_io.write_depth_exr(out_dir / files["depth"], v.depth_z)
        if "normal" in sensors:
            files["normal"] = f"normal/{i:04d}.exr"
            exr_io.write_rgb_exr(out_dir / files["normal"], v.normal_world)
        if "mask" in sensors:
            files["mask"] = f"mask/{i:04d}.png"
            Image.fromarray(np.where(fg, 255, 0).astype(np.uint8), mode="L").save(out_dir / files["mask"])
        view_files[i] = files
    meta = {
        "renderer": "pyrender",
        "views": len(views),
        "sensors": sorted(sensors),
        "render_s": round(t_render, 4),
        "fallback_pixels": int(sum(v.fallback_pixels for v in views)),
        "foreground_pixels": int(sum(np.isfinite(v.depth_z).sum() for v in views)),
        "total_s": round(time.perf_counter() - t0, 4),
    }
    return SensorOutput(view_files=view_files, meta=meta)
