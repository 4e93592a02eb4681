"""Probe: registered poses with an oracle trust (a view is kept iff its symmetry-blind registration error is
small), to see whether trust alone can make views pay off; also dumps per-view features for a trust test.
Usage: CK THRESHOLD N_OBJECTS MODE FUSION SIL_WEIGHT; MODE oracle (trust = true error < THRESHOLD) or stats
(the reconstructor's own trust); FUSION filter (consistency filter), carve (silhouette carving) or none."""

import json
import sys
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from polysense.core import frames
from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import reconstruct as R
from polysense.model.training.data import DataConfig, load_object

torch.set_num_threads(2)
ck, thr, nobj = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
mode = sys.argv[4] if len(sys.argv) > 4 else "oracle"
fusion = sys.argv[5] if len(sys.argv) > 5 else "filter"
from polysense.model.reconstruction.view_alignment import AlignConfig

sw = float(sys.argv[6]) if len(sys.argv) > 6 else 1.0
rec = R.Reconstructor(
    R.ReconstructConfig(
        checkpoint=ck,
        align=AlignConfig(silhouette_weight=sw),
        consistency_footprints=0.0 if fusion != "filter" else 2.0,
        reference="first",
    ),
    carve_estimated_poses=fusion == "carve",
)
cur = {}
orig_rec = rec.reconstruct


def wrapped(paths, cam0_from_cam=None, progress=None):
    d = Path(paths[0]).parent.parent
    cur["obj"] = load_object(d, DataConfig(image_size=64))
    cur["ids"] = [int(Path(p).stem) for p in paths]
    return orig_rec(paths, cam0_from_cam=cam0_from_cam)


rec.reconstruct = wrapped
orig_align = R._realign_views
rows = []


def realign(out, cfg=None):
    out2, info = orig_align(out, cfg)
    obj, ids = cur["obj"], cur["ids"]
    c0w = frames.invert_rigid(obj.world_from_cam[ids[0]])
    surf0 = cKDTree(frames.transform_points(c0w, obj.surface_world))
    T = out2.cam0_from_cam[0].double().numpy()
    for k in range(1, len(ids)):
        dz = obj.depth_z[ids[k]]
        fg = np.isfinite(dz)
        if fg.sum() < 3:
            continue
        pts = frames.depth_z_to_points_cam_cv(np.where(fg, dz, 0), obj.K_px[ids[k]])[fg]
        reg = float(np.median(surf0.query(frames.transform_points(T[k], pts))[0]))
        info[k]["true_reg"] = reg
        rows.append(
            {
                "n": len(ids),
                "family": obj.family,
                "reg": reg,
                **{kk: vv for kk, vv in info[k].items() if isinstance(vv, (int, float, bool, str))},
            }
        )
        if mode == "oracle":
            info[k]["trusted"] = reg < thr
    return out2, info


R._realign_views = realign
cfg = E.EvalConfig(dataset=Path("data/eval"), reconstruct=E.ReconstructConfig(reference="first"))
recs = []
for d in E.held_out_objects(Path("data/eval"), "all", nobj):
    recs += E.evaluate_object(rec, d, (1, 2, 4, 8), cfg)
for n in (1, 2, 4, 8):
    f = [r["merged"]["fscore@0.05"] for r in recs if r["views"] == n]
    lo = [r["views_left_out"] for r in recs if r["views"] == n]
    print(n, "F@0.05 %.4f" % np.mean(f), "left out %.2f" % np.mean(lo))
json.dump(rows, open(f"/tmp/registration_rows_{mode}.json", "w"))
a = np.array([r["reg"] for r in rows])
print("views", len(a), "frac reg<0.03", (a < 0.03).mean(), "<0.05", (a < 0.05).mean(), "median", np.median(a))
