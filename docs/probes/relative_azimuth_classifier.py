"""Probe: can a small two-view CNN, trained on the CPU on data/train (train split only), tell the relative
camera azimuth of two views of an unseen object (data/eval)? Early fusion: both 64² RGB images (composited
over one random background colour in training, grey at evaluation) stacked into 6 channels; outputs 24
azimuth-difference bins (15 deg, soft labels) and each view's elevation. Augmentation: swapped order (the
azimuth difference negates), a mirror of both images (negates too), colour jitter. Prints the held-out
top-1 / within-one-bin / top-3 accuracy (chance: 1/24, 3/24, 3/24) and the elevation error, and saves the
weights (safetensors). Usage: EPOCHS OUT.safetensors [TRAIN_ROOT ...] (default data/train; e.g. add an
rgb-only set: polysense generate --out data/pose_train --count 1500 --views 8 --resolution 64 --samples 32
--sensors rgb --no-write-glb --seed 10)."""

import sys
import time
import warnings

warnings.filterwarnings("ignore")
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import save_file

from polysense.core import dataset_format
from polysense.model.training.data import DataConfig, split_of

torch.set_num_threads(2)
torch.manual_seed(0)
BINS = 24


def orbit(T):
    t = T[:3, 3]
    return np.arctan2(t[1], t[0]), np.arcsin(t[2] / np.linalg.norm(t))


def load(root, max_views=8, only_train=True):
    imgs, az, el, obj = [], [], [], []
    for j, d in enumerate(sorted(p for p in Path(root).iterdir() if (p / "cameras.json").is_file())):
        meta = json.loads((d / "meta.json").read_text())
        if only_train and split_of(meta, DataConfig()) != "train":
            continue
        cams, files = dataset_format.read_cameras(d)
        for c, f in list(zip(cams, files))[:max_views]:
            im = Image.open(d / f["rgb"]).convert("RGBA").resize((64, 64), Image.BOX)
            imgs.append(np.asarray(im, np.float32) / 255.0)
            a, e = orbit(np.asarray(c.world_from_cam))
            az.append(a)
            el.append(e)
            obj.append(j)
    return np.stack(imgs), np.array(az), np.array(el), np.array(obj)


class PairNet(nn.Module):
    def __init__(self, c=48):
        super().__init__()

        def block(i, o):
            return nn.Sequential(
                nn.Conv2d(i, o, 3, 2, 1),
                nn.GroupNorm(8, o),
                nn.GELU(),
                nn.Conv2d(o, o, 3, 1, 1),
                nn.GroupNorm(8, o),
                nn.GELU(),
            )

        self.net = nn.Sequential(
            block(6, c),
            block(c, 2 * c),
            block(2 * c, 4 * c),
            block(4 * c, 4 * c),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
        )
        self.head = nn.Sequential(nn.Linear(4 * c, 256), nn.GELU(), nn.Linear(256, BINS + 2))

    def forward(self, x):
        y = self.head(self.net(x))
        return y[:, :BINS], torch.tanh(y[:, BINS:])  # azimuth-difference logits, sin(elevation) of both views


def composite(rgba, bg):
    return rgba[..., :3] * rgba[..., 3:] + bg * (1 - rgba[..., 3:])


