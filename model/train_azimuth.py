"""``polysense train-azimuth``: train the two-view relative-azimuth classifier (model/relative_azimuth.py).

Data: generator dataset folders (RGB only is enough: ``polysense generate --sensors rgb``); only objects of the
**train** split (``polysense.model.training.data.split_of``) are read, so the held-out family and uids never train. Each
view's labels come from its ``world_from_cam``: azimuth and elevation of the camera centre about the object at
the origin (``frames.orbit_angles_from_eye_world``). Every ordered pair of views of one object is a sample;
its target is the azimuth difference ``az_j - az_i`` in ``bins`` classes (a Gaussian soft label of one bin's
width) and both ``sin(elevation)``.

Inputs as at inference: the RGBA image resized to ``source_px``, composited over one random colour per pair
(grey at validation), an object-centred square crop around the alpha box with a random 1.1-1.4 margin and a
shift of up to 8 % of its half side (the box from the alpha here; at inference from the background
difference), resampled to ``crop_px``. Augmentations that keep the label known: both crops mirrored (negates
the difference), one colour gain per pair.

Optimizer: AdamW with a one-cycle schedule. Validation after every epoch: top-1, within-one-bin (15 deg) and
elevation error on every ordered pair of the first ``val_views`` views of each object in ``val_root``, with
the test-time averaging of :func:`relative_azimuth.symmetric_log_probs`. The weights are written after every
epoch (atomically; safetensors + JSON with the config and the validation history). A rerun starts over.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from polysense.core import dataset_format, frames
from polysense.model.relative_azimuth import (
    AzimuthConfig,
    AzimuthPairNet,
    foreground_box,
    object_crops,
    save_azimuth_model,
    symmetric_log_probs,
)


@dataclasses.dataclass(frozen=True)
class TrainAzimuthConfig:
    data_roots: tuple[Path, ...] = (Path("data/pose_train64"),)
    """Dataset folders to train on (train-split objects only)."""
    val_root: Path | None = Path("data/eval")
    """Held-out dataset scored after every epoch (every object in it); None to skip."""
    out: Path = Path("runs/azimuth/azimuth.safetensors")
    """Weights (.safetensors; the JSON config beside it)."""
    epochs: int = 3
    """The defaults are the measured run of docs/model_training.md (64² renders, 48² crops, 3 epochs)."""
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 0.05
    max_views: int = 8
    """Views read per object (the first ones)."""
    val_views: int = 4
    """Validation pairs: every ordered pair of an object's first ``val_views`` views."""
    margin_range: tuple[float, float] = (1.1, 1.4)
    shift_fraction: float = 0.08
    augment: bool = True
    """Random background colour, crop margin and shift, mirror and colour gain in training (off: the
    validation inputs, e.g. to check that a small set can be fitted)."""
    max_objects: int = 0
    """Read at most this many objects per root (0: all)."""
    seed: int = 0
    threads: int = 2
    model: AzimuthConfig = AzimuthConfig()


@dataclasses.dataclass
class PairData:
    """Views of many objects: images [N, S, S, 4] uint8 RGBA, alpha boxes [N, 3], azimuth / elevation [N]
    (rad), object index [N], family [N]."""

    images: np.ndarray
    boxes: np.ndarray
    azimuth: np.ndarray
    elevation: np.ndarray
    obj: np.ndarray
    family: np.ndarray

    def pairs(self, max_view: int | None = None) -> np.ndarray:
        """[P, 2] every ordered pair (i, j), i != j, of views of one object (its first ``max_view`` views)."""
        out = []
        for o in np.unique(self.obj):
            idx = np.nonzero(self.obj == o)[0][:max_view]
            i, j = np.meshgrid(idx, idx, indexing="ij")
            off = i != j
            out.append(np.stack([i[off], j[off]], 1))
        return np.concatenate(out) if out else np.zeros((0, 2), np.int64)


