"""Probe: how the orbit-pose network's wrong azimuths are distributed. For each object of a dataset folder, the
first N views of ``polysense eval``'s view order (seed 0) are read as ``polysense reconstruct`` reads them
(every pair, mirror-averaged, synchronized); prints the histogram of |azimuth error| of views 1.. against the
reference in 30-degree bins (a front-back flip of a symmetric shape shows as errors near 180 deg, a left-right
mirror confusion as the azimuth of minus the true difference) (note 0018).

    python docs/probes/orbit_azimuth_errors.py data/test6 [N=8]
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import torch

from polysense.model.checkpoint import ORBIT_POSE_CHECKPOINT, load_orbit_pose
from polysense.model.evaluation.evaluate import view_order
from polysense.model.orbit_pose import decode_synchronized
from polysense.model.training.train_orbit_pose import make_batch, pack_root


def main() -> None:
    torch.set_num_threads(1)
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 8
    net = load_orbit_pose(ORBIT_POSE_CHECKPOINT)
    pack = pack_root(Path(sys.argv[1]), net.cfg.image_size)
    errs, mirror = [], []
    for rgba, angles, uid in zip(pack["rgba"], pack["angles"], pack["uid"]):
        sel = view_order(str(uid), len(rgba), 0)[:n]
        rgb, tgt = make_batch(rgba[None, sel], angles[None, sel], None, n)
        with torch.no_grad():
            ang = decode_synchronized(net.all_pair_logits(rgb), net.cfg)
        d = torch.remainder(ang.azimuth_rad[0, 1:] - tgt[0, 1:, 0] + math.pi, 2 * math.pi) - math.pi
        errs += np.degrees(d.abs().numpy()).tolist()
        m = torch.remainder(ang.azimuth_rad[0, 1:] + tgt[0, 1:, 0] + math.pi, 2 * math.pi) - math.pi  # vs -truth
        mirror += np.degrees(m.abs().numpy()).tolist()
    errs, mirror = np.array(errs), np.array(mirror)
    print(f"{sys.argv[1]}: {len(errs)} views ({n}-view sets); |azimuth error| histogram")
    print("| error | share of views |")
    print("|---|---:|")
    for lo in range(0, 180, 30):
        print(f"| {lo}–{lo + 30}° | {np.mean((errs >= lo) & (errs < lo + 30) | ((lo == 150) & (errs >= 180))):.3f} |")
    wrong = errs >= 15
    print(
        f"within 15°: {np.mean(~wrong):.3f}; within 30°: {np.mean(errs < 30):.3f}; of the views beyond 15°, "
        f"{np.mean(errs[wrong] >= 150):.3f} are within 30° of a 180° flip and {np.mean(mirror[wrong] < 15):.3f} "
        "within 15° of the mirrored azimuth (minus the true difference)"
    )


if __name__ == "__main__":
    main()
