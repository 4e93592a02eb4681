import sys
import time
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format, frames
from polysense.model.evaluation import evaluate as E
from polysense.model.evaluation import metrics as M
from polysense.model.reconstruction import reconstruct as R
from polysense.model.reconstruction.mesh_extract import MeshConfig, extract_mesh, extract_mesh_from_gaussians
from polysense.model.training.data import DataConfig, load_object

torch.set_num_threads(2)
rec = R.Reconstructor(sys.argv[1], reference="first")
res = {}
for d in E.held_out_objects(Path(sys.argv[2]), "all", int(sys.argv[3])):
    meta = __import__("json").loads((d / "meta.json").read_text())
    obj = load_object(d, DataConfig(image_size=64))
    _, files = dataset_format.read_cameras(d)
    mesh = E._gt_mesh(d, meta)
    rng = np.random.default_rng(0)
    gt, _ = M.sample_mesh_points(mesh, 8192, rng)
    size = float((mesh.bounds[1] - mesh.bounds[0]).max())
    order = E.view_order(obj.uid, len(files), 0)
    for n in (1, 2, 4, 8):
        ids = [int(i) for i in order[:n]]
        r = rec.reconstruct([d / files[i]["rgb"] for i in ids])
        fg0 = np.isfinite(obj.depth_z[ids[0]])
        gtc = frames.depth_z_to_points_world(
            np.where(fg0, obj.depth_z[ids[0]], 0), obj.K_px[ids[0]], obj.world_from_cam[ids[0]]
        )[fg0]
        mp, _ = M.sample_gaussian_points(r.gaussians, 8192, rng)
        sim = M.align_prediction(r.output.points_cam0[0, 0].double().numpy()[fg0], gtc, mp, gt)
        out = {"gauss": M.chamfer_fscore(M.apply_similarity(sim, mp), gt, size)["fscore@0.05"]}
        for res_ in (32, 48, 64):
            t0 = time.time()
            gm = extract_mesh_from_gaussians(r.gaussians, MeshConfig(resolution=res_))
            tt = time.time() - t0
            out[f"gmesh{res_}"] = (
                M.chamfer_fscore(M.apply_similarity(sim, M.sample_mesh_points(gm, 8192, rng)[0]), gt, size)[
                    "fscore@0.05"
                ]
                if len(gm.faces)
                else 0.0
            )
            out[f"gmesh{res_}_t"] = tt
        t = r.view_trusted
        tm = extract_mesh(
            r.depth_z[t], r.K_model_px[t], r.cam0_from_cam[t], r.fg_prob[t], r.colors_rgb[t], MeshConfig(resolution=48)
        )
        out["tsdf48"] = (
            M.chamfer_fscore(M.apply_similarity(sim, M.sample_mesh_points(tm, 8192, rng)[0]), gt, size)["fscore@0.05"]
            if len(tm.faces)
            else 0.0
        )
        for k, v in out.items():
            res.setdefault((n, k), []).append(v)
for n in (1, 2, 4, 8):
    print(n, {k: round(float(np.mean(v)), 3) for (nn, k), v in res.items() if nn == n})
