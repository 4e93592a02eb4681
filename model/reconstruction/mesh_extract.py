"""Meshes from a prediction: TSDF fusion of per-view depth (incremental), writers.

Frame: everything here is in the first view's OpenCV camera frame (the model's world, the frame of
``gaussians.ply``); units are the prediction's.

* :class:`TSDFVolume` -- a projective truncated signed distance volume (numpy, vectorized over voxels).
  ``integrate(...)`` fuses one view (depth_z, K_px, cam0_from_cam, foreground, colours); it can be called
  again later for more views (``add_views``) without starting over. ``extract(watertight)`` runs marching
  cubes (scikit-image ``measure.marching_cubes``) on the fused field, with vertex colours interpolated from
  the fused colour volume. The watertight option fills the volume from space carving: a voxel is *outside*
  when some view saw through it (it projects onto a background pixel, or lies more than the truncation in
  front of the observed depth), *inside* when no view did and it is not in an observed band, so the
  closed zero level set of the padded volume is extracted and its largest component kept.
* :func:`extract_mesh` -- the one-call version over V views (grid sized from the foreground points' bounds);
  with ``completion`` Gaussians (the merged prediction, query Gaussians included) it also fuses depth images of
  them rendered from virtual views around the object (:func:`completion_cameras`,
  :mod:`polysense.model.reconstruction.point_splat`), so the unseen sides get a surface: on data/eval mesh F@0.05 from one
  view rose from 0.42 to 0.52 (9 objects; precision 0.82 -> 0.58, recall 0.29 -> 0.49).
* :func:`write_mesh` -- ``mesh.ply`` and ``mesh.glb`` with vertex colours (see its docstring for frames).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from polysense.core import frames
from polysense.core.atomic_write import write_bytes_atomic


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """Parameters of TSDF fusion and marching cubes."""

    resolution: int = 48
    """Voxels along the longest side of the grid (48: voxel ~0.024 for a unit object, about the pixel footprint
    of the model's 64^2 input; on held-out predictions of the shipped model 48 scored mesh F@0.05 0.43 against
    0.34 at 96, measured on data/eval; exact depth supports finer grids; TSDF cost grows with its cube)."""
    margin: float = 0.08
    """Padding around the points' bounding box, as a fraction of its longest side."""
    trunc_voxels: float = 3.0
    """TSDF truncation distance in voxels."""
    fg_threshold: float = 0.5
    """Pixels with foreground probability below this are background (free space)."""
    watertight: bool = False
    """Fill the TSDF volume by space carving and extract a closed surface (see the module docstring)."""
    keep_largest_component: bool = True
    """Drop all but the largest connected component (always applied when ``watertight``)."""
    completion_azimuths: int = 6
    """Virtual views of the ``completion`` Gaussians fused after the real views (``extract_mesh``): this many
    azimuth steps about view 0's up axis through the object (the input view's own direction left out), plus
    ``completion_elevations_deg`` from behind. 0 disables them."""
    completion_elevations_deg: tuple[float, ...] = (-45.0, 45.0)
    completion_weight: float = 1.0
    """TSDF weight of a virtual view (a real view weighs 1; 0.25 and 0.5 measured no better on data/eval)."""
    completion_min_opacity: float = 0.1
    """Completion Gaussians below this opacity are not rendered."""


def _require_skimage():
    try:
        from skimage import measure
    except ImportError as exc:  # pragma: no cover - scikit-image is in the model extra
        raise ImportError("mesh_extract.py: marching cubes needs scikit-image (pip install scikit-image)") from exc
    return measure


def _marching_cubes(field: np.ndarray, level: float, origin: np.ndarray, voxel: float, mask: np.ndarray | None = None):
    """Vertices [V,3] (frame of ``origin``; voxel (i,j,k) centre = origin + voxel * (i,j,k)) and faces [F,3],
    wound so normals point towards larger field values' opposite (outwards when inside < level)."""
    measure = _require_skimage()
    if not (field.min() < level < field.max()):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    verts, faces, _, _ = measure.marching_cubes(field, level=level, mask=mask, gradient_direction="descent")
    return origin + voxel * verts.astype(np.float64), faces.astype(np.int64)


