"""Probe: the fitted translation scale of known poses (known_poses.fit_translation_scale) on ground-truth poses,
unscaled and in units 3.7x too large: the factor found (true: 1), 4 views per object. Usage: N_OBJECTS."""

import sys
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format
from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import known_poses as kp
from polysense.model.reconstruction import reconstruct as R

torch.set_num_threads(2)
rec = R.Reconstructor(
    R.ReconstructConfig(checkpoint="model/checkpoints/polysense_small.safetensors", reference="first")
)
rows = []
for d in E.held_out_objects(Path("data/eval"), "all", int(sys.argv[1])):
    cams, files = dataset_format.read_cameras(d)
    ids = [int(i) for i in E.view_order(d.name, len(files), 0)[:4]]
    imgs = [d / files[i]["rgb"] for i in ids]
    W = kp.read_world_from_cam(d / "cameras.json", imgs)
    T = kp.relative_poses(W)
    r1 = rec.reconstruct(imgs, cam0_from_cam=T, pose_scale=None)
    s1 = rec.alignment_info[0]["pose_scale"]
    r2 = rec.reconstruct(imgs, cam0_from_cam=kp.scale_translations(T, 3.7), pose_scale=None)
    s2 = rec.alignment_info[0]["pose_scale"]
    rows.append((s1, s2 * 3.7))
    print(d.name, round(s1, 3), round(s2 * 3.7, 3), r1.timings_s.get("pose_scale"))
a = np.array(rows)
print("median", np.median(a, 0), "range", a.min(0), a.max(0))
