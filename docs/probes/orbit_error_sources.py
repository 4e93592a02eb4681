"""Probe: which of the orbit-pose network's readings limits RRA@15 -- the azimuths or the elevations (and
radii)? For each object of a dataset folder, the first N views of ``polysense eval``'s view order (seed 0)
are read as ``polysense reconstruct`` reads them (every pair, mirror-averaged, synchronized); RRA@15 over all
view pairs is then computed with the predicted angles, with the true elevation and radius in place of the
predicted ones (azimuth errors alone), and with the true azimuths (elevation and radius errors alone); and
the elevation error's RMS, split into a per-object bias and the part independent from view to view.

    python docs/probes/orbit_error_sources.py data/test6 [N=4] [WEIGHTS=model/checkpoints/orbit_pose.safetensors]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from polysense.model.checkpoint import ORBIT_POSE_CHECKPOINT, load_orbit_pose
from polysense.model.evaluation.evaluate import view_order
from polysense.model.orbit_pose import (
    OrbitAngles,
    cam0_from_cam_from_orbit,
    decode_synchronized,
    pair_rotation_errors_deg,
)
from polysense.model.training.train_orbit_pose import make_batch, pack_root


def main() -> None:
    torch.set_num_threads(1)
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 4
    net = load_orbit_pose(sys.argv[3] if len(sys.argv) > 3 else ORBIT_POSE_CHECKPOINT)
    pack = pack_root(Path(sys.argv[1]), net.cfg.image_size)
    rows: dict[str, list[float]] = {"predicted": [], "true elevation + radius": [], "true azimuth": []}
    el_err = []
    for rgba, angles, uid in zip(pack["rgba"], pack["angles"], pack["uid"]):
        sel = view_order(str(uid), len(rgba), 0)[:n]
        rgb, tgt = make_batch(rgba[None, sel], angles[None, sel], None, n)
        with torch.no_grad():
            p = decode_synchronized(net.all_pair_logits(rgb), net.cfg)
        t_az, t_el, t_r = tgt[..., 0].double(), tgt[..., 1].double(), tgt[..., 2].double()
        one = torch.ones_like(t_az)
        gt = cam0_from_cam_from_orbit(OrbitAngles(t_az, t_el, t_r, one))
        p_az, p_el, p_r = p.azimuth_rad.double(), p.elevation_rad.double(), p.radius.double()
        el_err.append(np.degrees((p_el - t_el).numpy()[0]))
        for name, (az, el, r) in {
            "predicted": (p_az, p_el, p_r),
            "true elevation + radius": (p_az, t_el, t_r),
            "true azimuth": (t_az, p_el, p_r),
        }.items():
            err = pair_rotation_errors_deg(cam0_from_cam_from_orbit(OrbitAngles(az, el, r, one)), gt)
            rows[name] += (err < 15).double().flatten().tolist()
    print(f"{sys.argv[1]}: {len(pack['uid'])} objects, {n}-view sets; RRA@15 over all view pairs")
    print("| angles | RRA@15 |")
    print("|---|---:|")
    for name, hits in rows.items():
        print(f"| {name} | {np.mean(hits):.3f} |")
    e = np.array(el_err)
    bias = e.mean(1, keepdims=True)
    print(
        f"elevation error RMS {np.sqrt((e**2).mean()):.1f} deg: per-object bias {np.sqrt((bias**2).mean()):.1f} deg, "
        f"independent per view {np.sqrt(((e - bias) ** 2).mean()):.1f} deg"
    )


if __name__ == "__main__":
    main()
