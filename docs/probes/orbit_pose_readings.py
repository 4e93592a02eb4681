"""Probe: RRA@15 of the orbit-pose network read three ways on the held-out split of a packed training set:
view 0's readings alone (``orbit_pose.decode``), every ordered pair synchronized (``decode_synchronized`` of
``all_pair_logits(mirror_average=False)``) and the same mirror-averaged (the shipped reading). Views in stored
order, grey background, at 2 / 4 / 8 views (note 0018).

    python docs/probes/orbit_pose_readings.py runs/orbit_pose/orbit_pose.safetensors 256 [THREADS]

Needs the packed cache ``runs/orbit_pose/pack_train5k_5000_64.npz`` that ``polysense train-pose`` writes.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from polysense.model.checkpoint import load_orbit_pose
from polysense.model.evaluation.metrics import camera_errors
from polysense.model.orbit_pose import (
    cam0_from_cam_from_orbit,
    decode,
    decode_synchronized,
    world_from_cam_orbit,
)
from polysense.model.training.train_orbit_pose import make_batch


def main() -> None:
    torch.set_num_threads(int(sys.argv[3]) if len(sys.argv) > 3 else 1)
    net = load_orbit_pose(sys.argv[1])
    z = np.load("runs/orbit_pose/pack_train5k_5000_64.npz")
    val = np.flatnonzero(z["val"])[: int(sys.argv[2])]
    rgba, ang = z["rgba"][val], z["angles"][val]
    for n in (2, 4, 8):
        res: dict[str, list[float]] = {"direct": [], "synchronized": [], "synchronized, mirror-averaged": []}
        for o in range(len(val)):
            rgb, tgt = make_batch(rgba[o : o + 1], ang[o : o + 1], None, n)
            w = world_from_cam_orbit(tgt[..., 0].double(), tgt[..., 1].double(), tgt[..., 2].double())
            gt = (torch.linalg.inv(w[:, :1]) @ w)[0].numpy()
            with torch.no_grad():
                readings = (
                    decode(net(rgb), net.cfg),
                    decode_synchronized(net.all_pair_logits(rgb, mirror_average=False), net.cfg),
                    decode_synchronized(net.all_pair_logits(rgb), net.cfg),
                )
            for key, a in zip(res, readings):
                res[key].append(camera_errors(cam0_from_cam_from_orbit(a)[0].double().numpy(), gt)["rra@15"])
        print(n, {k: round(float(np.mean(v)), 3) for k, v in res.items()}, flush=True)


if __name__ == "__main__":
    main()
