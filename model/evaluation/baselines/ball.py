"""``ball``: the no-learning floor. A sphere of radius 0.4 on the reference camera's ray through the image
centre (the optical axis for a centred principal point), at the mean camera distance, whatever the images show.

Output frame: the reference (first input) camera's OpenCV frame in object units, so the strict score maps
it with the ground-truth camera of that view alone (no fit). A method that scores no better than this has
learned nothing a prior on the capture distance does not already give.
"""

from __future__ import annotations

import numpy as np

from polysense.model.evaluation.baselines.interface import BaselineInput, BaselineOutput

RADIUS = 0.4
"""Ball radius in object units (objects are normalized to a largest side of 1)."""
DEFAULT_DISTANCE = 1.85
"""Camera distance used when the input carries none: the middle of the generator's radius range [1.5, 2.2]."""


def sphere_points(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform on the unit sphere [n,3] (and they are their own normals)."""
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p, p.copy()


def ball_points(
    centre_cam: np.ndarray, radius: float = RADIUS, n: int = 16384, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Points [n,3] and normals [n,3] of the ball about ``centre_cam`` [3] (an OpenCV camera frame)."""
    unit, normals = sphere_points(n, np.random.default_rng(seed))
    return unit * radius + np.asarray(centre_cam, np.float64), normals


def image_centre_direction(K_px: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit direction [3] (OpenCV camera frame) of the ray through the image centre."""
    d = np.linalg.solve(np.asarray(K_px, np.float64), [0.5 * width, 0.5 * height, 1.0])
    return d / np.linalg.norm(d)


def run(views: BaselineInput, n_points: int = 16384) -> BaselineOutput:
    """The ball in view 0's camera frame (``views.camera_distance`` or :data:`DEFAULT_DISTANCE` away)."""
    d = DEFAULT_DISTANCE if views.camera_distance is None else float(views.camera_distance)
    h, w = views.rgb.shape[1:3]
    centre = d * image_centre_direction(views.K_px[0], w, h)
    pts, nrm = ball_points(centre, RADIUS, n_points, views.seed)
    return BaselineOutput(
        pts, "reference_camera", normals=nrm, reference_view=0, extra={"radius": RADIUS, "distance": d}
    )
