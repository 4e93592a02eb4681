"""Probe: what limits the share of views the orbit-pose network places within 7 deg (what placement needs, note
0020) -- its azimuths or its elevations -- and whether a finer reading of the same logits helps.

On the first N held-out objects of the packed training cache (grey background, stored view order, V views), each
object's views are read as ``polysense reconstruct`` reads them (every pair, mirror-averaged, synchronized) and
every view's rotation error relative to view 0 is computed with: the network's angles; the synchronization run on
the azimuth log-probabilities interpolated to 1-deg bins ("fine"); either of those with the true elevations; and
the true azimuths with the network's elevations. The radius is the truth throughout (it does not enter rotations).
Prints the share within 7 deg (all views, and the far ones: > 90 deg from view 0), within 15 deg and the median.

    python docs/probes/orbit_precision_sources.py 128 8 [WEIGHTS=model/checkpoints/orbit_pose.safetensors]

Needs ``runs/orbit_pose/pack_train5k_5000_64.npz`` (written by ``polysense train-pose``).
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from polysense.model.checkpoint import ORBIT_POSE_CHECKPOINT, load_orbit_pose
from polysense.model.evaluation.metrics import rotation_angle_deg
from polysense.model.orbit_pose import OrbitAngles, cam0_from_cam_from_orbit, decode_synchronized, synchronize
from polysense.model.training.train_orbit_pose import make_batch


def finer_bins(logp: torch.Tensor, factor: int) -> torch.Tensor:
    """Log-probabilities [..., A * factor]: the probabilities interpolated linearly between the (circular) bins."""
    p = logp.exp()
    a = p.shape[-1]
    t = torch.arange(a * factor) / factor
    i0 = t.floor().long()
    w = t - i0
    q = p[..., i0 % a] * (1 - w) + p[..., (i0 + 1) % a] * w
    return (q / q.sum(-1, keepdim=True)).clamp_min(1e-12).log()


def main() -> None:
    torch.set_num_threads(1)
    n_obj, v = int(sys.argv[1]), int(sys.argv[2])
    net = load_orbit_pose(sys.argv[3] if len(sys.argv) > 3 else ORBIT_POSE_CHECKPOINT)
    cfg = net.cfg
    z = np.load("runs/orbit_pose/pack_train5k_5000_64.npz")
    val = np.flatnonzero(z["val"])[:n_obj]
    errors: dict[str, list[float]] = {}
    far: list[bool] = []
    factor = 10
    for o in val:
        rgb, tgt = make_batch(z["rgba"][o : o + 1], z["angles"][o : o + 1], None, v)
        t_az, t_el, t_r = tgt[..., 0].double(), tgt[..., 1].double(), tgt[..., 2].double()
        one = torch.ones_like(t_az)
        gt = cam0_from_cam_from_orbit(OrbitAngles(t_az, t_el, t_r, one))[0].numpy()
        with torch.no_grad():
            out = net.all_pair_logits(rgb)
            shipped = decode_synchronized(out, cfg)
        best, _ = synchronize(finer_bins(out.azimuth_logits.log_softmax(-1), factor))
        fine = best.double() * (2 * np.pi / (cfg.azimuth_bins * factor)) + float(cfg.azimuth_centres_rad[0])
        fine[0] = 0.0
        az, el = shipped.azimuth_rad.double(), shipped.elevation_rad.double()
        variants = {
            "network's angles": (az, el),
            "fine azimuth reading": (fine[None], el),
            "true elevations": (az, t_el),
            "fine azimuth reading, true elevations": (fine[None], t_el),
            "true azimuths": (t_az, el),
        }
        far += [rotation_angle_deg(np.eye(3), gt[k, :3, :3]) > 90 for k in range(1, v)]
        for name, (a, e) in variants.items():
            pred = cam0_from_cam_from_orbit(OrbitAngles(a, e, t_r, one))[0].numpy()
            errors.setdefault(name, []).extend(rotation_angle_deg(pred[k, :3, :3], gt[k, :3, :3]) for k in range(1, v))
    far_a = np.array(far)
    print(f"{len(val)} held-out objects, {v} views; rotation error of each view relative to view 0")
    print("| angles | within 7° | far views within 7° | within 15° | median |")
    print("|---|---:|---:|---:|---:|")
    for name, e in errors.items():
        e = np.array(e)
        print(
            f"| {name} | {np.mean(e <= 7):.3f} | {np.mean(e[far_a] <= 7):.3f} | {np.mean(e <= 15):.3f} | {np.median(e):.1f}° |"
        )


if __name__ == "__main__":
    main()
