"""The result of a reconstruction (:class:`Result`) and its mesh (:func:`result_mesh`)."""

from __future__ import annotations

import dataclasses

import numpy as np

from polysense.core.cameras import Camera
from polysense.model.gaussians import GaussianSet
from polysense.model.network import ReconOutput


@dataclasses.dataclass
class Result:
    """A reconstruction. Frame: the reference view's OpenCV camera frame (the "world" of cameras.json): input
    ``reference_view``, chosen by self-consistency (model/reconstruction/reference_view.py) unless the Reconstructor is told
    ``reference="first"`` or poses are given. Per-view fields are in input order; ``cam0_from_cam[i]`` is
    reference_from_cam of input i (the identity for the reference)."""

    gaussians: GaussianSet  # merged (or the pruned pixel-aligned set when merging is off / unavailable)
    pixel_gaussians: GaussianSet  # every pixel Gaussian of every view + query Gaussians, unmerged
    cameras: list[Camera]  # per view, K in the original image's pixels, world_from_cam = cam0_from_cam
    K_model_px: np.ndarray  # [V, 3, 3] intrinsics at the model resolution
    cam0_from_cam: np.ndarray  # [V, 4, 4]
    depth_z: np.ndarray  # [V, S, S] z-depth in each view's own predicted camera
    fg_prob: np.ndarray  # [V, S, S]
    normals_cam0: np.ndarray  # [V, S, S, 3]
    colors_rgb: np.ndarray  # [V, S, S, 3] the network's input colours
    merged: bool
    timings_s: dict[str, float]
    view_trusted: np.ndarray  # [V] bool: False for views registration could not place (left out of merge and mesh)
    output: ReconOutput  # the network's output; its views in network order (input_order), row 0 = the reference
    input_order: np.ndarray | None = None  # [V] input index of each network row (None: the input order)
    poses_given: bool = False  # the views were placed by given poses (cam0_from_cam), not registered

    @property
    def reference_view(self) -> int:
        """Input index of the view whose camera frame is the output frame."""
        return 0 if self.input_order is None else int(self.input_order[0])

    def mesh_views(self) -> np.ndarray:
        """[V] bool: the views whose depth :func:`result_mesh` fuses: the placed ones (with given poses every
        view, pose-free the reference view alone)."""
        return self.view_trusted.copy()


def result_mesh(result: Result, cfg=None):
    """The mesh of a reconstruction (reference frame): TSDF fusion of :meth:`Result.mesh_views`' depth, then the
    merged Gaussians rendered from virtual views around the object as the completion
    (:func:`polysense.model.reconstruction.mesh_extract.extract_mesh`; ``cfg`` a MeshConfig). Raises ValueError when no
    foreground was predicted."""
    from polysense.model.reconstruction.mesh_extract import extract_mesh

    t = result.mesh_views()
    return extract_mesh(
        result.depth_z[t],
        result.K_model_px[t],
        result.cam0_from_cam[t],
        result.fg_prob[t],
        result.colors_rgb[t],
        cfg,
        completion=result.gaussians,
    )
