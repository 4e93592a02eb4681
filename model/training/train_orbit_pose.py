"""Train :class:`polysense.model.orbit_pose.OrbitPoseNet` on generator datasets (images in, orbit angles out).

Every object's views are packed once into one uint8 array file (premultiplied sRGB + alpha at the network's
input size, plus each view's azimuth / elevation / radius read from ``world_from_cam``; :func:`pack_roots`),
so a step costs only the network. A step draws ``batch`` train-split objects, a random order of all their
views (the first is the reference), one random background colour per object and, for half the objects, a
left-right mirror of every view (which negates every relative azimuth). Loss: cross-entropy against Gaussian
soft labels over the azimuth and elevation bins (and, with ``--model.elevation-delta-bins``, over the pair
elevation-difference bins), plus L1 on the log radius. ``--init-from`` starts a second stage from given weights. Validation: the held-out split
(``model/training/data.split_of``) over a grey background in stored view order, scored by
``metrics.camera_errors`` (RRA@15 over all view pairs, as ``polysense eval`` reports it).

A run writes ``RUN/orbit_pose.safetensors`` (+ ``.json``) and ``RUN/state.safetensors`` (optimizer, step) every
``ckpt_every`` steps and resumes from them when restarted with the same ``run_dir``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from polysense.core import dataset_format, frames
from polysense.core.errors import InputError
from polysense.model.orbit_pose import (
    OrbitPoseConfig,
    OrbitPoseNet,
    cam0_from_cam_from_orbit,
    circular_soft_labels,
    decode,
    linear_soft_labels,
)
from polysense.model.training.data import DataConfig, read_meta, resize_area, split_of


@dataclasses.dataclass(frozen=True)
class OrbitPoseTrainConfig:
    """``polysense train-pose`` (tyro CLI)."""

    data_roots: tuple[str, ...] = ("data/train5k", "data/train128")
    run_dir: str = "runs/orbit_pose"
    export: str = ""
    """Also copy the final weights (+ .json) here (e.g. model/checkpoints/orbit_pose.safetensors)."""
    steps: int = 7000
    batch: int = 16
    """Objects per step (each gives views-1 pairs with its reference view)."""
    views: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 200
    azimuth_sigma_deg: float = 10.0
    elevation_sigma_deg: float = 4.0
    elevation_delta_sigma_deg: float = 3.0
    """Soft labels of the pair elevation difference (with ``--model.elevation-delta-bins`` > 0)."""
    radius_weight: float = 1.0
    val_objects: int = 256
    val_every: int = 1000
    ckpt_every: int = 250
    seed: int = 0
    threads: int = 2
    model: OrbitPoseConfig = OrbitPoseConfig()
    init_from: str = ""
    """A second stage: start from these weights (e.g. runs/orbit_pose/orbit_pose.safetensors) with a fresh
    optimizer and learning-rate schedule. Ignored when ``run_dir`` already holds a run to resume."""


# --- packing -------------------------------------------------------------------------------------------


def pack_root(root: Path, size: int) -> dict[str, np.ndarray]:
    """Every object of one dataset folder: rgba [N, V, S, S, 4] uint8 (premultiplied sRGB, alpha), angles
    [N, V, 3] float32 (azimuth, elevation rad; radius), val [N] bool (held-out split), uid [N]. Objects with
    fewer views than the most common count are skipped; a folder without objects is an InputError."""
    from PIL import Image

    dirs = sorted(p for p in Path(root).iterdir() if (p / "cameras.json").is_file())
    if not dirs:
        raise InputError(f"{root}: no object folders (none has a cameras.json)")
    rgba, angles, val, uids = [], [], [], []
    for d in dirs:
        meta = read_meta(d)
        cams, files = dataset_format.read_cameras(d)
        views, cam_angles = [], []
        for cam, f in zip(cams, files):
            with Image.open(d / f["rgb"]) as im:
                a = np.asarray(im.convert("RGBA"), np.float32) / 255.0
            side = min(a.shape[:2])
            top, left = (a.shape[0] - side) // 2, (a.shape[1] - side) // 2
            a = a[top : top + side, left : left + side]
            premul = np.concatenate([a[..., :3] * a[..., 3:], a[..., 3:]], -1)
            views.append(np.round(resize_area(premul, size) * 255).astype(np.uint8))
            cam_angles.append(frames.orbit_angles_from_eye_world(np.asarray(cam.world_from_cam)[:3, 3]))
        rgba.append(np.stack(views))
        angles.append(np.asarray(cam_angles, np.float32))
        val.append(split_of(meta, DataConfig()) == "val")
        uids.append(str(meta.get("uid", d.name)))
    v = max(set(len(x) for x in rgba), key=[len(x) for x in rgba].count)
    keep = [i for i, x in enumerate(rgba) if len(x) == v]
    return {
        "rgba": np.stack([rgba[i] for i in keep]),
        "angles": np.stack([angles[i] for i in keep]),
        "val": np.asarray([val[i] for i in keep]),
        "uid": np.asarray([uids[i] for i in keep]),
    }


def pack_roots(roots: tuple[str, ...], size: int, cache_dir: Path) -> dict[str, np.ndarray]:
    """:func:`pack_root` of each root, cached as ``cache_dir/pack_<name>_<count>_<size>.npz`` (re-packed when the
    folder's object count changes), concatenated (roots must have the same number of views)."""
    parts = []
    for root in roots:
        n = sum(1 for p in Path(root).iterdir() if (p / "cameras.json").is_file())
        cache = cache_dir / f"pack_{Path(root).name}_{n}_{size}.npz"
        if cache.is_file():
            with np.load(cache) as z:
                parts.append({k: z[k] for k in z.files})
            continue
        t0 = time.perf_counter()
        part = pack_root(Path(root), size)
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, **part)
        print(f"packed {root}: {len(part['rgba'])} objects in {time.perf_counter() - t0:.0f} s -> {cache}")
        parts.append(part)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# --- one batch -----------------------------------------------------------------------------------------