def _trilinear(volume: np.ndarray, idx_coords: np.ndarray) -> np.ndarray:
    """Sample volume [X,Y,Z,(C)] at fractional voxel coordinates [N,3] (edge-clamped)."""
    from scipy.ndimage import map_coordinates

    if volume.ndim == 3:
        return map_coordinates(volume, idx_coords.T, order=1, mode="nearest")
    return np.stack(
        [map_coordinates(volume[..., c], idx_coords.T, order=1, mode="nearest") for c in range(volume.shape[-1])], -1
    )


def _to_trimesh(verts: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, keep_largest: bool):
    import trimesh

    vc = None
    if colors is not None:
        rgba = np.concatenate([np.clip(colors, 0, 1), np.ones((len(colors), 1))], 1)
        vc = np.round(rgba * 255).astype(np.uint8)
    mesh = trimesh.Trimesh(verts, faces, vertex_colors=vc, process=True)
    return largest_component(mesh) if keep_largest and len(mesh.faces) > 0 else mesh


def largest_component(mesh):
    """The connected part (faces joined by shared edges) with the most faces, its one-triangle and one-quad holes
    filled as ``trimesh.Trimesh.split`` fills them; the mesh itself when it is in one piece. Only that part is
    built: ``split`` builds and repairs every part of the dozens the TSDF of a predicted depth map leaves (the 4-view
    mesh 0.569 -> 0.242 s in ``bench/bench_model.py``, docs/notes/0020). Slow twin: :func:`largest_component_reference`."""
    from trimesh import graph

    parts = graph.connected_components(
        edges=mesh.face_adjacency, nodes=np.arange(len(mesh.faces)), min_len=1, engine="scipy"
    )
    if len(parts) <= 1:
        return mesh
    biggest = parts[int(np.argmax([len(p) for p in parts]))]
    return mesh.submesh([biggest], only_watertight=False, repair=True)[0]


def largest_component_reference(mesh):
    """Slow twin of :func:`largest_component`: every part split off and repaired, the one with most faces kept."""
    parts = mesh.split(only_watertight=False)
    return max(parts, key=lambda m: len(m.faces)) if len(parts) > 1 else mesh


