"""Probe: two checkpoints' validation terms on the same held-out objects (the first 16 of the ``cpu_shared``
recipe's validation split of data/train5k + data/train128, 4 views, fixed views and grey background: what
``polysense train`` validates on), so that the loss terms of runs on different data compare.

    python docs/probes/validation_same_objects.py runs/ckpt64/polysense_small.safetensors runs/shared/model.safetensors
"""

from __future__ import annotations

import dataclasses
import sys

import torch

from polysense.model import checkpoint as ckpt
from polysense.model.training.data import ObjectDataset
from polysense.model.training.train import preset, validate

KEYS = ("val_point_err", "val_chamfer", "val_normal", "val_fg", "val_rot_deg", "val_shared_err")


def main(paths: list[str]) -> None:
    torch.set_num_threads(1)
    cfg = dataclasses.replace(preset("cpu_shared"), data_roots=("data/train5k", "data/train128"))
    data = dataclasses.replace(cfg.data, background="fixed", max_objects=cfg.val_objects)
    val = ObjectDataset(cfg.data_roots, data, "val")
    for path in paths:
        model, _ = ckpt.load_model(path)
        terms = validate(model, val, cfg, torch.device("cpu"))
        print(path, {k: round(terms[k], 4) for k in KEYS if k in terms})


if __name__ == "__main__":
    main(sys.argv[1:])
