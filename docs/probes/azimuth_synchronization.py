"""Probe: does synchronizing the two-view azimuth classifier over all pairs of views beat reading view 0 -> view i
alone? For N views the classifier (model/relative_azimuth.py) gives log p_ij(daz) for every ordered pair; the
azimuths a_1..a_{N-1} (a_0 = 0) maximizing sum_{i != j} log p_ij(a_j - a_i) come from
``relative_azimuth.synchronize``. Inputs exactly as ``polysense reconstruct`` prepares them (composited over
grey, the crop box from the background difference). Prints, per number of views, the share of views i >= 1
within one bin (15 deg) of the true azimuth difference to view 0: direct, synchronized, and among each view's
``top_bins`` (2) best synchronized bins (what the registration searches), with the elevation error.
Usage: CLASSIFIER.safetensors [DATASET (data/eval)]"""

import sys
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format, frames
from polysense.model import relative_azimuth as ra
from polysense.model.reconstruction.reconstruct import prepare_view

torch.set_num_threads(2)


def main():
    model = ra.load_azimuth_model(sys.argv[1])
    root = Path(sys.argv[2] if len(sys.argv) > 2 else "data/eval")
    objs = sorted(p for p in root.iterdir() if (p / "cameras.json").is_file())
    bins = model.cfg.bins
    for nv in (2, 4, 8):
        direct, synced, top2, el_err = [], [], [], []
        for d in objs:
            cams, files = dataset_format.read_cameras(d)
            cams, files = cams[:nv], files[:nv]
            views = [prepare_view(str(d / f["rgb"]), 64, i, model.cfg.source_px) for i, f in enumerate(files)]
            rgb = torch.from_numpy(np.stack([v.azimuth_image for v in views])).permute(0, 3, 1, 2).float()
            logp, sin_el = ra.pair_log_probs(model, rgb)
            ang = np.array([frames.orbit_angles_from_eye_world(np.asarray(c.world_from_cam)[:3, 3])[:2] for c in cams])
            true = np.round(np.mod(ang[:, 0] - ang[0, 0], 2 * np.pi) / (2 * np.pi) * bins).astype(int) % bins
            a = ra.synchronize(logp, np.random.default_rng(0))
            el = ra.view_elevations(sin_el)
            el_err += list(np.degrees(np.abs(el - ang[:, 1])))
            for j in range(1, nv):

                def ok(est):
                    dd = abs(int(est) - true[j])
                    return min(dd, bins - dd) <= 1

                direct.append(ok(np.argmax(logp[0, j])))
                synced.append(ok(a[j]))
                top2.append(any(ok(b) for b in np.argsort(-ra.conditional_scores(logp, a, j), kind="stable")[:2]))
        print(
            f"{nv} views ({len(direct)} views i >= 1): within one bin direct {np.mean(direct):.3f}, "
            f"synchronized {np.mean(synced):.3f}, in the top 2 synchronized bins {np.mean(top2):.3f}; "
            f"elevation error {np.mean(el_err):.1f} deg",
            flush=True,
        )


if __name__ == "__main__":
    main()
