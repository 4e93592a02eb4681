"""The one interface every baseline implements: ``run(views: BaselineInput) -> BaselineOutput``.

Input (:class:`BaselineInput`): one object's V input views as arrays, plus the oracle data a method may
read. Which fields a method reads is part of its contract (``METHODS[name].needs`` in ``__init__``): the
pose-free methods read ``rgb`` (and ``alpha``) only; the oracle methods also ``masks`` and ``world_from_cam``;
``tsdf-gt`` also ``depth_z``. Frames: ``world_from_cam`` maps OpenCV camera coordinates (+X right, +Y down,
+Z forward) to the dataset's world (object normalized: largest bbox side 1, centred at the origin);
``K_px`` follows ``polysense.core.frames`` (pixel (i, j) centre at (i + 0.5, j + 0.5)).

Output (:class:`BaselineOutput`): a point set in a *stated* frame, so the strict score
(:mod:`polysense.model.evaluation.strict_score`) knows the only similarity it may fit:

* ``frame="world"``: the dataset world (methods given the ground-truth poses); no fit at all;
* ``frame="reference_camera"``: the OpenCV frame of input view ``reference_view``, in object units. With
  ``reference_pixel_points`` (the method's own point for every pixel of that view) the similarity is
  Umeyama on the ground-truth foreground pixels; without, the method's camera of that view is the ground
  truth's (identity rotation, scale 1);
* ``frame="arbitrary"``: a frame of the method's own choosing at an unknown scale (SfM), with the
  method's ``cameras_world_from_cam`` of the ``registered`` views in it: the similarity maps its camera of
  view 0 onto the ground truth's, the scale from the registered cameras' baselines.

``status`` is "ok", "partial" (a result from fewer views than given, e.g. k of N registered), or a failure:
"failed" (the method ran and produced no result, e.g. no SfM model), "error" (it raised), "empty" (no
finite points), "unavailable" (its optional dependency is missing). Failures are results, never hidden:
:func:`timed_run` turns an exception into an "error" output.
"""

from __future__ import annotations

import dataclasses
import time
import traceback
from collections.abc import Callable

import numpy as np

FRAMES = ("world", "reference_camera", "arbitrary")
OK_STATUSES = ("ok", "partial")
FAILURE_STATUSES = ("failed", "error", "empty", "unavailable")


@dataclasses.dataclass(frozen=True)
class BaselineInput:
    """One object's input views (see the module docstring for frames)."""

    rgb: np.ndarray  # [V,H,W,3] float32 sRGB in [0, 1] (the rendered image, background not composited)
    K_px: np.ndarray  # [V,3,3] intrinsics of these images
    alpha: np.ndarray | None = None  # [V,H,W] float32 coverage in [0, 1] (the PNG's alpha), None: opaque images
    masks: np.ndarray | None = None  # [V,H,W] bool ground-truth foreground (oracle methods only)
    world_from_cam: np.ndarray | None = None  # [V,4,4] ground-truth OpenCV poses (oracle methods only)
    depth_z: np.ndarray | None = None  # [V,H,W] ground-truth z-depth, +inf on background (tsdf-gt only)
    camera_distance: float | None = None  # mean camera distance to the object centre (the ball's prior)
    uid: str = ""
    seed: int = 0  # for methods that sample (point sampling of Gaussians and meshes)

    def __post_init__(self) -> None:
        rgb = np.asarray(self.rgb)
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or len(rgb) == 0:
            raise ValueError(f"baselines: rgb must be [V>=1,H,W,3], got {rgb.shape}")
        v, h, w = rgb.shape[:3]
        if np.shape(self.K_px) != (v, 3, 3):
            raise ValueError(f"baselines: K_px must be [{v},3,3], got {np.shape(self.K_px)}")
        for name, shape in (
            ("alpha", (v, h, w)),
            ("masks", (v, h, w)),
            ("depth_z", (v, h, w)),
            ("world_from_cam", (v, 4, 4)),
        ):
            a = getattr(self, name)
            if a is not None and np.shape(a) != shape:
                raise ValueError(f"baselines: {name} must be {list(shape)}, got {list(np.shape(a))}")

    @property
    def views(self) -> int:
        return len(self.rgb)

    def require(self, *fields: str) -> None:
        """Raise ValueError naming the oracle fields a method needs but was not given."""
        missing = [f for f in fields if getattr(self, f) is None]
        if missing:
            raise ValueError(f"baselines: this method needs {', '.join(missing)} in its BaselineInput")


@dataclasses.dataclass
class BaselineOutput:
    """A method's result on one object (see the module docstring for ``frame`` and ``status``)."""

    points: np.ndarray  # [N,3] float64 in ``frame``
    frame: str
    seconds: float = 0.0  # wall time of the method (set by timed_run unless the method sets ``seconds_note``)
    status: str = "ok"
    detail: str = ""
    normals: np.ndarray | None = None  # [N,3] unoriented unit normals, or None
    reference_view: int = 0  # input index whose camera is the frame (frame="reference_camera")
    reference_pixel_points: np.ndarray | None = None  # [h,w,3] the method's point per pixel of that view (nan: none)
    reference_K_px: np.ndarray | None = None  # [3,3] K of that pixel grid (only where it is not the input's)
    cameras_world_from_cam: np.ndarray | None = None  # [V,4,4] the method's poses in its frame (frame="arbitrary")
    registered: np.ndarray | None = None  # [V] bool: the views the method placed
    extra: dict = dataclasses.field(default_factory=dict)  # method-specific numbers (JSON-serializable)
    seconds_note: str = ""  # how ``seconds`` was measured when it is not this call's wall time

    def __post_init__(self) -> None:
        if self.frame not in FRAMES:
            raise ValueError(f"baselines: frame must be one of {FRAMES}, got {self.frame!r}")
        self.points = np.asarray(self.points, np.float64).reshape(-1, 3)

    @property
    def ok(self) -> bool:
        return self.status in OK_STATUSES

    @classmethod
    def failure(cls, status: str, detail: str, frame: str = "world", **kw) -> BaselineOutput:
        if status not in FAILURE_STATUSES:
            raise ValueError(f"baselines: failure status must be one of {FAILURE_STATUSES}, got {status!r}")
        return cls(np.zeros((0, 3)), frame, status=status, detail=detail, **kw)


def timed_run(fn: Callable[[BaselineInput], BaselineOutput], views: BaselineInput) -> BaselineOutput:
    """Run a baseline, timing it (wall clock) and turning an exception into an "error" output; an ok output
    without a finite point becomes "empty". Non-finite points are dropped (their count goes to ``extra``)."""
    t0 = time.perf_counter()
    try:
        out = fn(views)
    except Exception as exc:  # a crash is a result of the comparison, recorded with its traceback tail
        out = BaselineOutput.failure("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()[-1500:]}")
    wall = time.perf_counter() - t0
    if not out.seconds_note:
        out.seconds = wall
    out.extra.setdefault("call_wall_s", wall)
    if out.ok:
        finite = np.isfinite(out.points).all(1)
        if not finite.all():
            out.extra["non_finite_points"] = int((~finite).sum())
            out.points = out.points[finite]
            if out.normals is not None:
                out.normals = np.asarray(out.normals)[finite]
        if len(out.points) == 0:
            out.status, out.detail = "empty", (out.detail + "; " if out.detail else "") + "no finite points"
    return out