def make_batch(
    rgba: np.ndarray, angles: np.ndarray, rng: np.random.Generator | None, views: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """rgb [B, V, 3, S, S] and targets [B, V, 3] (azimuth relative to view 0, elevation, radius).

    With ``rng``: a random view order and subset, random backgrounds and mirrors; without: stored order, grey."""
    b, v_all = rgba.shape[:2]
    if rng is None:
        order = np.tile(np.arange(views), (b, 1))
        bg = np.full((b, 1, 1, 1, 3), 0.5, np.float32)
        mirror = np.zeros(b, bool)
    else:
        order = np.stack([rng.permutation(v_all)[:views] for _ in range(b)])
        bg = rng.uniform(0, 1, (b, 1, 1, 1, 3)).astype(np.float32)
        mirror = rng.uniform(size=b) < 0.5
    x = np.take_along_axis(rgba, order[:, :, None, None, None], 1).astype(np.float32) / 255.0
    rgb = x[..., :3] + (1.0 - x[..., 3:]) * bg
    rgb[mirror] = rgb[mirror][..., ::-1, :]
    ang = np.take_along_axis(angles, order[:, :, None], 1).copy()
    az = np.remainder(ang[..., 0] - ang[:, :1, 0], 2 * np.pi)
    az[mirror] = np.remainder(-az[mirror], 2 * np.pi)
    ang[..., 0] = az
    return torch.from_numpy(np.ascontiguousarray(rgb.transpose(0, 1, 4, 2, 3))), torch.from_numpy(ang)


def loss_terms(out, target: torch.Tensor, cfg: OrbitPoseTrainConfig) -> dict[str, torch.Tensor]:
    """Soft-label cross-entropies (azimuth of views 1.., elevation of all) and the log-radius L1."""
    m = cfg.model
    az_t = circular_soft_labels(target[:, 1:, 0], m.azimuth_centres_rad, math.radians(cfg.azimuth_sigma_deg))
    el_t = linear_soft_labels(target[..., 1], m.elevation_centres_rad, math.radians(cfg.elevation_sigma_deg))
    az = -(az_t * F.log_softmax(out.azimuth_logits[:, 1:], -1)).sum(-1).mean()
    el = -(el_t * F.log_softmax(out.elevation_logits, -1)).sum(-1).mean()
    rad = (out.log_radius - torch.log(target[..., 2] / m.radius_prior)).abs().mean()
    terms = {"azimuth": az, "elevation": el, "radius": rad}
    if out.elevation_delta_logits is not None:
        de_t = linear_soft_labels(
            target[:, 1:, 1] - target[:, :1, 1],
            m.elevation_delta_centres_rad,
            math.radians(cfg.elevation_delta_sigma_deg),
        )
        terms["elevation_delta"] = -(de_t * F.log_softmax(out.elevation_delta_logits[:, 1:], -1)).sum(-1).mean()
    return terms


@torch.no_grad()
def validate(net: OrbitPoseNet, rgba: np.ndarray, angles: np.ndarray, views: int) -> dict[str, float]:
    """Held-out accuracy: azimuth within 15 deg (pairs with view 0), elevation error, and RRA@15 over all view
    pairs of the composed cameras (as ``metrics.camera_errors`` counts it)."""
    from polysense.model.orbit_pose import pair_rotation_errors_deg, world_from_cam_orbit

    net.eval()
    az_ok, el_err, rad_err, rra = [], [], [], []
    for s in range(0, len(rgba), 32):
        rgb, tgt = make_batch(rgba[s : s + 32], angles[s : s + 32], None, views)
        ang = decode(net(rgb), net.cfg)
        d = torch.remainder(ang.azimuth_rad[:, 1:] - tgt[:, 1:, 0] + math.pi, 2 * math.pi) - math.pi
        az_ok.append((d.abs() < math.radians(15)).float().flatten())
        el_err.append((ang.elevation_rad - tgt[..., 1]).abs().flatten())
        rad_err.append((ang.radius / tgt[..., 2] - 1).abs().flatten())
        pred = cam0_from_cam_from_orbit(ang).double()
        w = world_from_cam_orbit(tgt[..., 0], tgt[..., 1], tgt[..., 2]).double()
        gt = torch.linalg.inv(w[:, :1]) @ w
        rra += (pair_rotation_errors_deg(pred, gt) < 15).double().mean(1).tolist()
    net.train()
    return {
        "azimuth_within15": float(torch.cat(az_ok).mean()),
        "elevation_error_deg": math.degrees(float(torch.cat(el_err).mean())),
        "radius_rel_error": float(torch.cat(rad_err).mean()),
        "rra15": float(np.mean(rra)),
    }


# --- the run -------------------------------------------------------------------------------------------


def train(cfg: OrbitPoseTrainConfig) -> dict:
    from polysense.model.checkpoint import read_safetensors, save_orbit_pose

    torch.set_num_threads(cfg.threads)
    run = Path(cfg.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    pack = pack_roots(cfg.data_roots, cfg.model.image_size, run)
    train_idx, val_idx = np.flatnonzero(~pack["val"]), np.flatnonzero(pack["val"])[: cfg.val_objects]
    print(f"{len(train_idx)} train objects, {len(val_idx)} validation objects, {pack['rgba'].shape[1]} views each")
    views = min(cfg.views, pack["rgba"].shape[1])
    val_rgba, val_ang = pack["rgba"][val_idx], pack["angles"][val_idx]

    torch.manual_seed(cfg.seed)
    net = OrbitPoseNet(cfg.model)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    weights, state_path = run / "orbit_pose.safetensors", run / "state.safetensors"
    step, curve = 0, []
    if weights.is_file() and state_path.is_file():
        net.load_state_dict(read_safetensors(weights))
        from polysense.model.checkpoint import load_optimizer

        step = int(load_optimizer(state_path, opt).get("step", 0))
        curve = json.loads((run / "curve.json").read_text()) if (run / "curve.json").is_file() else []
        print(f"resumed at step {step}")
    elif cfg.init_from:
        try:
            missing, unexpected = net.load_state_dict(read_safetensors(Path(cfg.init_from)), strict=False)
        except RuntimeError as exc:  # a tensor of another shape
            raise InputError(f"{cfg.init_from}: weights do not fit this config ({exc})") from None
        new_heads = ("elevation_delta.",)  # heads this config adds to the weights it starts from
        if unexpected or any(not k.startswith(new_heads) for k in missing):
            raise InputError(
                f"{cfg.init_from}: weights do not fit this config (missing {missing}, unexpected {unexpected})"
            )
        print(f"started from {cfg.init_from}" + (f" (new: {', '.join(missing)})" if missing else ""))
    rng = np.random.default_rng([cfg.seed, step])
    t0, seen, acc = time.perf_counter(), 0, {}
    while step < cfg.steps:
        lr = cfg.lr * min(1.0, (step + 1) / cfg.warmup) * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        for g in opt.param_groups:
            g["lr"] = lr
        idx = rng.choice(train_idx, cfg.batch, replace=False)
        rgb, tgt = make_batch(pack["rgba"][idx], pack["angles"][idx], rng, views)
        terms = loss_terms(net(rgb), tgt, cfg)
        loss = terms["azimuth"] + terms["elevation"] + cfg.radius_weight * terms["radius"]
        loss = loss + terms.get("elevation_delta", 0.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        seen += 1
        for k, v in terms.items():
            acc[k] = acc.get(k, 0.0) + float(v.detach())
        last = step == cfg.steps
        if step % cfg.ckpt_every == 0 or last:
            row = {"step": step, "lr": lr, **{k: v / seen for k, v in acc.items()},
                   "steps_per_s": seen / (time.perf_counter() - t0)}  # fmt: skip
            if step % cfg.val_every == 0 or last:
                row.update({f"val_{k}": v for k, v in validate(net, val_rgba, val_ang, views).items()})
            curve.append(row)
            print(json.dumps(row), flush=True)
            from polysense.model.checkpoint import save_optimizer

            save_orbit_pose(
                weights, net, {"step": step, "data_roots": list(cfg.data_roots), "train_objects": len(train_idx)}
            )
            save_optimizer(state_path, opt, {"step": step})
            (run / "curve.json").write_text(json.dumps(curve, indent=1))
            t0, seen, acc = time.perf_counter(), 0, {}
    summary = curve[-1] if curve else {}
    if cfg.export:
        import shutil

        from polysense.model.checkpoint import config_path

        Path(cfg.export).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(weights, cfg.export)
        shutil.copyfile(config_path(weights), config_path(cfg.export))
    return summary


def cli_main(argv: list[str] | None = None) -> int:
    """``polysense train-pose [fields ...]`` (tyro CLI over OrbitPoseTrainConfig)."""
    import tyro

    cfg = tyro.cli(OrbitPoseTrainConfig, args=argv, description="Train the orbit-pose network (relative view pose).")
    print(json.dumps(train(cfg)))
    return 0


if __name__ == "__main__":
    raise SystemExit(cli_main())
