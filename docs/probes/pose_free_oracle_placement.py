"""Probe: would placing pose-free views pay if the bad ones were known? (note 0020)

Needs docs/probes/pose_free_orbit_placement.patch applied (``git apply``; ``git apply -R`` after). Runs
``polysense eval`` (its arguments after TOL and WHICH) with each non-reference view placed by the orbit-pose camera
only when that camera's rotation relative to the reference is *truly* within TOL degrees (WHICH = oracle: the
view's azimuth confidence is replaced by that test, so ``--orbit-min-confidence 0.5`` keeps exactly those views;
WHICH = net: the network's own confidence; WHICH = gt: every view placed by its ground-truth pose relative to the
reference, in the dataset's units, which the network predicts in: the pose-free path with perfect cameras; WHICH =
gtnoise: the same with every camera but the reference's turned on its orbit about the object centre by TOL degrees,
as ``known_poses_orbit_noise.py`` does; WHICH = gtsubset: those cameras, but only for the views the oracle test
keeps: the views placed are the same as with WHICH = oracle, their poses nearly exact). Environment switches, for diagnosis:

* ``RESCALE=1``: every placed camera's translation scaled so that view 0's orbit radius equals the depth of the
  query Gaussians' opacity-weighted centre (the orbit rig put at the reconstruction's own scale);
* ``DILATE=N``: the masks hull fusion carves with grown by N pixels (tolerance for a pose that is off by a little);
* ``TRUE_RADII=1``: each camera kept on its ray from the orbit centre (view 0's axis at view 0's orbit radius) but
  moved to the true ratio of its distance to the reference's (the radius read from one image taken out).

    git apply docs/probes/pose_free_orbit_placement.patch
    python docs/probes/pose_free_oracle_placement.py 7 oracle --dataset data/eval --split all --view-counts 4 8 \\
        --pose-free-views orbit --orbit-min-confidence 0.5 --out out/oracle7
    git apply -R docs/probes/pose_free_orbit_placement.patch

Prints the share of views within TOL (and the mean rescale factor); compare the eval.json with the unplaced run
by ``docs/probes/compare_paired.py``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import torch
from known_poses_orbit_noise import turned_on_orbit

import polysense.model.reconstruction.reconstructor as R
from polysense.core import dataset_format
from polysense.model.evaluation import metrics as M
from polysense.model.evaluation.evaluate import cli_main
from polysense.model.orbit_pose import decode_synchronized

TOL = float(sys.argv.pop(1))
TRUE_RADII = bool(os.environ.get("TRUE_RADII"))
radius_log_errors: list[float] = []
WHICH = sys.argv.pop(1)
RESCALE = bool(os.environ.get("RESCALE"))
DILATE = int(os.environ.get("DILATE", "0"))
errors: list[float] = []
factors: list[float] = []
pending: dict[str, float] = {}


def _gt_world_from_cam(source: str) -> np.ndarray:
    p = Path(source)
    cams, files = dataset_format.read_cameras(p.parent.parent)
    for cam, f in zip(cams, files):
        if Path(f["rgb"]).name == p.name:
            return np.asarray(cam.world_from_cam, np.float64)
    raise KeyError(source)


_orbit_cameras = R.Reconstructor._orbit_cameras


def orbit_cameras(self, views):
    T, confidence = _orbit_cameras(self, views)
    W = [_gt_world_from_cam(v.source) for v in views]
    oracle = np.ones(len(views))
    for i in range(1, len(views)):
        gt = np.linalg.inv(W[0]) @ W[i]
        err = float(M.rotation_angle_deg(T[i][:3, :3], gt[:3, :3]))
        oracle[i] = float(err <= TOL)
        errors.append(err)
    r0 = float(np.linalg.norm(W[0][:3, 3]))  # true distances to the object centre (the world origin)
    centre = None
    for i in range(1, len(views)):
        # the predicted orbit centre: on view 0's axis where view i's axis passes closest
        a, d = T[i][:3, 3], T[i][:3, 2]
        t = np.linalg.lstsq(np.stack([np.array([0, 0, 1.0]), -d], 1), a, rcond=None)[0]
        centre = np.array([0, 0, t[0]])
        ratio_pred = np.linalg.norm(a - centre) / t[0]
        ratio_gt = np.linalg.norm(W[i][:3, 3]) / r0
        radius_log_errors.append(float(np.log(ratio_pred / ratio_gt)))
        if TRUE_RADII:
            T[i][:3, 3] = centre + (a - centre) * (ratio_gt / ratio_pred)
    if RESCALE:  # view 0's orbit radius, for the with_poses hook below
        x = torch.from_numpy(np.stack([v.image for v in views])).permute(0, 3, 1, 2).float()
        size = self.orbit_pose.cfg.image_size
        if x.shape[-1] != size:
            x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", antialias=True).clamp(0, 1)
        with torch.inference_mode():
            angles = decode_synchronized(self.orbit_pose.all_pair_logits(x[None]), self.orbit_pose.cfg)
        pending["radius0"] = float(angles.radius[0, 0])
    if WHICH in ("gt", "gtnoise", "gtsubset"):
        if WHICH in ("gtnoise", "gtsubset"):
            W = list(turned_on_orbit(np.stack(W), TOL, np.random.default_rng(len(errors))))
        placed = oracle if WHICH == "gtsubset" else np.ones(len(views))
        return np.stack([np.linalg.inv(W[0]) @ w for w in W]), placed
    return T, (oracle if WHICH == "oracle" else confidence)


_with_poses = R.with_poses


def with_poses(out, T):
    r0 = pending.pop("radius0", None)
    if r0 is not None:  # the orbit cameras: scale the rig to the query Gaussians' centre depth
        w = out.query_opacity[0]
        centre = (out.query_means[0] * w[:, None]).sum(0) / w.sum().clamp_min(1e-9)
        factors.append(float(centre[2]) / r0)
        T = T.clone()
        T[..., :3, 3] *= factors[-1]
    return _with_poses(out, T)


R.Reconstructor._orbit_cameras = orbit_cameras
R.with_poses = with_poses
if DILATE:
    from scipy import ndimage

    _fusion_masks = R.fusion_masks

    def dilated_masks(fg_prob, K, cfg, threshold=0.5):
        masks, K2 = _fusion_masks(fg_prob, K, cfg, threshold)
        st = np.ones((2 * DILATE + 1, 2 * DILATE + 1), bool)
        return np.stack([ndimage.binary_dilation(m, structure=st) for m in masks]), K2

    R.fusion_masks = dilated_masks

rc = cli_main(sys.argv[1:])
e = np.asarray(errors)
print(f"views {len(e)}; within {TOL} deg: {float((e <= TOL).mean()):.3f}")
print(f"log radius-ratio error: RMS {np.sqrt(np.mean(np.square(radius_log_errors))):.3f}")
if factors:
    print(f"rescale factor {np.mean(factors):.3f} +- {np.std(factors):.3f}")
sys.exit(rc)
