"""Inference: images -> Gaussians (merged and pixel-aligned), cameras, per-view maps, and files on disk.

    polysense reconstruct a.png b.jpg -o out/ [--checkpoint PATH] [--max-gaussians N] [--no-merge] [--progress-jsonl]

Image preparation (the training recipe, see model/training/data.py): load as sRGB in [0, 1] (core/image_io.py),
composite RGBA over the fixed grey background, pad to a square with that grey, box-resize to the model's
``image_size``. Extra sensor channels of a multi-sensor checkpoint are zero (no sensor data at inference).
Predicted intrinsics are mapped back to each original image's pixel grid (undoing the resize and padding).

Stages of :meth:`Reconstructor.add_views`: with two or more views and no given poses, the reference view
(model/reconstruction/reference_view.py: every view reconstructed alone and mirrored, the most self-consistent one becomes
the output frame and the network's first view) -> network (own-frame geometry per view, poses,
queries) -> poses of the other views by test-time registration (model/reconstruction/view_alignment.py; skipped when ``cam0_from_cam`` is
given) -> views registration could not place are left out of merging and the mesh -> with given poses,
silhouette carving (model/reconstruction/silhouette.py); with registered poses, the cross-view consistency filter
(merge.consistency_filter) -> merging (model/reconstruction/merge.py). ``report.json`` lists each view's registration
(method, score, silhouette cost, trusted) and the views left out. ``Reconstructor(incremental=True)``
runs each view through the network alone, so ``add_views`` processes only the new views (see its attribute).

Outputs of :func:`reconstruct_files`: ``gaussians.ply`` (standard 3DGS layout), ``cameras.json`` (dataset
convention; the world is the reference camera's OpenCV frame, ``report.json``'s ``reference_view``), ``mesh.glb`` / ``mesh.ply`` (vertex
colours, when ``polysense.model.reconstruction.mesh_extract`` is importable; :func:`result_mesh`: with registered poses the TSDF
takes only the reference view's depth, with given poses every view's), ``report.json`` (timings per stage, counts,
peak memory, device, whether merging ran). With merging disabled or unavailable the written PLY is the
pixel-aligned + query set without Gaussians below opacity 0.02 (mostly background pixels).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format, frames
from polysense.core.cameras import Camera
from polysense.core.image_io import composite_on_background, load_image
from polysense.model import checkpoint as ckpt
from polysense.model.gaussians import GaussianSet
from polysense.model.network import (
    ModelConfig,
    ReconNet,
    ReconOutput,
    concat_views,
    forward_views_separately,
    pixel_gaussian_set,
    with_poses,
)
from polysense.model.reconstruction import known_poses
from polysense.model.reconstruction.hull_fusion import HullFusionConfig, fuse_into_hull
from polysense.model.training.data import FIXED_BACKGROUND_RGB, resize_area

ImageInput = str | os.PathLike | np.ndarray | tuple[np.ndarray, np.ndarray | None]
Progress = Callable[[str, float], None]
UNMERGED_MIN_OPACITY = 0.02
_MIN_CARVE_PIXELS = 10


@dataclasses.dataclass
class PreparedView:
    """One input image after compositing, padding and resizing (what the network sees)."""

    image: np.ndarray  # [S, S, 3] sRGB in [0, 1]
    width: int  # original width (px)
    height: int  # original height (px)
    pad_left: int
    pad_top: int
    side: int  # padded square side in original pixels
    source: str  # file path or "<array i>"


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

    def mesh_views(self, registered: bool = False) -> np.ndarray:
        """[V] bool: the views whose depth :func:`result_mesh` fuses. With given poses every placed view; with
        registered (estimated) poses only the reference view, unless ``registered``: a misplaced view's depth
        both adds a wrong surface and carves free space through the right one, while the merged Gaussians
        (fused into the mesh as the completion) have already kept only what agrees with the reference view."""
        keep = self.view_trusted.copy()
        if not (self.poses_given or registered):
            keep &= np.arange(len(keep)) == self.reference_view
        return keep


def prepare_view(img: ImageInput, size: int, index: int = 0) -> PreparedView:
    """Load/composite/pad/resize one image (path, [H,W,3|4] array in [0,1], or (rgb, alpha))."""
    if isinstance(img, (str, os.PathLike)):
        rgb, alpha = load_image(img)
        source = str(img)
    elif isinstance(img, tuple):
        rgb, alpha = np.asarray(img[0], np.float32), img[1]
        source = f"<array {index}>"
    else:
        arr = np.asarray(img, dtype=np.float32)
        if arr.ndim == 2:
            arr = np.repeat(arr[..., None], 3, -1)
        if arr.ndim != 3 or arr.shape[2] not in (3, 4):
            raise ValueError(f"model/reconstruction/reconstruct.py: image {index} must be [H,W,3|4], got {arr.shape}")
        rgb, alpha = arr[..., :3], (arr[..., 3] if arr.shape[2] == 4 else None)
        source = f"<array {index}>"
    rgb = np.clip(np.nan_to_num(rgb, nan=0.0), 0.0, 1.0)
    rgb = composite_on_background(rgb, None if alpha is None else np.clip(alpha, 0, 1), FIXED_BACKGROUND_RGB)
    h, w = rgb.shape[:2]
    side = max(h, w)
    left, top = (side - w) // 2, (side - h) // 2
    canvas = np.empty((side, side, 3), np.float32)
    canvas[:] = np.asarray(FIXED_BACKGROUND_RGB, np.float32)
    canvas[top : top + h, left : left + w] = rgb
    return PreparedView(resize_area(canvas, size), w, h, left, top, side, source)


class Reconstructor:
    """Holds a loaded model; ``reconstruct(images)`` runs it, ``add_views(images)`` extends the last result."""

    def __init__(
        self,
        checkpoint: str | os.PathLike | None = None,
        device: str | torch.device = "cpu",
        merge: bool = True,
        max_gaussians: int | None = None,
        model: ReconNet | None = None,
        align_views: bool = True,
        consistency_footprints: float = 1.0,
        carve_dilate_px: int | None = 2,
        align_config=None,
        incremental: bool = False,
        reference: str = "consensus",
        reference_config=None,
    ) -> None:
        if model is not None:
            self.model, self.cfg = model.eval(), model.cfg
        else:
            self.model, self.cfg = ckpt.load_model(checkpoint, device)
        self.device = torch.device(device)
        self.merge, self.max_gaussians = merge, max_gaussians
        self.align_views = align_views
        """Re-estimate views 1..V-1's poses by registering their own-frame points (model/reconstruction/view_alignment.py)."""
        self.consistency_footprints = consistency_footprints
        """Before merging, drop Gaussians of views >= 1 farther than this many footprints from view 0's and the
        query Gaussians (merge.consistency_filter; 0 disables). Applies to registered (estimated) poses only:
        with given poses the silhouette carving does this job better (measured, docs/model_training.md).
        1.0 chosen on data/eval: F@0.05 at 1/2/4/8 views 0.656/0.650/0.656/0.652 and 1.55x the 1-view count at 8
        views, against 0.656/0.644/0.650/0.641 and 2.19x at 2.0 (0.5: 0.656/0.652/0.654/0.656, 1.23x, but mesh
        F@0.05 at 8 views 0.464 against 0.474 at 1.0 and 0.494 at 2.0)."""
        self.align_config = align_config
        """Registration settings (polysense.model.reconstruction.view_alignment.AlignConfig; None = its defaults)."""
        self.carve_dilate_px = carve_dilate_px
        """Multi-view silhouette carving before merging (model/reconstruction/silhouette.py): Gaussians that project onto the
        predicted background of another view, its mask grown by this many pixels, are dropped; so are views
        that registration could not place (``trusted`` False). None disables both. Runs with given poses
        (``reconstruct(..., cam0_from_cam=...)``) only: with the shipped model's registered poses it lowered the
        F-score (misregistered views carve away true surface), with ground-truth poses it raised F@0.05 at 8 views from 0.614 (no carving) to 0.710 (data/eval,
        docs/fusion_sweep.sh)."""
        self.hull_fusion = HullFusionConfig()
        """With given poses and two or more views, each view's point map is moved into the visual hull of the
        other views' predicted masks (model/reconstruction/hull_fusion.py) instead of being carved by it; None
        restores the silhouette carving (``carve_dilate_px``)."""
        self.incremental = incremental
        """Views run through the network one at a time (each a single-view input; view 0's pass gives the
        query Gaussians), so :meth:`add_views` costs only the new views: network, registration of the new
        views against view 0, the queries and the views placed so far, the consistency filter, and an
        :class:`~polysense.model.reconstruction.merge.IncrementalMerger` update. The joint default lets views attend to each
        other: measured +0.005 F@0.05 at 8 views on data/test (0.674 against 0.669), at the cost of
        rerunning every view on each call. Registered poses only (``cam0_from_cam`` needs the joint path)."""
        if reference not in ("consensus", "first"):
            raise ValueError(
                f"model/reconstruction/reconstruct.py: reference must be 'consensus' or 'first', got {reference!r}"
            )
        self.reference = reference
        """Which view's frame is the output frame (joint path without given poses): "consensus" picks the view
        whose single-view reconstruction is the most self-consistent: closest to the other views' and to that of
        its own mirrored image (model/reconstruction/reference_view.py; measured in docs/model_training.md), "first" keeps the
        first input. With given poses, with one view and in the incremental mode it is always the first."""
        self.reference_config = reference_config
        """model.reference_view.ReferenceConfig (None = its defaults)."""
        self.reference_info: dict = {}
        """The last choice (report.json's ``reference``): the chosen input view and, per view, its foreground
        pixels, mean shape distance to the other candidates and mirror distance (None: not a candidate)."""
        self._own: ReconOutput | None = None  # incremental state: own-frame outputs of all views so far
        self._poses: np.ndarray | None = None
        self._merger = None
        self.alignment_info: list[dict] = []
        self.views: list[PreparedView] = []

    @property
    def model_config(self) -> ModelConfig:
        return self.cfg

    def reconstruct(
        self,
        images: Sequence[ImageInput],
        progress: Progress | None = None,
        cam0_from_cam: np.ndarray | None = None,
        pose_scale: float | None = 1.0,
    ) -> Result:
        """Reconstruct from these images; forgets earlier views. The output frame is the reference view's (see
        the ``reference`` attribute; the first image with ``reference="first"`` or given poses).

        ``cam0_from_cam`` [V,4,4] (optional): known relative poses (OpenCV; model/reconstruction/known_poses.py reads them
        from a file); they replace the network's poses and the registration. The evaluation uses it for its
        ground-truth-pose upper bound (``--oracle-poses``). ``pose_scale`` multiplies their translations:
        1.0 when they are in the dataset's units (normalized objects, largest side 1: the model predicts at
        that scale), None to fit it (:func:`polysense.model.reconstruction.known_poses.fit_translation_scale`)."""
        if len(images) == 0:
            raise ValueError("model/reconstruction/reconstruct.py: reconstruct needs at least one image")
        self.views = []
        self._own = self._poses = self._merger = None
        return self.add_views(images, progress, cam0_from_cam, pose_scale)

    def add_views(
        self,
        images: Sequence[ImageInput],
        progress: Progress | None = None,
        cam0_from_cam: np.ndarray | None = None,
        pose_scale: float | None = 1.0,
    ) -> Result:
        """Add views and return the updated reconstruction (view 0 stays the reference frame).

        The network attends jointly over all views, so it reruns on every view so far; merging then runs on
        the new pixel set. (Hook for incremental merging: see polysense.model.reconstruction.merge.IncrementalMerger.)
        ``cam0_from_cam``: known poses of *all* views so far (see :meth:`reconstruct`).
        """
        progress = progress or (lambda stage, frac: None)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        progress("load_images", 0.0)
        start = len(self.views)
        for i, img in enumerate(images):
            self.views.append(prepare_view(img, self.cfg.image_size, start + i))
            progress("load_images", (i + 1) / len(images))
        timings["load_images"] = time.perf_counter() - t0
        if self.incremental:
            if cam0_from_cam is not None:
                raise ValueError(
                    "model/reconstruction/reconstruct.py: incremental=True registers the views; give known poses "
                    "to a Reconstructor with incremental=False"
                )
            return self._add_incremental(start, progress, timings)

        order = np.arange(len(self.views))
        self.reference_info = {}
        if self.reference == "consensus" and cam0_from_cam is None and len(self.views) > 1:
            t0 = time.perf_counter()
            progress("reference_view", 0.0)
            order = self._consensus_order()
            self.views = [self.views[i] for i in order]  # network order: the reference first
            timings["reference_view"] = time.perf_counter() - t0
            progress("reference_view", 1.0)
        try:
            return self._add_joint(progress, timings, cam0_from_cam, pose_scale, order)
        finally:
            inverse = np.argsort(order)
            self.views = [self.views[k] for k in inverse]  # back to input order
            for rec in self.alignment_info:
                rec["view"] = int(order[rec["view"]])

    def _consensus_order(self) -> np.ndarray:
        """Network order with the consensus reference first (the others keep their input order)."""
        from polysense.model.reconstruction import reference_view as rv

        cfg = self.reference_config or rv.ReferenceConfig()
        x = self._network_input(self.views)[0]  # [V, C, S, S]
        v = len(self.views)
        with torch.inference_mode():  # every view alone, and mirrored left-right: [2V, 1, ...]
            single = self.model(torch.cat([x, torch.flip(x, dims=[-1])])[:, None])
        fg_px = [int((single.fg_prob[b, 0] > 0.5).sum()) for b in range(v)]
        cand = rv.candidate_views(np.asarray(fg_px), cfg)

        def merged(b: int) -> GaussianSet:
            g, _ = self._merge(
                pixel_gaussian_set(single, b).detach().to("cpu"), lambda s, f: None, self.consistency_footprints, {}
            )
            return g

        clouds, mirror = [], []
        for b in (int(c) for c in cand):
            g, g_mirrored = merged(b), merged(b + v)
            means, weights = g.means.double().numpy(), g.opacities.double().numpy()
            rng = np.random.default_rng(zlib.crc32(means.tobytes()))  # seeded by content: input order does not matter
            try:
                clouds.append(rv.normalized_cloud(means, weights, cfg.max_points, rng))
            except ValueError:
                clouds.append(None)
            mirror.append(rv.mirror_distance(means, weights, g_mirrored.means.double().numpy()))
        D = rv.distance_matrix(clouds, cfg)
        r = int(cand[rv.choose_reference(D, np.asarray(fg_px)[cand], np.asarray(mirror))])
        mean_d = np.full(v, np.nan)
        mean_d[cand] = D.sum(1) / max(len(cand) - 1, 1)
        mirror_all = np.full(v, np.nan)
        mirror_all[cand] = mirror

        def rounded(a):
            return [None if not np.isfinite(x) else round(float(x), 5) for x in a]

        self.reference_info = {
            "reference_view": r,
            "foreground_px": fg_px,
            "mean_shape_distance": rounded(mean_d),
            "mirror_distance": rounded(mirror_all),
        }
        return np.array([r] + [i for i in range(v) if i != r])

    def _add_joint(
        self,
        progress: Progress,
        timings: dict[str, float],
        cam0_from_cam: np.ndarray | None,
        pose_scale: float | None,
        order: np.ndarray,
    ) -> Result:
        """The joint path of :meth:`add_views` on ``self.views`` in network order (input ``order[k]`` is row k)."""
        t0 = time.perf_counter()
        progress("network", 0.0)
        with torch.inference_mode():
            out = self.model(self._network_input(self.views))
        timings["network"] = time.perf_counter() - t0
        progress("network", 1.0)
        self.alignment_info = []
        if cam0_from_cam is not None:
            T = np.asarray(cam0_from_cam, np.float64)
            if T.shape != (len(self.views), 4, 4):
                raise ValueError(
                    f"model/reconstruction/reconstruct.py: cam0_from_cam must be [{len(self.views)}, 4, 4], got {T.shape}"
                )
            t0 = time.perf_counter()
            scale, disagreement = _pose_scale(out, T) if pose_scale is None else (float(pose_scale), None)
            timings["pose_scale"] = time.perf_counter() - t0
            out = with_poses(out, torch.from_numpy(known_poses.scale_translations(T, scale))[None])
            self.alignment_info = [
                {
                    "view": i,
                    "method": "given",
                    "trusted": True,
                    "pose_scale": scale,
                    **({"silhouette_cost": disagreement} if disagreement is not None else {}),
                }
                for i in range(len(self.views))
            ]
        elif self.align_views and len(self.views) > 1:
            t0 = time.perf_counter()
            progress("align_views", 0.0)
            out, self.alignment_info = _realign_views(out, self.align_config)
            timings["align_views"] = time.perf_counter() - t0
            progress("align_views", 1.0)

        fuse = cam0_from_cam is not None and len(self.views) > 1 and self.hull_fusion is not None
        if fuse:
            t0 = time.perf_counter()
            out, hull_keep = self._fuse_into_hull(out)
            timings["hull_fusion"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        with torch.inference_mode():
            pixel_set = pixel_gaussian_set(out, 0).detach().to("cpu")
        timings["pixel_set"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        given = cam0_from_cam is not None
        trusted = self._trusted(len(self.views))
        usable = pixel_set if trusted.all() else self._trusted_only(pixel_set)  # unplaced views add nothing
        if fuse:
            carved = pixel_set.index(hull_keep)
        else:
            carving = len(self.views) > 1 and self.carve_dilate_px is not None and given
            carved = self._carve(usable, out) if carving else usable
        timings["carve"] = time.perf_counter() - t0
        gaussians, merged = self._merge(carved, progress, 0.0 if given else self.consistency_footprints, timings)
        return self._result(out, gaussians, pixel_set, merged, timings, order)

    def _network_input(self, views: list[PreparedView]) -> torch.Tensor:
        x = torch.from_numpy(np.stack([v.image for v in views])).permute(0, 3, 1, 2)[None]  # [1, V, 3, S, S]
        if self.cfg.in_channels > 3:
            x = torch.cat([x, torch.zeros(1, x.shape[1], self.cfg.in_channels - 3, *x.shape[3:])], 2)
        return x.to(self.device)

    def _add_incremental(self, start: int, progress: Progress, timings: dict[str, float]) -> Result:
        """:meth:`add_views` with ``incremental``: only views ``start ..`` go through the network and the
        registration; their Gaussians are filtered against view 0 + queries and folded into the merged set."""
        from polysense.model.reconstruction.merge import (
            IncrementalMerger,
            MergeConfig,
            consistency_filter,
            prune_gaussians,
        )

        t0 = time.perf_counter()
        progress("network", 0.0)
        with torch.inference_mode():
            new = forward_views_separately(self.model, self._network_input(self.views[start:]))
        own = new if self._own is None else concat_views([self._own, new])
        self._own = own
        timings["network"] = time.perf_counter() - t0
        progress("network", 1.0)
        v = len(self.views)
        t0 = time.perf_counter()
        if v > 1 and self.align_views:  # own's poses are the identity (concat_views): the network-pose hypothesis
            prev = self._poses if self._poses is not None else np.repeat(np.eye(4)[None], v, 0)
            out, info = _realign_views(
                own,
                self.align_config,
                start=max(start, 1),
                fixed_poses=prev,
                fixed_trusted=self._trusted(v),
                view_seed=0,
            )
        else:
            out, info = own, [{"view": i, "method": "identity", "trusted": i == 0} for i in range(v)]
        self._poses = out.cam0_from_cam[0].double().cpu().numpy()
        old = {rec["view"]: rec for rec in self.alignment_info}
        self.alignment_info = [old[r["view"]] if r.get("method") == "fixed" and r["view"] in old else r for r in info]
        timings["align_views"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        with torch.inference_mode():
            pixel_set = pixel_gaussian_set(out, 0).detach().to("cpu")
        timings["pixel_set"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        vi = pixel_set.view_index
        if not self.merge:  # the unmerged output of every view so far, as the joint path writes it
            gaussians, _ = self._merge(self._trusted_only(pixel_set), progress, 0.0, timings)
            return self._result(out, gaussians, pixel_set, False, timings)
        progress("merge", 0.0)
        mcfg = MergeConfig(max_count=self.max_gaussians)
        is_new = (vi >= start) | ((vi < 0) & (start == 0))  # queries arrive with view 0
        fresh = prune_gaussians(self._trusted_only(pixel_set.index(is_new)), mcfg)
        if start > 0 and self.consistency_footprints > 0:  # against view 0 + queries, as in the joint path
            ref = prune_gaussians(pixel_set.index(vi <= 0), mcfg)
            both = consistency_filter(GaussianSet.cat([ref, fresh]), self.consistency_footprints)
            fresh = both.index(both.view_index >= start)
        elif self.consistency_footprints > 0:
            fresh = consistency_filter(fresh, self.consistency_footprints)
        timings["consistency_filter"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if self._merger is None:
            self._merger = IncrementalMerger(mcfg)
        gaussians = self._merger.add(fresh)
        timings["merge"] = time.perf_counter() - t0
        progress("merge", 1.0)
        return self._result(out, gaussians, pixel_set, True, timings)

    def _result(
        self,
        out: ReconOutput,
        gaussians: GaussianSet,
        pixel_set: GaussianSet,
        merged: bool,
        timings: dict[str, float],
        order: np.ndarray | None = None,
    ) -> Result:
        """The Result of ``out`` (views in network order, ``self.views`` alike); per-view fields and the
        Gaussians' view indices are put back in input order (network row k is input ``order[k]``)."""
        S = self.cfg.image_size
        cam0_from_cam = out.cam0_from_cam[0].double().cpu().numpy()
        K_model = model_intrinsics(out)
        cams = []
        for v, pv in enumerate(self.views):
            K_orig = frames.crop_K(frames.scale_K(K_model[v], pv.side / S, pv.side / S), pv.pad_left, pv.pad_top)
            R = cam0_from_cam[v, :3, :3]
            U, _, Vt = np.linalg.svd(R)  # re-orthonormalize (float32 network output)
            T = cam0_from_cam[v].copy()
            T[:3, :3] = U @ Vt
            cams.append(Camera(K_orig, T, pv.width, pv.height))
        depth = out.points_own[0, ..., 2].double().cpu().numpy()  # [V, S, S] z in each view's own camera
        identity = order is None or bool((np.asarray(order) == np.arange(len(order))).all())
        inv = None if identity else np.argsort(order)
        back = (lambda a: a) if identity else (lambda a: a[inv])  # noqa: E731
        return Result(
            gaussians=gaussians if identity else _relabel_views(gaussians, order),
            pixel_gaussians=pixel_set if identity else _relabel_views(pixel_set, order),
            cameras=cams if identity else [cams[k] for k in inv],
            K_model_px=back(K_model),
            cam0_from_cam=back(cam0_from_cam),
            depth_z=back(depth.astype(np.float32)),
            fg_prob=back(out.fg_prob[0].float().cpu().numpy()),
            normals_cam0=back(out.normals_cam0[0].float().cpu().numpy()),
            colors_rgb=back(np.stack([v.image for v in self.views]).astype(np.float32)),
            merged=merged,
            timings_s=timings,
            output=out,
            view_trusted=back(self._trusted(len(self.views))),
            input_order=None if identity else np.asarray(order),
            poses_given=any(rec.get("method") == "given" for rec in self.alignment_info),
        )

    def _trusted_only(self, g: GaussianSet) -> GaussianSet:
        """``g`` without the Gaussians of views registration could not place (query Gaussians stay)."""
        trusted = torch.from_numpy(self._trusted(len(self.views)))
        vi = g.view_index
        return g.index((vi < 0) | trusted[vi.clamp_min(0)])

    def _trusted(self, v: int) -> np.ndarray:
        trusted = np.ones(v, bool)
        for rec in self.alignment_info:
            trusted[rec["view"]] = rec.get("trusted", True)
        return trusted

    def _fuse_into_hull(self, out: ReconOutput) -> tuple[ReconOutput, torch.Tensor]:
        """Known poses: each view's point map moved along its pixel rays into the visual hull of the other views'
        predicted masks (model/reconstruction/hull_fusion.py; Gaussian scales follow the distance). Returns the
        fused output and keep [V*H*W + Q] in ``pixel_gaussian_set`` order: foreground pixels whose ray misses
        the hull, background pixels and query Gaussians outside it are dropped (views with an almost empty
        predicted mask do not vote)."""
        v, H, W = out.points_own.shape[1:4]
        fg_all = out.fg_prob[0].float().cpu().numpy() > 0.5
        views = np.flatnonzero(fg_all.reshape(v, -1).sum(1) >= _MIN_CARVE_PIXELS)
        slot = np.full(v, -1)
        slot[views] = np.arange(len(views))
        src = np.where(fg_all, slot[:, None, None], -1).reshape(-1)  # -1: tested as a point, never moved
        means = np.concatenate(
            [out.points_cam0[0].double().cpu().numpy().reshape(-1, 3), out.query_means[0].double().cpu().numpy()]
        )
        src = np.concatenate([src, np.full(out.query_means.shape[1], -1)])
        T = out.cam0_from_cam[0].double().cpu().numpy()[views]
        _, keep, ratio = fuse_into_hull(means, src, T, model_intrinsics(out)[views], fg_all[views], self.hull_fusion)
        r = torch.from_numpy(ratio[: v * H * W].reshape(1, v, H, W, 1)).to(out.points_own)
        fused = dataclasses.replace(out, points_own=out.points_own * r, pixel_scales=out.pixel_scales * r)
        return with_poses(fused, out.cam0_from_cam), torch.from_numpy(keep)

    def _carve(self, g: GaussianSet, out: ReconOutput) -> GaussianSet:
        """Drop untrusted views' Gaussians, then everything outside a trusted view's (grown) silhouette (views
        with an almost empty predicted mask, e.g. a black image, do not vote)."""
        from polysense.model.reconstruction.silhouette import silhouette_keep

        v = out.points_own.shape[1]
        trusted = self._trusted(v)
        view = g.view_index.cpu().numpy()
        keep = (view < 0) | trusted[np.clip(view, 0, v - 1)]
        fg_all = out.fg_prob[0].float().cpu().numpy() > 0.5
        votes = trusted & (fg_all.reshape(v, -1).sum(1) >= _MIN_CARVE_PIXELS)  # an empty mask would erase everything
        views = np.flatnonzero(votes)
        fg = fg_all[views]
        T = out.cam0_from_cam[0].double().cpu().numpy()[views]
        K = model_intrinsics(out)[views]
        src = np.full(len(view), -2)  # index into `views` (-1: queries, -2: a dropped view)
        for j, vi in enumerate(views):
            src[view == vi] = j
        src[view < 0] = -1
        keep &= silhouette_keep(g.means.double().cpu().numpy(), T, K, fg, src, dilate_px=int(self.carve_dilate_px))
        return g.index(torch.from_numpy(keep))

    def _merge(
        self, pixel_set: GaussianSet, progress: Progress, consistency_footprints: float, timings: dict[str, float]
    ) -> tuple[GaussianSet, bool]:
        """Prune + consistency filter (``timings["consistency_filter"]``), then merging (``timings["merge"]``);
        with merging off or unavailable, the pruned pixel-aligned set (all of it in ``timings["merge"]``)."""
        t0 = time.perf_counter()
        progress("merge", 0.0)
        try:
            from polysense.model.reconstruction.merge import MergeConfig, apply_budget, merge_gaussians
        except ImportError:
            merge_gaussians = None
        if self.merge and merge_gaussians is not None:
            from polysense.model.reconstruction.merge import consistency_filter, prune_gaussians

            mcfg = MergeConfig(max_count=self.max_gaussians)
            pruned = prune_gaussians(
                pixel_set, mcfg
            )  # transparent background pixels first: the filter's kd-tree is the cost
            consistent = consistency_filter(pruned, consistency_footprints) if consistency_footprints > 0 else pruned
            timings["consistency_filter"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            g = merge_gaussians(consistent, mcfg)
            timings["merge"] = time.perf_counter() - t0
            progress("merge", 1.0)
            return g, True
        g = pixel_set.index(pixel_set.opacities >= UNMERGED_MIN_OPACITY)
        if self.max_gaussians is not None and len(g) > self.max_gaussians:
            if merge_gaussians is not None:
                g = apply_budget(g, self.max_gaussians)
            else:
                g = g.index(torch.argsort(g.opacities * g.confidence, descending=True)[: self.max_gaussians])
        timings["merge"] = time.perf_counter() - t0
        progress("merge", 1.0)
        return g, False


def _relabel_views(g: GaussianSet, order: np.ndarray) -> GaussianSet:
    """``g`` with view indices from network rows to input indices (query Gaussians keep -1)."""
    vi = g.view_index
    lut = torch.as_tensor(np.asarray(order), dtype=vi.dtype, device=vi.device)
    return dataclasses.replace(g, view_index=torch.where(vi >= 0, lut[vi.clamp_min(0)], vi))


def _realign_views(out: ReconOutput, cfg=None, **incremental) -> tuple[ReconOutput, list[dict]]:
    """Replace the network's poses of views 1..V-1 by registered ones (the own-frame geometry moves along).
    ``incremental``: align_views's start / fixed_poses / fixed_trusted / view_seed (the incremental mode)."""
    from polysense.model.reconstruction.view_alignment import AlignConfig, align_views

    T_pred = out.cam0_from_cam[0].double().cpu().numpy()  # [V, 4, 4]
    own = out.points_own[0].double().cpu().numpy()  # [V, H, W, 3]
    cfg = cfg or AlignConfig()
    q_keep = out.query_opacity[0].cpu().numpy() >= cfg.query_min_opacity
    T_new, info = align_views(
        own,
        out.fg_prob[0].cpu().numpy(),
        T_pred,
        out.query_means[0].double().cpu().numpy()[q_keep],
        cfg=cfg,
        K_px=model_intrinsics(out),
        **incremental,
    )
    return with_poses(out, torch.from_numpy(T_new)[None]), info


def _pose_scale(out: ReconOutput, cam0_from_cam: np.ndarray) -> tuple[float, float]:
    """Fitted translation scale of given poses (known_poses.fit_translation_scale on the predicted foreground
    points, view 0's points + the query Gaussians as its reference, masks grown by 1 px as in registration)."""
    from polysense.model.reconstruction.silhouette import dilate_masks
    from polysense.model.reconstruction.view_alignment import AlignConfig

    acfg = AlignConfig()
    own = out.points_own[0].double().cpu().numpy()
    fg = out.fg_prob[0].cpu().numpy() > acfg.fg_threshold
    q_keep = out.query_opacity[0].cpu().numpy() >= acfg.query_min_opacity
    reference = np.concatenate([own[0][fg[0]], out.query_means[0].double().cpu().numpy()[q_keep]])
    return known_poses.fit_translation_scale(
        cam0_from_cam,
        [own[i][fg[i]] for i in range(len(own))],
        reference,
        model_intrinsics(out),
        dilate_masks(fg, acfg.silhouette_dilate_px),
    )


def result_mesh(result: Result, cfg=None, registered_views: bool = False):
    """The mesh of a reconstruction (reference frame): TSDF fusion of :meth:`Result.mesh_views`' depth, then the
    merged Gaussians rendered from virtual views around the object as the completion
    (:func:`polysense.model.reconstruction.mesh_extract.extract_mesh`; ``cfg`` a MeshConfig). Raises ValueError when no
    foreground was predicted."""
    from polysense.model.reconstruction.mesh_extract import extract_mesh

    t = result.mesh_views(registered_views)
    return extract_mesh(
        result.depth_z[t],
        result.K_model_px[t],
        result.cam0_from_cam[t],
        result.fg_prob[t],
        result.colors_rgb[t],
        cfg,
        completion=result.gaussians,
    )


def model_intrinsics(out: ReconOutput, item: int = 0) -> np.ndarray:
    """Predicted K [V, 3, 3] at the network's pixel grid (fx = fy = focal_frac x width, centred principal point)."""
    S = out.points_own.shape[-2]
    focal = out.focal_frac[item].double().cpu().numpy() * S
    return np.stack([np.array([[f, 0, S / 2], [0, f, S / 2], [0, 0, 1.0]]) for f in focal])


def write_ply(path: Path, g: GaussianSet) -> Path:
    """3DGS PLY through polysense.core.gaussian_ply."""
    from polysense.core.gaussian_ply import write_gaussian_ply

    n = lambda t: t.detach().cpu().double().numpy()  # noqa: E731
    quats = n(g.quats_wxyz)
    quats = quats / np.linalg.norm(quats, axis=1, keepdims=True).clip(1e-12)
    return write_gaussian_ply(
        path,
        n(g.means),
        np.clip(n(g.scales), 1e-7, None),
        quats,
        np.clip(n(g.opacities), 1e-6, 1 - 1e-6),
        np.clip(n(g.colors_rgb), 0, 1),
    )


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def reconstruct_files(
    image_paths: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    checkpoint: str | os.PathLike | None = None,
    outputs: Sequence[str] = ("gaussians", "mesh", "cameras"),
    max_gaussians: int | None = None,
    merge: bool = True,
    progress: Progress | None = None,
    device: str = "cpu",
    reconstructor: Reconstructor | None = None,
    watertight_mesh: bool = False,
    consistency_footprints: float = 1.0,
    poses: str | os.PathLike | None = None,
    pose_scale: float | None = 1.0,
    reference: str = "consensus",
) -> dict[str, str]:
    """Reconstruct ``image_paths`` into ``out_dir``; returns ``{output name: written path}`` (report included).

    ``poses``: a cameras.json / transforms.json with every image's pose (model/reconstruction/known_poses.py), used instead of
    the registration; ``pose_scale`` multiplies its translations (None: fitted).
    ``reference``: "consensus" or "first" (:class:`Reconstructor`; ignored when ``reconstructor`` is given)."""
    unknown = set(outputs) - {"gaussians", "mesh", "cameras"}
    if unknown:
        raise ValueError(
            f"model/reconstruction/reconstruct.py: unknown outputs {sorted(unknown)}; expected gaussians, mesh, cameras"
        )
    progress = progress or (lambda stage, frac: None)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    progress("load_model", 0.0)
    rec = reconstructor or Reconstructor(
        checkpoint,
        device=device,
        merge=merge,
        max_gaussians=max_gaussians,
        reference=reference,
    )
    rec.merge, rec.max_gaussians, rec.consistency_footprints = merge, max_gaussians, consistency_footprints
    timings["load_model"] = time.perf_counter() - t0
    progress("load_model", 1.0)
    world_from_cam = None if poses is None else known_poses.read_world_from_cam(poses, image_paths)
    result = rec.reconstruct(
        [Path(p) for p in image_paths],
        progress,
        None if world_from_cam is None else known_poses.relative_poses(world_from_cam),
        pose_scale,
    )
    timings.update(result.timings_s)
    written: dict[str, str] = {}
    report_extra: dict = {}
    if world_from_cam is not None:
        report_extra["poses"] = {
            "file": str(poses),
            "pose_scale": rec.alignment_info[0]["pose_scale"],
            "world_from_cam0": world_from_cam[0].tolist(),
            "note": "outputs are in camera 0's OpenCV frame and the model's units: a point p "
            "is world_from_cam0 @ (p / pose_scale) in the file's world",
        }
    if "gaussians" in outputs:
        t0 = time.perf_counter()
        progress("write_gaussians", 0.0)
        written["gaussians"] = str(write_ply(out_dir / "gaussians.ply", result.gaussians))
        timings["write_gaussians"] = time.perf_counter() - t0
        progress("write_gaussians", 1.0)
    if "cameras" in outputs:
        t0 = time.perf_counter()
        files = {i: {"rgb": str(Path(p).resolve())} for i, p in enumerate(image_paths)}
        data = dataset_format.cameras_json(
            result.cameras,
            files,
            extra={
                "reference_view": result.reference_view,
                "world": f"input camera {result.reference_view}'s OpenCV frame ("
                + (
                    "given poses, translations x pose_scale"
                    if world_from_cam is not None
                    else "predicted cameras, pose-free"
                )
                + ")",
            },
        )
        dataset_format.write_json_atomic(out_dir / "cameras.json", data)
        written["cameras"] = str(out_dir / "cameras.json")
        timings["write_cameras"] = time.perf_counter() - t0
    if "mesh" in outputs:
        t0 = time.perf_counter()
        progress("mesh", 0.0)
        try:
            from polysense.model.reconstruction.mesh_extract import MeshConfig
        except ImportError as exc:
            report_extra["mesh_error"] = f"mesh extractor unavailable: {exc}"
        else:
            try:
                mesh = result_mesh(result, MeshConfig(watertight=watertight_mesh))
            except ValueError as exc:  # e.g. no foreground predicted: the Gaussians are still written
                report_extra["mesh_error"] = f"mesh extraction failed: {exc}"
            else:
                from polysense.model.reconstruction.mesh_extract import write_mesh

                paths = write_mesh(mesh, out_dir)  # PLY in the reference camera's OpenCV frame, GLB in glTF axes
                written["mesh_glb"], written["mesh_ply"] = str(paths["glb"]), str(paths["ply"])
                report_extra["mesh_vertices"], report_extra["mesh_faces"] = len(mesh.vertices), len(mesh.faces)
        timings["mesh"] = time.perf_counter() - t0
        progress("mesh", 1.0)
    timings["total"] = time.perf_counter() - t_all
    n_pix = int((result.pixel_gaussians.view_index >= 0).sum())
    # named even with a ``reconstructor`` when given (the model worker passes both: it loaded that file)
    checkpoint_name = str(checkpoint or (ckpt.DEFAULT_CHECKPOINT if reconstructor is None else "<in memory>"))
    report = {
        "inputs": [str(p) for p in image_paths],
        "views": len(image_paths),
        "checkpoint": checkpoint_name,
        "model_image_size": rec.cfg.image_size,
        "device": str(rec.device),
        "torch_threads": torch.get_num_threads(),
        "merged": result.merged,
        "timings_s": timings,
        "reference_view": result.reference_view,
        **({"reference": rec.reference_info} if rec.reference_info else {}),
        "views_left_out": [int(i) for i in np.flatnonzero(~result.view_trusted)],
        "alignment": [
            {k: (round(v, 5) if isinstance(v, float) else v) for k, v in r.items()} for r in rec.alignment_info
        ],
        "counts": {
            "pixel_gaussians": n_pix,
            "query_gaussians": len(result.pixel_gaussians) - n_pix,
            "written_gaussians": len(result.gaussians),
        },
        "peak_memory_mb": _peak_rss_mb(),
        **report_extra,
    }
    dataset_format.write_json_atomic(out_dir / "report.json", report)
    written["report"] = str(out_dir / "report.json")
    progress("done", 1.0)
    return written


def cli_main(argv: list[str] | None = None) -> int:
    """``polysense reconstruct IMG [IMG ...] -o OUT [--checkpoint PATH] [--poses FILE [--poses-scale S]] [--max-gaussians N]
    [--no-merge] [--progress-jsonl]``."""
    ap = argparse.ArgumentParser(prog="polysense reconstruct", description="Reconstruct 3D Gaussians from 1..N images.")
    ap.add_argument(
        "images",
        nargs="+",
        help="PNG / JPEG / EXR images (any order: the reference view is chosen by self-consistency "
        "unless --reference first)",
    )
    ap.add_argument("-o", "--out", required=True, help="output folder")
    ap.add_argument("--checkpoint", default=None, help=f"safetensors checkpoint (default {ckpt.DEFAULT_CHECKPOINT})")
    ap.add_argument("--max-gaussians", type=int, default=None, help="cap on the written Gaussian count")
    ap.add_argument("--no-merge", action="store_true", help="write the pixel-aligned Gaussians unmerged")
    ap.add_argument("--progress-jsonl", action="store_true", help="print JSON progress lines on stdout")
    ap.add_argument(
        "--outputs", nargs="+", default=["gaussians", "mesh", "cameras"], choices=["gaussians", "mesh", "cameras"]
    )
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--watertight-mesh", action="store_true", help="close the TSDF mesh (space carving fill)")
    ap.add_argument(
        "--poses",
        default=None,
        help="known poses of the images: a polysense cameras.json or a nerfstudio "
        "transforms.json (images matched by path, then file name); replaces the registration",
    )
    ap.add_argument(
        "--poses-scale",
        default="1",
        help="factor on the poses' translations: 1 (default) when they are "
        "in the dataset's units (normalized objects, largest side 1), a number for other units, or 'auto' "
        "(fitted to the predicted silhouettes; measured to cost F-score, see model/reconstruction/known_poses.py)",
    )
    ap.add_argument(
        "--consistency-footprints",
        type=float,
        default=1.0,
        help="drop Gaussians of views >= 1 farther than this many pixel footprints from view 0's and the "
        "query Gaussians before merging (0 keeps every view)",
    )
    ap.add_argument(
        "--reference",
        choices=["consensus", "first"],
        default="consensus",
        help="output frame: the view whose single-view reconstruction is the most self-consistent (default; "
        "model/reconstruction/reference_view.py) or the first image",
    )
    args = ap.parse_args(argv)
    try:
        pose_scale = None if args.poses_scale == "auto" else float(args.poses_scale)
    except ValueError:
        ap.error(f"--poses-scale: expected 'auto' or a number, got {args.poses_scale!r}")
    if pose_scale is not None and not (np.isfinite(pose_scale) and pose_scale > 0):
        ap.error(f"--poses-scale: must be positive, got {args.poses_scale}")

    def progress(stage: str, frac: float) -> None:
        if args.progress_jsonl:
            print(json.dumps({"stage": stage, "progress": round(float(frac), 4)}), flush=True)

    try:
        written = reconstruct_files(
            args.images,
            args.out,
            args.checkpoint,
            tuple(args.outputs),
            args.max_gaussians,
            merge=not args.no_merge,
            progress=progress,
            device=args.device,
            watertight_mesh=args.watertight_mesh,
            consistency_footprints=args.consistency_footprints,
            poses=args.poses,
            pose_scale=pose_scale,
            reference=args.reference,
        )
    except (ValueError, FileNotFoundError) as exc:
        print(f"polysense reconstruct: error: {exc}", file=sys.stderr)
        if args.progress_jsonl:
            print(json.dumps({"done": False, "error": str(exc)}), flush=True)
        return 2
    if args.progress_jsonl:
        print(json.dumps({"done": True, "outputs": written}), flush=True)
    else:
        for k, v in written.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(cli_main())
