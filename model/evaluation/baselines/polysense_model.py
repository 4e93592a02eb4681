"""polysense itself in the comparison: thin wrappers over
:class:`polysense.model.reconstruction.reconstructor.Reconstructor`, and the pose-free visual hull built on its
predictions.

* ``polysense``: the merged Gaussians, pose-free (consensus reference view; the views the model places);
* ``pixel``: the same run's unmerged pixel-aligned + query Gaussians, as ``polysense reconstruct --no-merge``
  writes them: opacity >= 0.02, views the model does not place left out (``polysense eval``'s "pixel"
  column keeps every view's);
* ``polysense-oracle``: the merged Gaussians with the ground-truth cameras given (relative poses
  ``cam0_from_cam`` and intrinsics ``K_px``; ``polysense eval --oracle-poses``); its strict frame is view 0's ground-truth camera at scale 1 (the poses
  fix it), not a similarity fitted on the reference view's pixels;
* ``hull``: the visual hull (:mod:`.visual_hull`) of the model's predicted masks (foreground probability > 0.5,
  at the model's pixel grid and predicted intrinsics) with its estimated poses (``Result.cam0_from_cam``: the
  network's for every view but the reference, which pose-free polysense does not place itself;
  ``hull_all_views=False`` keeps only the views it places); the cube is the merged Gaussians' bounds (2nd-98th
  percentile per axis, 10 % margin).

Gaussians are scored through points drawn inside them (the evaluation protocol's ``"interior"`` sampling,
:func:`polysense.model.evaluation.metrics.sample_gaussian_points`). Every output is in the reference view's
OpenCV frame in the model's units and carries that view's per-pixel predicted points, so the strict score
fits its similarity on the reference view's pixels (the hull is in the same frame and units as the model's
prediction it was carved from, so it is aligned by the same pixels).

One pose-free reconstruction serves ``polysense``, ``pixel`` and ``hull`` (:class:`PolysenseRunner` caches the
last one): their seconds are read from its stage timings (``seconds_note`` says how) rather than rerunning
the network three times: ``polysense`` = the reconstruct call's wall time; ``pixel`` = that minus the
carving / consistency filter / merge stages (the pixel set exists before them); ``hull`` = the ``pixel``
time plus the carving itself.
"""

from __future__ import annotations

import dataclasses
import time
import zlib

import numpy as np

from polysense.model.evaluation.baselines.interface import BaselineInput, BaselineOutput
from polysense.model.evaluation.baselines.visual_hull import HullConfig, hull_points

POST_PIXEL_STAGES = ("hull_fusion", "carve", "merge")
"""Reconstructor stages that run after the pixel-aligned set exists (not part of ``pixel``'s time)."""
UNMERGED_MIN_OPACITY = 0.02


@dataclasses.dataclass(frozen=True)
class PolysenseConfig:
    checkpoint: str | None = None
    """Model weights (.safetensors); None = the shipped checkpoint."""
    device: str = "cpu"
    points: int = 16384
    """Points drawn inside the Gaussians."""
    reference: str = "consensus"
    """Reconstructor option: the output frame's view ("consensus", the default, or "first")."""
    hull: HullConfig = HullConfig()
    hull_all_views: bool = True
    """``hull`` carves with every view at the network's estimated pose (pose-free polysense places only the
    reference view and flags the others' poses as unreliable); False: only the views it places."""


def _make_reconstructor(cfg: PolysenseConfig):
    """The Reconstructor with ``polysense eval``'s defaults (every other setting the shipped one)."""
    from pathlib import Path

    from polysense.model.reconstruction.config import ReconstructConfig
    from polysense.model.reconstruction.reconstructor import Reconstructor

    ckpt = None if cfg.checkpoint is None else Path(cfg.checkpoint)
    return Reconstructor(ReconstructConfig(checkpoint=ckpt, device=cfg.device, reference=cfg.reference))


@dataclasses.dataclass
class _Run:
    key: tuple
    result: object | None
    wall_s: float
    error: BaseException | None = None


