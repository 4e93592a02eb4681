"""The :class:`Reconstructor`: images -> Gaussians (merged and pixel-aligned), cameras and per-view maps.

Stages of :meth:`Reconstructor.add_views`:

1. without given poses and with two or more views, the reference view (model/reconstruction/reference_view.py:
   every view reconstructed alone and mirrored; the most self-consistent one becomes the output frame and the
   network's first view);
2. the network (own-frame geometry per view, poses, query Gaussians), all views jointly;
3. with given poses (``cam0_from_cam``, and intrinsics ``K_px`` where known), every view placed by them and fused
   into the visual hull of the others' predicted masks (model/reconstruction/hull_fusion.py; should the masks
   disagree so that nothing is kept, the reference view and the query Gaussians); without, the reference view
   and the query Gaussians alone make the output (the other views are *not placed*: the network's relative pose is not
   usable, and test-time registration cost F-score and time, docs/probes/pose_free_without_registration.py);
4. merging (model/reconstruction/merge.py).

The network sees the views in its own order (the reference first); the result is put back in input order once,
at the end (:meth:`Reconstructor._in_input_order`). Every setting is a field of
:class:`~polysense.model.reconstruction.config.ReconstructConfig`.
"""

from __future__ import annotations

import dataclasses
import os
import time
import zlib
from collections.abc import Callable, Sequence

import numpy as np
import torch

from polysense.core import frames
from polysense.core.cameras import Camera
from polysense.model import checkpoint as ckpt
from polysense.model.gaussians import GaussianSet
from polysense.model.network import (
    ModelConfig,
    ReconNet,
    ReconOutput,
    pixel_gaussian_set,
    with_intrinsics,
    with_poses,
)
from polysense.model.reconstruction import known_poses
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.hull_fill import fill_quats_scales, hull_fill
from polysense.model.reconstruction.hull_fusion import fuse_into_hull, fusion_masks
from polysense.model.reconstruction.result import Result
from polysense.model.reconstruction.views import SENSOR_INPUTS, ImageInput, PreparedView, ViewSensors, prepare_view

Progress = Callable[[str, float], None]
UNMERGED_MIN_OPACITY = 0.02
_MIN_VOTING_PIXELS = 10


