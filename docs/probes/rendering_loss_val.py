"""Probe: the rendering term (LossConfig.render, model/reconstruction/gaussian_render.py) and the geometric validation terms of
checkpoints on the held-out split of data/train (16 objects, 4 fixed views, as `polysense train` validates),
whether or not they were trained with it. Usage: CK [CK ...] (fourth session: the shipped checkpoint and
runs/ft_ctrl/model.safetensors, runs/ft_render/model.safetensors)."""

import dataclasses
import sys

import torch

from polysense.model import checkpoint as ckpt
from polysense.model.training.data import ObjectDataset
from polysense.model.training.train import preset, validate

torch.set_num_threads(2)
cfg = preset("cpu")
cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, render=1.0))
ds = ObjectDataset(
    ["data/train"], dataclasses.replace(cfg.data, background="fixed", max_objects=cfg.val_objects), "val"
)
for path in sys.argv[1:]:
    model, _ = ckpt.load_model(path)
    with torch.no_grad():
        v = validate(model, ds, cfg, torch.device("cpu"))
    print(
        f"{path}: render {v['val_render']:.4f}  chamfer {v['val_chamfer']:.4f}  point_err {v['val_point_err']:.4f}  "
        f"normal {v['val_normal']:.4f}  fg {v['val_fg']:.4f}"
    )