class PolysenseRunner:
    """Holds one loaded Reconstructor and the last pose-free result; ``run(name, views)`` for the four methods."""

    METHODS = ("polysense", "pixel", "hull", "polysense-oracle")

    def __init__(self, cfg: PolysenseConfig = PolysenseConfig(), reconstructor=None) -> None:
        self.cfg = cfg
        self._rec = reconstructor
        self._last: _Run | None = None

    @property
    def reconstructor(self):
        if self._rec is None:
            self._rec = _make_reconstructor(self.cfg)
        return self._rec

    def warm_up(self) -> None:
        """Load the model and run it once on a grey image, so no method's first timed call pays for either."""
        self.reconstructor.reconstruct([np.full((64, 64, 3), 0.5, np.float32)])

    def run(self, name: str, views: BaselineInput) -> BaselineOutput:
        if name == "polysense":
            return self.polysense(views)
        if name == "pixel":
            return self.pixel(views)
        if name == "hull":
            return self.hull(views)
        if name == "polysense-oracle":
            return self.oracle(views)
        raise ValueError(f"polysense_model.py: unknown method {name!r}; expected one of {self.METHODS}")

    # --- the shared reconstruction ---------------------------------------------------------------

    @staticmethod
    def _images(views: BaselineInput) -> list:
        return [
            (np.asarray(views.rgb[i], np.float32), None if views.alpha is None else np.asarray(views.alpha[i]))
            for i in range(views.views)
        ]

    def _pose_free(self, views: BaselineInput) -> _Run:
        key = (views.uid, views.views, zlib.crc32(np.ascontiguousarray(views.rgb, np.float32).tobytes()))
        if self._last is None or self._last.key != key:
            rec, images = self.reconstructor, self._images(views)  # loading the model is not the method's time
            t0 = time.perf_counter()
            try:
                result, error = rec.reconstruct(images), None
            except Exception as exc:  # recorded once, reported by each method of this run
                result, error = None, exc
            self._last = _Run(key, result, time.perf_counter() - t0, error)
        if self._last.error is not None:
            raise self._last.error
        return self._last

    def _rng(self, views: BaselineInput, salt: int) -> np.random.Generator:
        return np.random.default_rng([views.seed, zlib.crc32(views.uid.encode()), views.views, salt])

    def _output(self, result, gaussians, views: BaselineInput, seconds: float, note: str, salt: int) -> BaselineOutput:
        from polysense.model.evaluation.metrics import sample_gaussian_points

        if len(gaussians) == 0:
            return BaselineOutput.failure("empty", "no Gaussians", frame="reference_camera")
        pts, nrm = sample_gaussian_points(gaussians, self.cfg.points, self._rng(views, salt))
        return self._wrap(result, pts, nrm, views, seconds, note, gaussians=len(gaussians))

    @staticmethod
    def _wrap(result, pts, nrm, views: BaselineInput, seconds: float, note: str, **extra) -> BaselineOutput:
        trusted = np.asarray(result.view_trusted, bool)
        k, n = int(trusted.sum()), len(trusted)
        ref_pixels = result.output.points_cam0[0, 0].double().cpu().numpy()  # [S,S,3] network row 0 = the reference
        return BaselineOutput(
            pts,
            "reference_camera",
            seconds=seconds,
            seconds_note=note,
            normals=nrm,
            status="ok" if k == n else "partial",
            detail="" if k == n else f"{k} of {n} views placed",
            reference_view=int(result.reference_view),
            reference_pixel_points=ref_pixels,
            reference_K_px=np.asarray(result.K_model_px[result.reference_view]),
            extra={"views_placed": k, "timings_s": {key: float(v) for key, v in result.timings_s.items()}, **extra},
        )

    @staticmethod
    def _pixel_seconds(run: _Run) -> float:
        return run.wall_s - sum(float(run.result.timings_s.get(s, 0.0)) for s in POST_PIXEL_STAGES)

    # --- the methods -------------------------------------------------------------------------------

    def polysense(self, views: BaselineInput) -> BaselineOutput:
        run = self._pose_free(views)
        return self._output(run.result, run.result.gaussians, views, run.wall_s, "reconstruct wall time", 1)

    def pixel(self, views: BaselineInput) -> BaselineOutput:
        import torch

        run = self._pose_free(views)
        g = run.result.pixel_gaussians
        trusted = torch.as_tensor(np.asarray(run.result.view_trusted, bool))
        vi = g.view_index
        placed = (vi < 0) | trusted[vi.clamp_min(0)]  # queries, and the views the model placed
        g = g.index(placed & (g.opacities >= UNMERGED_MIN_OPACITY))
        return self._output(
            run.result,
            g,
            views,
            self._pixel_seconds(run),
            "reconstruct wall time minus the carve / consistency filter / merge stages",
            2,
        )

    def hull(self, views: BaselineInput) -> BaselineOutput:
        run = self._pose_free(views)
        r = run.result
        t0 = time.perf_counter()
        means = r.gaussians.means.detach().double().cpu().numpy()
        if len(means) == 0:
            return BaselineOutput.failure("empty", "no Gaussians to size the hull's cube", frame="reference_camera")
        lo, hi = np.percentile(means, 2, axis=0), np.percentile(means, 98, axis=0)
        side = 1.2 * float((hi - lo).max())
        t = np.ones(len(r.view_trusted), bool) if self.cfg.hull_all_views else np.asarray(r.view_trusted, bool)
        masks = np.asarray(r.fg_prob)[t] > 0.5
        pts, info = hull_points(
            masks,
            np.asarray(r.K_model_px)[t],
            np.asarray(r.cam0_from_cam)[t],
            0.5 * (lo + hi),
            side,
            self.cfg.hull,
            views.seed,
        )
        carve_s = time.perf_counter() - t0
        out = self._wrap(
            r,
            pts,
            None,
            views,
            self._pixel_seconds(run) + carve_s,
            "reconstruct wall time minus the carve / consistency filter / merge stages, plus carving",
            hull=info,
        )
        if self.cfg.hull_all_views:  # every view carved, at the network's pose where the model places none
            out.status = "ok"
            out.detail = (
                f"all {len(t)} views at the network's poses ({int(np.sum(r.view_trusted))} placed by the model)"
            )
        return out

    def oracle(self, views: BaselineInput) -> BaselineOutput:
        views.require("world_from_cam")
        from polysense.core import frames

        c0w = frames.invert_rigid(np.asarray(views.world_from_cam[0], np.float64))
        given = np.stack([c0w @ T for T in np.asarray(views.world_from_cam, np.float64)])
        rec, images = self.reconstructor, self._images(views)
        t0 = time.perf_counter()
        result = rec.reconstruct(images, cam0_from_cam=given, K_px=np.asarray(views.K_px, np.float64))
        wall = time.perf_counter() - t0
        out = self._output(result, result.gaussians, views, wall, "reconstruct wall time (cameras given)", 3)
        # view 0's given camera and the poses' units fix the frame: no pixel similarity is fitted (strict_score)
        return dataclasses.replace(out, reference_pixel_points=None)