def load_views(roots, source_px: int, max_views: int = 8, only_train: bool = True, max_objects: int = 0) -> PairData:
    """Read the views of every object folder (``cameras.json``) under ``roots``; unreadable objects are skipped
    with a message naming them."""
    from PIL import Image

    from polysense.model.training.data import DataConfig, split_of

    imgs, boxes, az, el, obj, fam = [], [], [], [], [], []
    n_obj = 0
    for root in roots:
        dirs = sorted(p for p in Path(root).iterdir() if (p / "cameras.json").is_file())
        if not dirs:
            raise ValueError(f"train_azimuth.py: {root}: no object folders (cameras.json) found")
        taken = 0
        for d in dirs:
            try:
                meta = json.loads((d / "meta.json").read_text()) if (d / "meta.json").is_file() else {}
                if only_train and split_of(meta, DataConfig()) != "train":
                    continue
                cams, files = dataset_format.read_cameras(d)
                views = []
                for c, f in list(zip(cams, files))[:max_views]:
                    with Image.open(d / f["rgb"]) as im:
                        im = im.convert("RGBA")
                        if im.size != (source_px, source_px):
                            im = im.resize(
                                (source_px, source_px), Image.BILINEAR if im.size[0] < source_px else Image.BOX
                            )
                        a = np.asarray(im, np.uint8)
                    e_az, e_el, _ = frames.orbit_angles_from_eye_world(np.asarray(c.world_from_cam)[:3, 3])
                    views.append((a, e_az, e_el))
            except (OSError, ValueError, KeyError) as e:
                print(f"train_azimuth.py: skipping {d}: {e}")
                continue
            for a, e_az, e_el in views:
                imgs.append(a)
                boxes.append(foreground_box(a[..., 3] > 127))
                az.append(e_az)
                el.append(e_el)
                obj.append(n_obj)
                fam.append(meta.get("family", "?"))
            n_obj += 1
            taken += 1
            if max_objects and taken >= max_objects:
                break
    if not imgs:
        raise ValueError(f"train_azimuth.py: no usable views in {[str(r) for r in roots]}")
    return PairData(np.stack(imgs), np.stack(boxes), np.array(az), np.array(el), np.array(obj), np.array(fam))


def soft_labels(daz: np.ndarray, bins: int) -> np.ndarray:
    """[N, bins] Gaussian soft label (sigma one bin, circular) of azimuth differences daz [N] (rad)."""
    centre = np.mod(daz, 2 * np.pi) / (2 * np.pi) * bins
    dist = np.abs(np.arange(bins)[None] - centre[:, None])
    dist = np.minimum(dist, bins - dist)
    soft = np.exp(-0.5 * dist**2)
    return soft / soft.sum(1, keepdims=True)


def make_batch(data: PairData, pairs: np.ndarray, cfg: TrainAzimuthConfig, rng: np.random.Generator | None):
    """(x [B, 6, S, S] in [-0.5, 0.5], soft labels [B, bins], sin elevations [B, 2], daz [B] rad); ``rng``
    None: validation (grey, centred, fixed margin, no augmentation)."""
    mc = cfg.model
    i, j = pairs[:, 0], pairs[:, 1]
    b = len(pairs)
    train = rng is not None
    augment = train and cfg.augment
    bg = torch.from_numpy(rng.uniform(0, 1, (b, 3)).astype(np.float32)) if augment else torch.full((b, 3), 0.5)

    def crop(idx):
        x = torch.from_numpy(data.images[idx]).permute(0, 3, 1, 2).float() / 255.0
        x = x[:, :3] * x[:, 3:] + bg[:, :, None, None] * (1 - x[:, 3:])
        boxes = torch.from_numpy(data.boxes[idx])
        if not augment:
            return object_crops(x, boxes, mc.crop_px, torch.full((b,), mc.margin))
        margin = torch.from_numpy(rng.uniform(*cfg.margin_range, b).astype(np.float32))
        shift = torch.from_numpy(rng.uniform(-cfg.shift_fraction, cfg.shift_fraction, (b, 2)).astype(np.float32))
        return object_crops(x, boxes, mc.crop_px, margin, shift * (boxes[:, 2:] * margin[:, None]))

    a, c = crop(i), crop(j)
    daz = np.mod(data.azimuth[j] - data.azimuth[i], 2 * np.pi)
    if augment:
        flip = rng.random(b) < 0.5
        ft = torch.from_numpy(flip)
        a[ft], c[ft] = a[ft].flip(-1), c[ft].flip(-1)
        daz = np.where(flip, np.mod(-daz, 2 * np.pi), daz)
        gain = torch.from_numpy(rng.uniform(0.8, 1.2, (b, 3, 1, 1)).astype(np.float32))
        a, c = (a * gain).clamp(0, 1), (c * gain).clamp(0, 1)
    x = torch.cat([a, c], 1) - 0.5
    sin_el = torch.from_numpy(np.sin(np.stack([data.elevation[i], data.elevation[j]], 1))).float()
    return x, torch.from_numpy(soft_labels(daz, mc.bins)).float(), sin_el, daz


def loss_fn(model: AzimuthPairNet, x, soft, sin_el) -> torch.Tensor:
    logits, pred_el = model(x)
    return -(soft * F.log_softmax(logits, 1)).sum(1).mean() + F.smooth_l1_loss(pred_el, sin_el, beta=0.05)


