import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format
from polysense.model import checkpoint as ckpt
from polysense.model.training.data import DataConfig, load_object, make_item

torch.set_num_threads(2)
m, cfg = ckpt.load_model(None)
feats = {}
m.norm.register_forward_hook(lambda mod, i, o: feats.__setitem__("t", o.detach()))


def az(T):
    c = T[:3, 3]
    return np.arctan2(c[1], c[0])


def collect(root, n_obj):
    X, Y = [], []
    objs = dataset_format.list_objects(Path(root))[:n_obj]
    for d in objs:
        obj = load_object(d, DataConfig(image_size=64))
        for i in range(1, 8):
            it = make_item(
                obj,
                np.array([0, i]),
                DataConfig(image_size=64),
                np.random.default_rng(i),
                background_rgb=np.array([0.5, 0.5, 0.5]),
            )
            with torch.no_grad():
                m(torch.from_numpy(it["images"])[None])
            t = feats["t"]  # [B*V, T, D]
            x = torch.cat([t[1, 0], t[1, 1:].mean(0), t[0, 1:].mean(0)]).numpy()
            daz = (az(obj.world_from_cam[i]) - az(obj.world_from_cam[0])) % (2 * np.pi)
            X.append(x)
            Y.append(int(daz / (2 * np.pi) * 8) % 8)
    return np.array(X), np.array(Y)


Xtr, Ytr = collect("data/train", 200)
Xte, Yte = collect("data/eval", 27)
mu, sd = Xtr.mean(0), Xtr.std(0) + 1e-6
Xtr, Xte = (Xtr - mu) / sd, (Xte - mu) / sd
lin = torch.nn.Linear(Xtr.shape[1], 8)
opt = torch.optim.Adam(lin.parameters(), 1e-3, weight_decay=1e-3)
xt, yt = torch.tensor(Xtr, dtype=torch.float32), torch.tensor(Ytr)
for s in range(2000):
    loss = torch.nn.functional.cross_entropy(lin(xt), yt)
    opt.zero_grad()
    loss.backward()
    opt.step()
acc_tr = (lin(xt).argmax(1) == yt).float().mean().item()
pred = lin(torch.tensor(Xte, dtype=torch.float32)).argmax(1).numpy()
acc = (pred == Yte).mean()
within1 = (np.minimum((pred - Yte) % 8, (Yte - pred) % 8) <= 1).mean()
print(
    f"train acc {acc_tr:.3f}  held-out acc {acc:.3f} (chance 0.125), within one bin {within1:.3f} (chance 0.375), n={len(Yte)}"
)
