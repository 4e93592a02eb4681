"""``tsdf-gt``: TSDF fusion of the ground-truth depth with the ground-truth poses, the ceiling of the comparison
(what a perfect per-view depth and pose estimate gives once fused).

It is the repository's TSDF (:func:`polysense.model.reconstruction.mesh_extract.extract_mesh`, no completion
views, watertight: see :class:`TsdfGtConfig`) run in the world frame: the fused views' ``cam0_from_cam`` are
their ``world_from_cam``, so the grid and the mesh are in world coordinates. The mesh is sampled by area (the evaluation protocol's rule).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from polysense.model.evaluation.baselines.interface import BaselineInput, BaselineOutput


@dataclasses.dataclass(frozen=True)
class TsdfGtConfig:
    resolution: int = 128
    """TSDF voxels along the longest side of the fused points' bounds (exact depth supports fine grids)."""
    points: int = 16384
    """Area-uniform samples of the extracted mesh."""
    watertight: bool = True
    """The TSDF's space-carving fill (MeshConfig.watertight). Without it the open extraction leaves sheets at the
    back of the truncation band: on a sphere's exact depth from 8 views, 10 % of the mesh samples lie 0.02-0.025
    off the sphere at 128^3 (0.0097 at most with the fill). With 1-2 views the fill closes the unseen side at
    the grid's boundary (a cap, counted against precision)."""


def run(views: BaselineInput, cfg: TsdfGtConfig = TsdfGtConfig()) -> BaselineOutput:
    """Fuse every view's ground-truth depth (foreground = finite depth) and sample the mesh (world frame)."""
    from polysense.model.evaluation.metrics import sample_mesh_points
    from polysense.model.reconstruction.mesh_extract import MeshConfig, extract_mesh

    views.require("depth_z", "world_from_cam")
    depth = np.asarray(views.depth_z, np.float32)
    fg = np.isfinite(depth) & (depth > 0)
    if not fg.any():
        return BaselineOutput.failure("empty", "no finite ground-truth depth in any view")
    mesh = extract_mesh(
        np.where(fg, depth, np.inf),
        np.asarray(views.K_px, np.float64),
        np.asarray(views.world_from_cam, np.float64),
        fg.astype(np.float32),
        None,
        MeshConfig(resolution=cfg.resolution, completion_azimuths=0, watertight=cfg.watertight),
    )
    if len(mesh.faces) == 0:
        return BaselineOutput.failure("empty", "the fused TSDF has no zero crossing")
    pts, nrm = sample_mesh_points(mesh, cfg.points, np.random.default_rng(views.seed))
    return BaselineOutput(
        pts, "world", normals=nrm, extra={"mesh_vertices": int(len(mesh.vertices)), "mesh_faces": int(len(mesh.faces))}
    )