class TSDFVolume:
    """Projective TSDF over an axis-aligned grid in the first view's OpenCV frame.

    origin_cam0: [3] centre of voxel (0,0,0); voxel_size: edge length; dims: (X, Y, Z) voxel counts.
    """

    def __init__(
        self, origin_cam0: np.ndarray, voxel_size: float, dims: tuple[int, int, int], cfg: MeshConfig | None = None
    ) -> None:
        self.cfg = cfg or MeshConfig()
        self.origin = np.asarray(origin_cam0, np.float64)
        self.voxel = float(voxel_size)
        self.dims = tuple(int(d) for d in dims)
        self.trunc = self.cfg.trunc_voxels * self.voxel
        self.tsdf = np.ones(self.dims, np.float32)  # [X,Y,Z] sdf / trunc in [-1, 1]
        self.weight = np.zeros(self.dims, np.float32)  # [X,Y,Z]
        self.color = np.zeros(self.dims + (3,), np.float32)  # [X,Y,Z,3] weighted mean RGB
        self.carved = np.zeros(self.dims, bool)  # [X,Y,Z] seen to be empty by some view
        ii, jj, kk = np.meshgrid(*[np.arange(d, dtype=np.float32) for d in self.dims], indexing="ij")
        self._centres = (np.stack([ii, jj, kk], -1).reshape(-1, 3) * self.voxel + self.origin).astype(
            np.float32
        )  # [M,3]
        self.num_views = 0

    @classmethod
    def from_points(cls, points_cam0: np.ndarray, cfg: MeshConfig | None = None) -> TSDFVolume:
        """Grid covering points [N,3] plus ``cfg.margin``, ``cfg.resolution`` voxels along the longest side."""
        cfg = cfg or MeshConfig()
        pts = np.asarray(points_cam0, np.float64)
        pts = pts[np.isfinite(pts).all(1)]
        if len(pts) == 0:
            raise ValueError("mesh_extract.py: no finite foreground points to size the TSDF grid")
        lo, hi = pts.min(0), pts.max(0)
        extent = float((hi - lo).max()) or 1e-3
        lo = lo - cfg.margin * extent
        hi = hi + cfg.margin * extent
        voxel = (1 + 2 * cfg.margin) * extent / cfg.resolution
        dims = tuple(int(np.ceil((h - l) / voxel)) + 1 for l, h in zip(lo, hi))
        return cls(lo, voxel, dims, cfg)

    def integrate(
        self,
        depth_z: np.ndarray,
        K_px: np.ndarray,
        cam0_from_cam: np.ndarray,
        foreground_prob: np.ndarray,
        colors_rgb: np.ndarray | None = None,
        weight: float = 1.0,
        carve: bool = True,
    ) -> None:
        """Fuse one view: depth_z [H,W] (z in its own camera frame, nan/inf = none), K_px [3,3],
        cam0_from_cam [4,4] (OpenCV), foreground_prob [H,W], colors_rgb [H,W,3] in [0, 1] or None; ``weight``
        of its observations; ``carve`` False: its background and free space do not mark voxels as seen empty
        (a virtual view rendered from a prediction sees no true background)."""
        depth_z = np.asarray(depth_z, np.float32)
        h, w = depth_z.shape
        if np.asarray(foreground_prob).shape != (h, w):
            raise ValueError(
                f"mesh_extract.py: foreground_prob shape {np.shape(foreground_prob)} != depth shape {(h, w)}"
            )
        cam_from_cam0 = frames.invert_rigid(cam0_from_cam).astype(np.float32)
        p = self._centres @ cam_from_cam0[:3, :3].T + cam_from_cam0[:3, 3]  # [M,3] in this camera
        z = p[:, 2]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        u = K_px[0, 0] * p[:, 0] / zs + K_px[0, 1] * p[:, 1] / zs + K_px[0, 2]
        v = K_px[1, 1] * p[:, 1] / zs + K_px[1, 2]
        col = np.floor(u).astype(np.int64)
        row = np.floor(v).astype(np.int64)
        inside = front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        vox = np.nonzero(inside)[0]
        r, c = row[vox], col[vox]
        d = depth_z[r, c]
        fg = (np.asarray(foreground_prob)[r, c] >= self.cfg.fg_threshold) & np.isfinite(d) & (d > 0)
        sdf = np.where(fg, d - z[vox], np.inf)  # > 0 in front of the surface
        carve_flat = self.carved.reshape(-1)
        if carve:
            carve_flat[vox[(~fg) | (sdf > self.trunc)]] = True
        upd = fg & (sdf >= -self.trunc)
        vu = vox[upd]
        tsdf_new = np.clip(sdf[upd] / self.trunc, -1.0, 1.0)
        t_flat, w_flat, c_flat = self.tsdf.reshape(-1), self.weight.reshape(-1), self.color.reshape(-1, 3)
        w_old = w_flat[vu]
        t_flat[vu] = (t_flat[vu] * w_old + weight * tsdf_new) / (w_old + weight)
        if colors_rgb is not None:
            near = np.abs(sdf[upd]) < self.trunc
            vc = vu[near]
            rgb = np.asarray(colors_rgb, np.float32)[r[upd][near], c[upd][near]]
            c_flat[vc] = (c_flat[vc] * w_old[near, None] + weight * rgb) / (w_old[near, None] + weight)
        w_flat[vu] = w_old + weight
        self.num_views += 1

    def extract(self, watertight: bool | None = None):
        """Marching cubes of the fused volume -> trimesh.Trimesh with vertex colours (first-view frame)."""
        watertight = self.cfg.watertight if watertight is None else watertight
        observed = self.weight > 0
        if watertight:
            field = np.where(observed, self.tsdf, np.where(self.carved, 1.0, -1.0)).astype(np.float32)
            field = np.pad(field, 1, constant_values=1.0)
            verts, faces = _marching_cubes(field, 0.0, self.origin - self.voxel, self.voxel)
        else:
            verts, faces = _marching_cubes(self.tsdf, 0.0, self.origin, self.voxel, mask=observed)
        colors = None
        if len(verts):
            colors = _trilinear(self.color, (verts - self.origin) / self.voxel)
        return _to_trimesh(verts, faces, colors, self.cfg.keep_largest_component or watertight)


