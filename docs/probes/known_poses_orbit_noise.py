"""Probe: how exact must a pose be for hull fusion to pay? (note 0020) Runs ``polysense eval --oracle-poses`` (its
arguments after THETA) with every view but the first moved along its orbit by THETA degrees about the object's
centre (the world origin of a generator dataset): an azimuth and an elevation change split at a random angle,
seeded per object and view count, the error an orbit-pose camera makes. The cameras' rotation error in the
report is the perturbation.

    python docs/probes/known_poses_orbit_noise.py 3 --dataset data/eval --split all --oracle-poses \\
        --view-counts 4 8 --out out/noisy3
"""

from __future__ import annotations

import sys

import numpy as np
from scipy.spatial.transform import Rotation

import polysense.model.evaluation.evaluate as E
from polysense.core import frames

THETA = float(sys.argv.pop(1))
_ref_from_cam = frames.ref_from_cam
calls = {"n": 0}


def perturbed(world_from_ref: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    W = np.array(world_from_cam, np.float64, copy=True)
    calls["n"] += 1
    if calls["n"] % 2 == 1 and W.ndim == 3:  # evaluate_object's given poses (the next call scores the cameras)
        rng = np.random.default_rng(calls["n"])
        for k in range(1, len(W)):
            phi = rng.uniform(0, 2 * np.pi)
            d_az, d_el = np.radians(THETA) * np.cos(phi), np.radians(THETA) * np.sin(phi)
            side = np.cross([0.0, 0.0, 1.0], W[k, :3, 3])
            side /= np.linalg.norm(side)
            M = np.eye(4)
            M[:3, :3] = (Rotation.from_rotvec([0.0, 0.0, d_az]) * Rotation.from_rotvec(side * d_el)).as_matrix()
            W[k] = M @ W[k]  # the camera turned about the object centre
    return _ref_from_cam(world_from_ref, W)


E.frames.ref_from_cam = perturbed
sys.exit(E.cli_main(sys.argv[1:]))
