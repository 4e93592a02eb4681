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


def turned_on_orbit(world_from_cam: np.ndarray, theta_deg: float, rng: np.random.Generator) -> np.ndarray:
    """world_from_cam [V,4,4] with every camera but the first turned about the world origin (the object centre) by
    ``theta_deg``: azimuth about world +Z and elevation about the camera's horizontal, split at a random angle."""
    W = np.array(world_from_cam, np.float64, copy=True)
    for k in range(1, len(W)):
        phi = rng.uniform(0, 2 * np.pi)
        d_az, d_el = np.radians(theta_deg) * np.cos(phi), np.radians(theta_deg) * np.sin(phi)
        side = np.cross([0.0, 0.0, 1.0], W[k, :3, 3])
        side /= np.linalg.norm(side)
        turn = np.eye(4)
        turn[:3, :3] = (Rotation.from_rotvec([0.0, 0.0, d_az]) * Rotation.from_rotvec(side * d_el)).as_matrix()
        W[k] = turn @ W[k]
    return W


def main() -> int:
    import polysense.model.evaluation.evaluate as E
    from polysense.core import frames

    theta = float(sys.argv.pop(1))
    ref_from_cam = frames.ref_from_cam
    calls = {"n": 0}

    def perturbed(world_from_ref: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
        calls["n"] += 1
        if calls["n"] % 2 == 1 and np.ndim(world_from_cam) == 3:  # the given poses (the next call scores cameras)
            world_from_cam = turned_on_orbit(world_from_cam, theta, np.random.default_rng(calls["n"]))
        return ref_from_cam(world_from_ref, world_from_cam)

    E.frames.ref_from_cam = perturbed
    return E.cli_main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