def validate(model: AzimuthPairNet, data: PairData, pairs: np.ndarray, cfg: TrainAzimuthConfig) -> dict:
    """top1 / within1 (one bin) / mean elevation error (deg) over ``pairs``, with test-time averaging, and
    within1 per family."""
    bins = cfg.model.bins
    was = model.training
    model.eval()
    dist, el_err = [], []
    with torch.inference_mode():
        for s in range(0, len(pairs), 256):
            x, _, sin_el, daz = make_batch(data, pairs[s : s + 256], cfg, None)
            logp, pe = symmetric_log_probs(model, x)
            true_bin = np.round(daz / (2 * np.pi) * bins).astype(int) % bins
            d = np.abs(logp.argmax(1).numpy() - true_bin)
            dist.append(np.minimum(d, bins - d))
            el_err.append(np.degrees(np.abs(np.arcsin(pe.numpy().clip(-1, 1)) - np.arcsin(sin_el.numpy()))).ravel())
    model.train(was)
    d = np.concatenate(dist)
    fam = data.family[pairs[:, 0]]
    return {
        "pairs": int(len(pairs)),
        "top1": float(np.mean(d == 0)),
        "within1": float(np.mean(d <= 1)),
        "elevation_err_deg": float(np.concatenate(el_err).mean()),
        "within1_by_family": {str(f): float(np.mean(d[fam == f] <= 1)) for f in np.unique(fam)},
    }


def train_azimuth(cfg: TrainAzimuthConfig) -> dict:
    """Train, validate every epoch, write ``cfg.out``; returns the summary (also in the JSON's meta)."""
    from tqdm import tqdm

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    data = load_views(cfg.data_roots, cfg.model.source_px, cfg.max_views, True, cfg.max_objects)
    pairs = data.pairs()
    val = val_pairs = None
    if cfg.val_root is not None:
        val = load_views([cfg.val_root], cfg.model.source_px, cfg.max_views, False, cfg.max_objects)
        val_pairs = val.pairs(cfg.val_views)
    print(
        f"train-azimuth: {len(np.unique(data.obj))} objects, {len(data.images)} views, {len(pairs)} pairs"
        + (f"; validation {len(val_pairs)} pairs" if val is not None else "")
        + f"; loaded in {time.perf_counter() - t0:.0f} s"
    )
    model = AzimuthPairNet(cfg.model)
    opt = torch.optim.AdamW(model.parameters(), cfg.lr, weight_decay=cfg.weight_decay)
    per_epoch = len(pairs) // cfg.batch_size
    if per_epoch < 1:
        raise ValueError(f"train_azimuth.py: {len(pairs)} pairs is less than one batch of {cfg.batch_size}")
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.epochs * per_epoch, pct_start=0.05)
    history = []
    for ep in range(cfg.epochs):
        perm = rng.permutation(len(pairs))
        total, t_ep = 0.0, time.perf_counter()
        bar = tqdm(range(per_epoch), desc=f"epoch {ep + 1}/{cfg.epochs}", unit="batch", mininterval=5)
        for s in bar:
            x, soft, sin_el, _ = make_batch(data, pairs[perm[s * cfg.batch_size : (s + 1) * cfg.batch_size]], cfg, rng)
            loss = loss_fn(model, x, soft, sin_el)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item()
            bar.set_postfix(
                loss=f"{total / (s + 1):.3f}", pairs_s=f"{(s + 1) * cfg.batch_size / (time.perf_counter() - t_ep):.0f}"
            )
        row = {"epoch": ep + 1, "loss": total / per_epoch, "epoch_s": time.perf_counter() - t_ep}
        if val is not None:
            row["val"] = validate(model, val, val_pairs, cfg)
        history.append(row)
        print(
            "train-azimuth: "
            + json.dumps(
                {k: v for k, v in row.items() if k != "val"}
                | ({k: v for k, v in row["val"].items() if k != "within1_by_family"} if "val" in row else {})
            )
        )
        summary = {
            "objects": int(len(np.unique(data.obj))),
            "views": int(len(data.images)),
            "pairs": int(len(pairs)),
            "data_roots": [str(r) for r in cfg.data_roots],
            "val_root": None if cfg.val_root is None else str(cfg.val_root),
            "train_s": time.perf_counter() - t0,
            "history": history,
            "train_config": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
        }
        save_azimuth_model(cfg.out, model, summary)
    return summary


def cli_main(argv: list[str] | None = None) -> int:
    """``polysense train-azimuth [fields ...]`` (tyro CLI over TrainAzimuthConfig)."""
    import tyro

    cfg = tyro.cli(TrainAzimuthConfig, args=argv, description=__doc__.split("\n\n")[0])
    summary = train_azimuth(cfg)
    print(json.dumps({k: v for k, v in summary.items() if k not in ("history", "train_config")}))
    return 0