class Reconstructor:
    """Holds a loaded model; ``reconstruct(images)`` runs it, ``add_views(images)`` extends the last result."""

    def __init__(
        self,
        config: ReconstructConfig | None = None,
        *,
        model: ReconNet | None = None,
        sensors: tuple[str, ...] | None = None,
        orbit_pose: torch.nn.Module | None = None,
    ) -> None:
        """``config``: every setting (None: the defaults); the network is loaded from ``config.checkpoint`` on
        ``config.device`` unless ``model`` is given (then ``config.checkpoint`` is only what reports name).
        ``sensors``: what ``model``'s extra input channels are (None: inferred from its ``in_channels``,
        :func:`polysense.model.checkpoint.checkpoint_sensors`); a loaded checkpoint's come from its JSON.
        ``orbit_pose``: an already loaded orbit-pose network (None: from ``config.orbit_pose``)."""
        if config is not None and not isinstance(config, ReconstructConfig):
            raise TypeError(
                "Reconstructor takes a ReconstructConfig (model/reconstruction/config.py), e.g. "
                f"Reconstructor(ReconstructConfig(checkpoint=...)); got {type(config).__name__}"
            )
        self.config = config or ReconstructConfig()
        """The settings (frozen); :meth:`with_config` gives a Reconstructor with others on the same network."""
        if model is not None:
            self.model, self.cfg = model.eval(), model.cfg
            self.checkpoint_name = str(self.config.checkpoint or "<in-memory model>")
            self.sensors = ckpt.checkpoint_sensors(self.cfg, {} if sensors is None else {"sensors": list(sensors)})
        else:
            self.model, self.cfg = ckpt.load_model(self.config.checkpoint, self.config.device)
            self.checkpoint_name = str(self.config.checkpoint or ckpt.DEFAULT_CHECKPOINT)
            self.sensors = ckpt.load_sensors(self.config.checkpoint)
        """The sensors whose channels the network reads after RGB (polarization before lidar; () for RGB)."""
        self.device = torch.device(self.config.device)
        self.orbit_pose = orbit_pose if orbit_pose is not None else self._load_orbit_pose()
        """The orbit-pose network giving pose-free cameras (model/orbit_pose.py), or None (the camera head's)."""
        self.reference_info: dict = {}
        """The last choice (report.json's ``reference``): the chosen input view and, per view, its foreground
        pixels, mean shape distance to the other candidates and mirror distance (None: not a candidate)."""
        self.alignment_info: list[dict] = []
        """Per input view (input order): how it was placed (method, score, silhouette cost, trusted)."""
        self.views: list[PreparedView] = []
        """The prepared input views so far, in input order."""

    def with_config(self, config: ReconstructConfig) -> Reconstructor:
        """A Reconstructor with ``config`` on this one's network (no reload; ``config.checkpoint`` and
        ``config.device`` are not looked at), with no views yet."""
        same = config.orbit_pose == self.config.orbit_pose
        return Reconstructor(
            config, model=self.model, sensors=self.sensors, orbit_pose=self.orbit_pose if same else None
        )

    def _load_orbit_pose(self):
        path = self.config.orbit_pose
        if path is None and ckpt.ORBIT_POSE_CHECKPOINT.is_file():
            path = ckpt.ORBIT_POSE_CHECKPOINT
        if path is None:
            return None
        return ckpt.load_orbit_pose(path).to(self.device)

    def _orbit_cameras(self, views: list[PreparedView]) -> tuple[np.ndarray, np.ndarray]:
        """cam0_from_cam [V,4,4] of the views (network order, the reference first) from the orbit-pose network
        (every ordered pair read, the azimuths synchronized: model/orbit_pose.py), and each view's azimuth
        confidence [V] (1 for the reference)."""
        from polysense.model.orbit_pose import cam0_from_cam_from_orbit, decode_synchronized

        x = torch.from_numpy(np.stack([v.image for v in views])).permute(0, 3, 1, 2).float().to(self.device)
        size = self.orbit_pose.cfg.image_size
        if x.shape[-1] != size:
            x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", antialias=True).clamp(0, 1)
        with torch.inference_mode():  # every ordered pair's reading, synchronized
            angles = decode_synchronized(self.orbit_pose.all_pair_logits(x[None]), self.orbit_pose.cfg)
        T = cam0_from_cam_from_orbit(angles)[0].double().cpu().numpy()
        return T, angles.azimuth_confidence[0].double().cpu().numpy()

    @property
    def model_config(self) -> ModelConfig:
        return self.cfg

    def reconstruct(
        self,
        images: Sequence[ImageInput],
        progress: Progress | None = None,
        cam0_from_cam: np.ndarray | None = None,
        pose_scale: float | None = 1.0,
        sensors: Sequence[ViewSensors | None] | None = None,
        K_px: np.ndarray | None = None,
    ) -> Result:
        """Reconstruct from these images; forgets earlier views. The output frame is the reference view's (see
        the ``reference`` attribute; the first image with ``reference="first"`` or given poses).

        ``cam0_from_cam`` [V,4,4] (optional): known relative poses (OpenCV; model/reconstruction/known_poses.py reads them
        from a file); they replace the network's poses and the registration. The evaluation uses it for its
        ground-truth-pose upper bound (``--oracle-poses``). ``pose_scale`` multiplies their translations:
        1.0 when they are in the dataset's units (normalized objects, largest side 1: the model predicts at
        that scale), None to fit it (:func:`polysense.model.reconstruction.known_poses.fit_translation_scale`).
        ``K_px`` [V,3,3] (optional, with ``cam0_from_cam``): the cameras' intrinsics in each image's own pixels;
        they replace the network's focal and centred principal point (:func:`polysense.model.network.with_intrinsics`),
        so hull fusion and the hull fill project through the true cameras (a crop, a zoom, another lens).

        ``sensors``: one :class:`~polysense.model.reconstruction.views.ViewSensors` per image (same order) for a
        sensor checkpoint (:attr:`sensors`): every view needs the inputs of every sensor it reads, else
        ValueError naming the checkpoint and what is missing (never silently zero); an RGB checkpoint given
        any raises too."""
        if len(images) == 0:
            raise ValueError("model/reconstruction/reconstruct.py: reconstruct needs at least one image")
        self.views = []
        return self.add_views(images, progress, cam0_from_cam, pose_scale, sensors, K_px)

    def add_views(
        self,
        images: Sequence[ImageInput],
        progress: Progress | None = None,
        cam0_from_cam: np.ndarray | None = None,
        pose_scale: float | None = 1.0,
        sensors: Sequence[ViewSensors | None] | None = None,
        K_px: np.ndarray | None = None,
    ) -> Result:
        """Add views and return the updated reconstruction (view 0 stays the reference frame).

        The network attends jointly over all views, so it reruns on every view so far; merging then runs on
        the new pixel set. ``cam0_from_cam`` (and ``K_px``): known poses (and intrinsics) of *all* views so far;
        ``sensors``: those of the new ``images`` (see :meth:`reconstruct`).
        """
        if K_px is not None and cam0_from_cam is None:
            raise ValueError("model/reconstruction/reconstructor.py: K_px (known intrinsics) needs cam0_from_cam")
        progress = progress or (lambda stage, frac: None)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        progress("load_images", 0.0)
        start = len(self.views)
        per_view = self._check_sensor_inputs(images, sensors, start)
        for i, (img, vs) in enumerate(zip(images, per_view)):
            self.views.append(prepare_view(img, self.cfg.image_size, start + i, vs, self.sensors))
            progress("load_images", (i + 1) / len(images))
        timings["load_images"] = time.perf_counter() - t0

        order = np.arange(len(self.views))
        self.reference_info = {}
        self.alignment_info = []
        if self.config.reference == "consensus" and cam0_from_cam is None and len(self.views) > 1:
            t0 = time.perf_counter()
            progress("reference_view", 0.0)
            order = self._consensus_order()
            timings["reference_view"] = time.perf_counter() - t0
            progress("reference_view", 1.0)
        network_views = [self.views[i] for i in order]
        K_model = None
        if K_px is not None:
            K_px = np.asarray(K_px, np.float64)
            if K_px.shape != (len(order), 3, 3) or not np.isfinite(K_px).all():
                raise ValueError(
                    f"model/reconstruction/reconstructor.py: K_px must be finite [{len(order)}, 3, 3], got {K_px.shape}"
                )
            K_model = self._model_grid_K(K_px[order], network_views)
        result, info = self._add_joint(network_views, progress, timings, cam0_from_cam, pose_scale, K_model)
        # the one permutation back: network row k is input order[k]
        self.alignment_info = [{**rec, "view": int(order[rec["view"]])} for rec in info]
        return self._in_input_order(result, order)

    def _model_grid_K(self, K_px: np.ndarray, views: list[PreparedView]) -> np.ndarray:
        """Intrinsics [V,3,3] of the images (their own pixels) on the network's grid: padded to the square, then
        resized (the inverse of what :meth:`_result` does to put the cameras back on the images)."""
        S = self.cfg.image_size
        return np.stack(
            [
                frames.scale_K(frames.crop_K(K, -pv.pad_left, -pv.pad_top), S / pv.side, S / pv.side)
                for K, pv in zip(K_px, views)
            ]
        )

    def _consensus_order(self) -> np.ndarray:
        """Network order with the consensus reference first (the others keep their input order)."""
        from polysense.model.reconstruction import reference_view as rv

        cfg = self.config.reference_view
        x = self._network_input(self.views)[0]  # [V, C, S, S]
        v = len(self.views)
        mirrored = torch.flip(x, dims=[-1])
        if "polarization" in self.sensors:  # a left-right mirror maps AoLP to pi - AoLP: sin(2 AoLP) changes sign
            mirrored[:, 5] = -mirrored[:, 5]  # channels: RGB, DoLP, cos 2 AoLP DoLP, sin 2 AoLP DoLP, ...
        with torch.inference_mode():  # every view alone, and mirrored left-right: [2V, 1, ...]
            single = self.model(torch.cat([x, mirrored])[:, None])
        fg_px = [int((single.fg_prob[b, 0] > 0.5).sum()) for b in range(v)]
        cand = rv.candidate_views(np.asarray(fg_px), cfg)

        def merged(b: int) -> GaussianSet:
            g, _ = self._merge(pixel_gaussian_set(single, b).detach().to("cpu"), lambda s, f: None, {})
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
        views: list[PreparedView],
        progress: Progress,
        timings: dict[str, float],
        cam0_from_cam: np.ndarray | None,
        pose_scale: float | None,
        K_model: np.ndarray | None = None,
    ) -> tuple[Result, list[dict]]:
        """The joint path of :meth:`add_views` on ``views`` in network order (the reference first); ``K_model``:
        given intrinsics on the network's grid (:meth:`_model_grid_K`). Returns the result and the per-view
        placement records, both in network order."""
        v = len(views)
        t0 = time.perf_counter()
        progress("network", 0.0)
        with torch.inference_mode():
            out = self.model(self._network_input(views))
            if K_model is not None:
                out = with_intrinsics(out, torch.from_numpy(K_model)[None])
        timings["network"] = time.perf_counter() - t0
        progress("network", 1.0)
        info: list[dict] = []
        if cam0_from_cam is not None:
            T = np.asarray(cam0_from_cam, np.float64)
            if T.shape != (v, 4, 4):
                raise ValueError(
                    f"model/reconstruction/reconstructor.py: cam0_from_cam must be [{v}, 4, 4], got {T.shape}"
                )
            t0 = time.perf_counter()
            scale, disagreement = _pose_scale(out, T) if pose_scale is None else (float(pose_scale), None)
            timings["pose_scale"] = time.perf_counter() - t0
            out = with_poses(out, torch.from_numpy(known_poses.scale_translations(T, scale))[None])
            info = [
                {
                    "view": i,
                    "method": "given",
                    "trusted": True,
                    "pose_scale": scale,
                    **({"silhouette_cost": disagreement} if disagreement is not None else {}),
                }
                for i in range(v)
            ]
        elif v > 1 and self.orbit_pose is not None:  # pose-free: cameras from the orbit-pose network, not placed
            t0 = time.perf_counter()
            T, confidence = self._orbit_cameras(views)
            timings["orbit_pose"] = time.perf_counter() - t0
            out = with_poses(out, torch.from_numpy(T)[None].to(out.cam0_from_cam))
            info = [
                {
                    "view": i,
                    "method": "reference" if i == 0 else "not placed",
                    "trusted": i == 0,
                    "azimuth_confidence": float(confidence[i]),
                }
                for i in range(v)
            ]
        elif v > 1:  # pose-free: the reference view (network row 0) and the queries make the output
            info = [{"view": i, "method": "reference" if i == 0 else "not placed", "trusted": i == 0} for i in range(v)]
        trusted = _trusted(info, v)

        fuse = cam0_from_cam is not None and v > 1
        if fuse:
            t0 = time.perf_counter()
            voting = self._voting_masks(out)
            out, hull_keep = self._fuse_into_hull(out, voting)
            timings["hull_fusion"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        with torch.inference_mode():
            pixel_set = pixel_gaussian_set(out, 0).detach().to("cpu")
        timings["pixel_set"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        given = cam0_from_cam is not None
        if fuse:
            kept = pixel_set.index(hull_keep)
            if int((kept.opacities >= UNMERGED_MIN_OPACITY).sum()) < _MIN_VOTING_PIXELS:
                # predicted masks that disagree carved every Gaussian away: the views' own geometry instead of
                # nothing (what the pose-free path gives: the reference view and the query Gaussians)
                trusted = np.zeros(v, bool)
                trusted[0] = True
                kept = _trusted_only(pixel_set, trusted)
                info = [
                    {**rec, "trusted": rec["view"] == 0, "hull_fusion": "carved everything: the reference view alone"}
                    for rec in info
                ]
            elif self.config.hull_fill.enabled:
                t1 = time.perf_counter()
                kept = GaussianSet.cat([kept, self._hull_fill(kept, voting)])
                timings["hull_fill"] = time.perf_counter() - t1
        else:  # one view, or pose-free: unplaced views add nothing
            kept = pixel_set if trusted.all() else _trusted_only(pixel_set, trusted)
        timings["carve"] = time.perf_counter() - t0
        gaussians, merged = self._merge(kept, progress, timings)
        result = self._result(out, views, trusted, gaussians, pixel_set, merged, timings, given)
        return result, info

    def _check_sensor_inputs(
        self, images: Sequence[ImageInput], sensors: Sequence[ViewSensors | None] | None, start: int
    ) -> list[ViewSensors]:
        """One ViewSensors per image, once they match the checkpoint's sensors; else ValueError naming the
        checkpoint, the views and the inputs missing (or not read)."""
        if sensors is not None and len(sensors) != len(images):
            raise ValueError(f"sensors: {len(sensors)} entries for {len(images)} images (one per image, same order)")
        per_view = [s or ViewSensors() for s in (sensors or [None] * len(images))]
        needed = [name for sensor in self.sensors for name in SENSOR_INPUTS[sensor]]

        def views_where(names: list[str], given: bool) -> dict[str, list[str]]:
            """{input name: the views (index and source) where it is given / not given}."""
            out: dict[str, list[str]] = {}
            for i, (img, vs) in enumerate(zip(images, per_view)):
                src = str(img) if isinstance(img, (str, os.PathLike)) else f"<array {start + i}>"
                for name in names:
                    if (name in vs.given()) == given:
                        out.setdefault(name, []).append(f"{start + i} ({src})")
            return out

        unread = views_where([n for names in SENSOR_INPUTS.values() for n in names if n not in needed], given=True)
        if unread:
            reads = f"reads {' and '.join(self.sensors)} channels only" if self.sensors else "is an RGB checkpoint"
            raise ValueError(
                f"{self.checkpoint_name} {reads} (in_channels {self.cfg.in_channels}), but sensor inputs it does not "
                "read were given: " + "; ".join(_for_views(n, v) for n, v in unread.items())
            )
        missing = views_where(needed, given=False)
        if missing:
            raise ValueError(
                f"{self.checkpoint_name} reads {' and '.join(self.sensors)} channels (in_channels "
                f"{self.cfg.in_channels}); missing: "
                + "; ".join(_for_views(n, v) for n, v in missing.items())
                + " (polysense reconstruct: one file per image, same order; Reconstructor.reconstruct: "
                "sensors=[ViewSensors(...)]). Without them use an RGB checkpoint (the default)."
            )
        return per_view

    def _network_input(self, views: list[PreparedView]) -> torch.Tensor:
        """[1, V, in_channels, S, S]: each view's RGB, then its sensor channels (prepared with the view)."""
        chans = [v.image if v.extras is None else np.concatenate([v.image, v.extras], -1) for v in views]
        x = torch.from_numpy(np.stack(chans)).permute(0, 3, 1, 2)[None]
        if x.shape[2] != self.cfg.in_channels:
            raise ValueError(
                f"{self.checkpoint_name}: the network takes {self.cfg.in_channels} input channels, the views "
                f"have {x.shape[2]} (RGB + {list(self.sensors)})"
            )
        return x.to(self.device)

    def _result(
        self,
        out: ReconOutput,
        views: list[PreparedView],
        trusted: np.ndarray,
        gaussians: GaussianSet,
        pixel_set: GaussianSet,
        merged: bool,
        timings: dict[str, float],
        poses_given: bool = False,
    ) -> Result:
        """The Result of ``out``, in the order of ``views`` (the network's rows); ``trusted`` [V] per row."""
        S = self.cfg.image_size
        cam0_from_cam = out.cam0_from_cam[0].double().cpu().numpy()
        K_model = model_intrinsics(out)
        cams = []
        for v, pv in enumerate(views):
            K_orig = frames.crop_K(frames.scale_K(K_model[v], pv.side / S, pv.side / S), pv.pad_left, pv.pad_top)
            R = cam0_from_cam[v, :3, :3]
            U, _, Vt = np.linalg.svd(R)  # re-orthonormalize (float32 network output)
            T = cam0_from_cam[v].copy()
            T[:3, :3] = U @ Vt
            cams.append(Camera(K_orig, T, pv.width, pv.height))
        depth = out.points_own[0, ..., 2].double().cpu().numpy()  # [V, S, S] z in each view's own camera
        return Result(
            gaussians=gaussians,
            pixel_gaussians=pixel_set,
            cameras=cams,
            K_model_px=K_model,
            cam0_from_cam=cam0_from_cam,
            depth_z=depth.astype(np.float32),
            fg_prob=out.fg_prob[0].float().cpu().numpy(),
            normals_cam0=out.normals_cam0[0].float().cpu().numpy(),
            colors_rgb=np.stack([v.image for v in views]).astype(np.float32),
            merged=merged,
            timings_s=timings,
            output=out,
            view_trusted=trusted,
            poses_given=poses_given,
        )

    @staticmethod
    def _in_input_order(result: Result, order: np.ndarray) -> Result:
        """``result`` (rows in network order: row k is input ``order[k]``) with its per-view fields and the
        Gaussians' view indices in input order; ``input_order`` records ``order``."""
        if bool((np.asarray(order) == np.arange(len(order))).all()):
            return result
        inv = np.argsort(order)
        return dataclasses.replace(
            result,
            gaussians=_relabel_views(result.gaussians, order),
            pixel_gaussians=_relabel_views(result.pixel_gaussians, order),
            cameras=[result.cameras[k] for k in inv],
            K_model_px=result.K_model_px[inv],
            cam0_from_cam=result.cam0_from_cam[inv],
            depth_z=result.depth_z[inv],
            fg_prob=result.fg_prob[inv],
            normals_cam0=result.normals_cam0[inv],
            colors_rgb=result.colors_rgb[inv],
            view_trusted=result.view_trusted[inv],
            input_order=np.asarray(order),
        )

    def _voting_masks(self, out: ReconOutput) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(voting views [K] (views with an almost empty predicted mask do not vote), their ``cam0_from_cam``
        [K,4,4], masks [K,uH,uW] and intrinsics [K,3,3] on the masks' grid (:func:`fusion_masks`)): what hull
        fusion and the hull fill carve with."""
        v = out.points_own.shape[1]
        fg_all = out.fg_prob[0].float().cpu().numpy() > 0.5
        views = np.flatnonzero(fg_all.reshape(v, -1).sum(1) >= _MIN_VOTING_PIXELS)
        T = out.cam0_from_cam[0].double().cpu().numpy()[views]
        fg, K = fusion_masks(
            out.fg_prob[0].float().cpu().numpy()[views], model_intrinsics(out)[views], self.config.hull_fusion
        )
        return views, T, fg, K

    def _fuse_into_hull(
        self, out: ReconOutput, voting: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    ) -> tuple[ReconOutput, torch.Tensor]:
        """Known poses: each view's point map moved along its pixel rays into the visual hull of the other views'
        predicted masks (model/reconstruction/hull_fusion.py; Gaussian scales follow the distance; ``voting``
        from :meth:`_voting_masks`). Returns the fused output and keep [V*H*W + Q] in ``pixel_gaussian_set``
        order: foreground pixels whose ray misses the hull, background pixels and query Gaussians outside it are
        dropped."""
        v, H, W = out.points_own.shape[1:4]
        views, T, fg, K = voting
        fg_all = out.fg_prob[0].float().cpu().numpy() > 0.5
        slot = np.full(v, -1)
        slot[views] = np.arange(len(views))
        src = np.where(fg_all, slot[:, None, None], -1).reshape(-1)  # -1: tested as a point, never moved
        means = np.concatenate(
            [out.points_cam0[0].double().cpu().numpy().reshape(-1, 3), out.query_means[0].double().cpu().numpy()]
        )
        src = np.concatenate([src, np.full(out.query_means.shape[1], -1)])
        _, keep, ratio = fuse_into_hull(means, src, T, K, fg, self.config.hull_fusion)
        r = torch.from_numpy(ratio[: v * H * W].reshape(1, v, H, W, 1)).to(out.points_own)
        fused = dataclasses.replace(out, points_own=out.points_own * r, pixel_scales=out.pixel_scales * r)
        return with_poses(fused, out.cam0_from_cam), torch.from_numpy(keep)

    def _hull_fill(
        self, fused: GaussianSet, voting: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    ) -> GaussianSet:
        """Known poses: Gaussians on the visual hull's surface (the voting views' predicted masks, as hull fusion
        reads them: :meth:`_voting_masks`) where no fused Gaussian lies (model/reconstruction/hull_fill.py);
        view_index -1, footprint 0."""
        _, T, fg, K = voting
        visible = fused.opacities > 0.05
        fill = hull_fill(
            fused.means[visible].double().numpy(),
            fused.colors_rgb[visible].double().numpy(),
            T,
            K,
            fg,
            self.config.hull_fill,
        )
        quats, scales = fill_quats_scales(fill)
        n = len(fill.means)
        like = fused.means
        return GaussianSet(
            means=torch.from_numpy(fill.means).to(like),
            quats_wxyz=torch.from_numpy(quats).to(like),
            scales=torch.from_numpy(scales).to(like),
            opacities=torch.full((n,), self.config.hull_fill.opacity).to(like),
            colors_rgb=torch.from_numpy(fill.colors_rgb).to(like),
            confidence=torch.full((n,), self.config.hull_fill.opacity).to(like),
            view_index=torch.full((n,), -1, dtype=torch.long),
            footprint=torch.zeros(n).to(like),
        )

    def _merge(self, pixel_set: GaussianSet, progress: Progress, timings: dict[str, float]) -> tuple[GaussianSet, bool]:
        """Prune + merge (``timings["merge"]``); with merging off or unavailable, the pruned pixel-aligned set."""
        t0 = time.perf_counter()
        progress("merge", 0.0)
        try:
            from polysense.model.reconstruction.merge import MergeConfig, apply_budget, merge_gaussians
        except ImportError:
            merge_gaussians = None
        if self.config.merge and merge_gaussians is not None:
            from polysense.model.reconstruction.merge import prune_gaussians

            mcfg = MergeConfig(max_count=self.config.max_gaussians)
            g = merge_gaussians(prune_gaussians(pixel_set, mcfg), mcfg)
            timings["merge"] = time.perf_counter() - t0
            progress("merge", 1.0)
            return g, True
        g = pixel_set.index(pixel_set.opacities >= UNMERGED_MIN_OPACITY)
        budget = self.config.max_gaussians
        if budget is not None and len(g) > budget:
            if merge_gaussians is not None:
                g = apply_budget(g, budget)
            else:
                g = g.index(torch.argsort(g.opacities * g.confidence, descending=True)[:budget])
        timings["merge"] = time.perf_counter() - t0
        progress("merge", 1.0)
        return g, False


def _for_views(name: str, views: list[str]) -> str:
    """``--dolp for views 0 (a.png), 1 (b.png)``: a sensor input (as its CLI flag) and the views it concerns."""
    return f"--{name.replace('_', '-')} for view{'s' if len(views) > 1 else ''} {', '.join(views)}"


def _trusted(info: list[dict], v: int) -> np.ndarray:
    """[V] bool from placement records (views without a record are trusted)."""
    trusted = np.ones(v, bool)
    for rec in info:
        trusted[rec["view"]] = rec.get("trusted", True)
    return trusted


def _trusted_only(g: GaussianSet, trusted: np.ndarray) -> GaussianSet:
    """``g`` without the Gaussians of views that are not placed (query Gaussians stay)."""
    keep = torch.from_numpy(trusted)
    vi = g.view_index
    return g.index((vi < 0) | keep[vi.clamp_min(0)])


def _relabel_views(g: GaussianSet, order: np.ndarray) -> GaussianSet:
    """``g`` with view indices from network rows to input indices (query Gaussians keep -1)."""
    vi = g.view_index
    lut = torch.as_tensor(np.asarray(order), dtype=vi.dtype, device=vi.device)
    return dataclasses.replace(g, view_index=torch.where(vi >= 0, lut[vi.clamp_min(0)], vi))


def _pose_scale(out: ReconOutput, cam0_from_cam: np.ndarray) -> tuple[float, float]:
    """Fitted translation scale of given poses (known_poses.fit_translation_scale on the predicted foreground
    points, view 0's points + the query Gaussians with opacity >= 0.1 as its reference, masks grown by 1 px)."""
    from polysense.model.reconstruction.silhouette import dilate_masks

    own = out.points_own[0].double().cpu().numpy()
    fg = out.fg_prob[0].cpu().numpy() > 0.5
    q_keep = out.query_opacity[0].cpu().numpy() >= 0.1
    reference = np.concatenate([own[0][fg[0]], out.query_means[0].double().cpu().numpy()[q_keep]])
    return known_poses.fit_translation_scale(
        cam0_from_cam,
        [own[i][fg[i]] for i in range(len(own))],
        reference,
        model_intrinsics(out),
        dilate_masks(fg, 1),
    )


def model_intrinsics(out: ReconOutput, item: int = 0) -> np.ndarray:
    """K [V, 3, 3] at the network's pixel grid: the given intrinsics (``out.K_model_px``, from
    :func:`polysense.model.network.with_intrinsics`), else the predicted ones (fx = fy = focal_frac x width,
    centred principal point)."""
    if out.K_model_px is not None:
        return out.K_model_px[item].double().cpu().numpy()
    S = out.points_own.shape[-2]
    focal = out.focal_frac[item].double().cpu().numpy() * S
    return np.stack([np.array([[f, 0, S / 2], [0, f, S / 2], [0, 0, 1.0]]) for f in focal])