def foreground_points_cam0(
    depth_z: np.ndarray,
    K_px: np.ndarray,
    cam0_from_cam: np.ndarray,
    foreground_prob: np.ndarray,
    fg_threshold: float = 0.5,
) -> np.ndarray:
    """Back-projected foreground pixels of all views in the first view's frame, [N,3]."""
    out = []
    for d, K, c0c, fg in zip(depth_z, K_px, cam0_from_cam, foreground_prob):
        ok = np.isfinite(d) & (d > 0) & (fg >= fg_threshold)
        pts = frames.depth_z_to_points_cam_cv(np.where(ok, d, 0.0), K)[ok]
        out.append(frames.transform_points(c0c, pts))
    return np.concatenate(out) if out else np.zeros((0, 3))


def _check_views(depth_z, K_px, cam0_from_cam, foreground_prob, colors_rgb) -> None:
    v = len(depth_z)
    if np.ndim(depth_z) != 3:
        raise ValueError(f"mesh_extract.py: depth_z must be [V,H,W], got shape {np.shape(depth_z)}")
    for name, a, tail in (("K_px", K_px, (3, 3)), ("cam0_from_cam", cam0_from_cam, (4, 4))):
        if np.shape(a) != (v,) + tail:
            raise ValueError(f"mesh_extract.py: {name} must be [{v},{tail[0]},{tail[1]}], got shape {np.shape(a)}")
    if np.shape(foreground_prob) != np.shape(depth_z):
        raise ValueError(
            f"mesh_extract.py: foreground_prob shape {np.shape(foreground_prob)} != depth_z shape {np.shape(depth_z)}"
        )
    if colors_rgb is not None and np.shape(colors_rgb) != np.shape(depth_z) + (3,):
        raise ValueError(f"mesh_extract.py: colors_rgb must be [V,H,W,3], got shape {np.shape(colors_rgb)}")


def completion_cameras(centre_cam0: np.ndarray, cfg: MeshConfig) -> np.ndarray:
    """cam0_from_cam [K,4,4] of the virtual views: view 0's camera centre (the origin) turned about the axis
    through ``centre_cam0`` along view 0's up (-Y) by ``k * 360 / completion_azimuths`` degrees (k >= 1), and
    turned from the far side up/down by ``completion_elevations_deg``; all look at the centre."""
    from scipy.spatial.transform import Rotation

    c = np.asarray(centre_cam0, np.float64)
    up = frames.IMAGE_UP_CAM_CV
    offset = -c  # centre -> view 0's camera
    out = []
    n = cfg.completion_azimuths
    for k in range(1, n):
        eye = c + Rotation.from_rotvec(up * 2 * np.pi * k / n).apply(offset)
        out.append(frames.look_at_world_from_cam_cv(eye, c, up))
    if n:
        back = Rotation.from_rotvec(up * np.pi).apply(offset)
        side = np.cross(back, up)
        side /= np.linalg.norm(side) + 1e-12
        for e in cfg.completion_elevations_deg:
            eye = c + Rotation.from_rotvec(side * np.radians(e)).apply(back)
            out.append(frames.look_at_world_from_cam_cv(eye, c, up))
    return np.asarray(out).reshape(-1, 4, 4)