def make_batch(imgs, az, el, pairs, rng, train):
    i, k = pairs[:, 0], pairs[:, 1]
    bg = (
        rng.uniform(0, 1, (len(pairs), 1, 1, 3)).astype(np.float32)
        if train
        else np.full((len(pairs), 1, 1, 3), 0.5, np.float32)
    )
    a, b = composite(imgs[i], bg), composite(imgs[k], bg)
    daz = np.mod(az[k] - az[i], 2 * np.pi)
    if train:
        flip = rng.random(len(pairs)) < 0.5
        a[flip], b[flip] = a[flip][:, :, ::-1], b[flip][:, :, ::-1]
        daz = np.where(flip, np.mod(-daz, 2 * np.pi), daz)
        gain = rng.uniform(0.8, 1.2, (len(pairs), 1, 1, 3)).astype(np.float32)
        a, b = np.clip(a * gain, 0, 1), np.clip(b * gain, 0, 1)
    x = torch.from_numpy(np.concatenate([a, b], -1)).permute(0, 3, 1, 2).contiguous() - 0.5
    centre = daz / (2 * np.pi) * BINS
    dist = np.abs(np.arange(BINS)[None] - centre[:, None])
    dist = np.minimum(dist, BINS - dist)
    soft = np.exp(-0.5 * dist**2)
    soft /= soft.sum(1, keepdims=True)
    return x, torch.from_numpy(soft).float(), torch.from_numpy(np.sin(np.stack([el[i], el[k]], 1))).float(), daz


def all_pairs(obj):
    out = []
    for o in np.unique(obj):
        idx = np.flatnonzero(obj == o)
        out += [(p, q) for p in idx for q in idx if p != q]
    return np.array(out)


def evaluate(model, imgs, az, el, pairs):
    model.eval()
    rng = np.random.default_rng(0)
    hits = np.zeros(3)
    els = []
    with torch.no_grad():
        for s in range(0, len(pairs), 256):
            x, _, sel, daz = make_batch(imgs, az, el, pairs[s : s + 256], rng, False)
            logits, pe = model(x)
            true_bin = np.round(daz / (2 * np.pi) * BINS).astype(int) % BINS
            top = torch.topk(logits, 3, 1).indices.numpy()
            d = np.abs(top[:, 0] - true_bin)
            d = np.minimum(d, BINS - d)
            hits += [(d == 0).sum(), (d <= 1).sum(), (top == true_bin[:, None]).any(1).sum()]
            els.append(np.degrees(np.abs(np.arcsin(pe.numpy().clip(-1, 1)) - np.arcsin(sel.numpy()))).ravel())
    model.train()
    return hits / len(pairs), float(np.concatenate(els).mean())


if __name__ == "__main__":
    epochs, out = int(sys.argv[1]), sys.argv[2]
    t0 = time.time()
    parts = [load(root) for root in (sys.argv[3:] or ["data/train"])]
    offsets = np.cumsum([0] + [p[3].max() + 1 for p in parts[:-1]])
    tr = tuple(np.concatenate([p[j] for p in parts]) for j in range(3)) + (
        np.concatenate([p[3] + o for p, o in zip(parts, offsets)]),
    )
    ev = load("data/eval", 4, only_train=False)
    ptr, pev = all_pairs(tr[3]), all_pairs(ev[3])
    print(
        f"train {len(tr[0])} images, {len(ptr)} pairs; eval {len(ev[0])} images, {len(pev)} pairs; load {time.time() - t0:.0f}s",
        flush=True,
    )
    model = PairNet()
    opt = torch.optim.AdamW(model.parameters(), 2e-3, weight_decay=0.05)
    steps = epochs * (len(ptr) // 64)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 2e-3, total_steps=steps, pct_start=0.05)
    rng = np.random.default_rng(0)
    step = 0
    for ep in range(epochs):
        perm = rng.permutation(len(ptr))
        tot = 0.0
        for s in range(0, len(perm) - 63, 64):
            x, soft, sel, _ = make_batch(*tr[:3], ptr[perm[s : s + 64]], rng, True)
            logits, pe = model(x)
            loss = -(soft * F.log_softmax(logits, 1)).sum(1).mean() + F.smooth_l1_loss(pe, sel, beta=0.05)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            tot += loss.item()
        acc, ele = evaluate(model, *ev[:3], pev)
        print(
            f"epoch {ep} loss {tot / (len(perm) // 64):.3f} eval top1 {acc[0]:.3f} within1 {acc[1]:.3f} top3 {acc[2]:.3f} "
            f"elev err {ele:.1f} deg  {time.time() - t0:.0f}s",
            flush=True,
        )
    save_file(model.state_dict(), out)
