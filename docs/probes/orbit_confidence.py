"""Probe: how the orbit-pose network's azimuth confidence sorts its views. Reads ``polysense eval-pose``'s
``orbit_pose_eval.json`` and prints, for each confidence threshold, the share of views (1.. of each object, at the
given view counts) kept and the share of those within 15 deg of the reference's azimuth. Used to pick
``ReconstructConfig.orbit_min_confidence`` on the development split (docs/eval_test6/PROTOCOL.md).

    python docs/probes/orbit_confidence.py out/orbit_pose_eval_dev/orbit_pose_eval.json [VIEWS ...]
"""

from __future__ import annotations

import json
import sys

import numpy as np


def main() -> None:
    rows = json.load(open(sys.argv[1]))["objects"]
    views = {int(v) for v in sys.argv[2:]} or {4, 8}
    conf = np.concatenate([r["azimuth_confidence"] for r in rows if r["views"] in views])
    ok = np.concatenate([r["azimuth_ok"] for r in rows if r["views"] in views]).astype(bool)
    print(f"{len(conf)} views at {sorted(views)} views; within 15 deg overall: {ok.mean():.3f}")
    print("| min confidence | kept | within 15 deg of those kept |")
    print("|---:|---:|---:|")
    for t in np.arange(0.0, 0.96, 0.05):
        keep = conf >= t
        share = ok[keep].mean() if keep.any() else float("nan")
        print(f"| {t:.2f} | {keep.mean():.3f} | {share:.3f} |")


if __name__ == "__main__":
    main()