def extract_mesh(
    depth_z: np.ndarray,
    K_px: np.ndarray,
    cam0_from_cam: np.ndarray,
    foreground_prob: np.ndarray,
    colors_rgb: np.ndarray | None,
    cfg: MeshConfig | None = None,
    completion=None,
):
    """TSDF-fuse V views and extract a coloured mesh (first-view OpenCV frame).

    depth_z [V,H,W] float (z in each view's camera frame; nan/inf = no surface), K_px [V,3,3],
    cam0_from_cam [V,4,4] (view 0 = identity), foreground_prob [V,H,W], colors_rgb [V,H,W,3] or None.
    ``completion``: a GaussianSet (first-view frame, e.g. the merged prediction with its query Gaussians);
    its discs (:mod:`polysense.model.reconstruction.point_splat`) are rendered from the virtual views of
    :func:`completion_cameras` and fused with ``cfg.completion_weight`` after the real views, so sides no
    input view saw get a surface too. None: the real views only.
    """
    cfg = cfg or MeshConfig()
    _check_views(depth_z, K_px, cam0_from_cam, foreground_prob, colors_rgb)
    pts = foreground_points_cam0(depth_z, K_px, cam0_from_cam, foreground_prob, cfg.fg_threshold)
    comp = None
    if completion is not None and cfg.completion_azimuths > 0 and len(completion) > 0:
        keep = completion.opacities.detach().cpu().numpy() >= cfg.completion_min_opacity
        if keep.any():
            comp = (
                completion.means.detach().double().cpu().numpy()[keep],
                completion.scales.detach().abs().amax(-1).double().cpu().numpy()[keep],
                completion.colors_rgb.detach().double().cpu().numpy()[keep],
            )
            pts = np.concatenate([pts, comp[0]])
    vol = TSDFVolume.from_points(pts, cfg)
    for i in range(len(depth_z)):
        vol.integrate(
            depth_z[i], K_px[i], cam0_from_cam[i], foreground_prob[i], None if colors_rgb is None else colors_rgb[i]
        )
    if comp is not None:
        from polysense.model.reconstruction.point_splat import splat_depth

        h, w = np.shape(depth_z)[1:]
        for T in completion_cameras(comp[0].mean(0), cfg):
            d, col = splat_depth(
                frames.transform_points(frames.invert_rigid(T), comp[0]), comp[1], comp[2], K_px[0], w, h
            )
            vol.integrate(
                d, K_px[0], T, np.isfinite(d).astype(np.float32), col, weight=cfg.completion_weight, carve=False
            )
    return vol.extract()


def write_mesh(mesh, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write ``mesh.ply`` and ``mesh.glb`` (vertex colours) into out_dir; returns their paths.

    Frames:
      * ``mesh.ply``: the mesh's own frame -- the first input camera's OpenCV frame (+X right, +Y down,
        +Z forward), exactly the frame of ``gaussians.ply``. Importers into Blender apply
        ``frames.BLENDER_FROM_CAM_CV`` to stand it upright, as for the Gaussians.
      * ``mesh.glb``: vertices are ``GLTF_FROM_WORLD @ BLENDER_FROM_CAM_CV`` applied to the PLY's, i.e.
        (x, -y, -z): the first camera's OpenGL frame (Y up). Blender's glTF importer applies
        ``WORLD_FROM_GLTF`` itself, so the imported GLB lands exactly where the PLY lands after
        ``BLENDER_FROM_CAM_CV`` (upright when the first camera looked roughly horizontally); in trimesh the
        GLB loads in glTF axes (apply ``CV_FROM_GL`` to return to the PLY frame).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"ply": out_dir / "mesh.ply", "glb": out_dir / "mesh.glb"}
    gltf_from_cam = frames.GLTF_FROM_WORLD @ frames.BLENDER_FROM_CAM_CV
    glb_mesh = mesh.copy()
    glb_mesh.apply_transform(gltf_from_cam)
    for key, m in (("ply", mesh), ("glb", glb_mesh)):
        data = m.export(file_type=key)
        write_bytes_atomic(paths[key], data if isinstance(data, bytes) else data.encode())
    return paths
