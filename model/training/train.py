"""``polysense train``: train the reconstruction network on generator datasets.

    polysense train --preset cpu --data-roots data/train_set --run-dir runs/cpu
    torchrun --nproc-per-node 2 -m polysense.model.training.train --preset tiny --data-roots D --run-dir R   # DDP

Presets (``--preset``; any field can still be overridden on the command line):
* ``tiny``: a few-thousand-parameter model on 32^2 images, for tests;
* ``cpu``: release 0.2's checkpoint recipe: default ModelConfig (64^2, ~4.4 M parameters), batch 4, 1-6 views;
* ``cpu_shared``: the shared-frame point map (``ModelConfig.shared_points``) fine-tuned from ``cpu`` weights
  (``--init-from``), 2-6 views per item (a pose needs two), the shared-point term at weight 2;
* ``gpu``: the same network, larger batch and more steps (CUDA, nccl under torchrun).

Every step draws one number of views n in [min_views, max_views] (shared by all ranks) and, per item, a
random view order: the item's first view is the reference frame. Randomness derives from (seed, step), so a
resumed run draws the same batches it would have drawn. Only rank 0 writes logs and checkpoints:
``<run>/last/{model,optimizer}.{safetensors,json}``, ``<run>/model.{safetensors,json}`` (final),
``<run>/curve.{csv,json,png}``, ``<run>/train_config.json``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from polysense.model import checkpoint as ckpt
from polysense.model.network import ModelConfig, ReconNet
from polysense.model.training.data import DataConfig, ObjectDataset, collate, extra_channels
from polysense.model.training.losses import LossConfig, compute_losses


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run."""

    data_roots: tuple[str, ...] = ()
    """Dataset folders (each with manifest.jsonl)."""
    run_dir: str = "runs/polysense"
    """Where logs, curves and checkpoints go."""
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    loss: LossConfig = LossConfig()
    steps: int = 2500
    """Optimizer steps in total (a resumed run continues up to this)."""
    batch_size: int = 4
    """Items per step per process."""
    lr: float = 5e-4
    weight_decay: float = 0.05
    warmup_steps: int = 100
    grad_clip: float = 1.0
    val_every: int = 250
    """Validate on the held-out split every N steps (and at the end); 0 disables."""
    val_objects: int = 16
    """Held-out objects used per validation (the first N, fixed views and background)."""
    val_views: int = 4
    """Views per validation item."""
    ckpt_every: int = 250
    """Write a resumable checkpoint every N steps (and at the end)."""
    seed: int = 0
    num_workers: int = 0
    """DataLoader workers (0: load in the training process; best on 2 cores)."""
    threads: int = 0
    """torch intra-op threads (0: torch's default)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    resume: bool = True
    """Continue from <run_dir>/last when it exists."""
    init_from: str = ""
    """Start a new run (not a resume) from these weights (.safetensors with the same architecture), with a
    fresh optimizer and schedule: fine-tuning."""
    export: str = ""
    """Also copy the final weights (+ .json) to this .safetensors path (e.g. the shipped checkpoint)."""
    progress: bool = True
    """Show a tqdm progress bar (rank 0)."""


#: Modules that ``--init-from`` may find missing in an older checkpoint (added later, zero-initialized outputs).
_GROWABLE = ("detail.", "shared_unpatch.")


def preset(name: str) -> TrainConfig:
    """The named preset (see module docstring)."""
    if name == "tiny":
        return TrainConfig(
            model=ModelConfig(
                image_size=32,
                patch=8,
                dim=32,
                heads=2,
                depth=1,
                head_hidden=8,
                num_queries=16,
                gaussians_per_query=2,
                query_layers=1,
                detail_channels=(8, 16),
            ),
            data=DataConfig(image_size=32, max_views=4, surface_points=512, colour_points=256),
            loss=LossConfig(chamfer_pixel_points=256),
            steps=20,
            batch_size=2,
            warmup_steps=2,
            val_every=10,
            val_objects=2,
            val_views=2,
            ckpt_every=10,
            progress=False,
        )
    if name == "cpu":
        return TrainConfig(steps=9000, lr=1e-3, data=DataConfig(max_views=6), loss=LossConfig(camera=0.1, fg=1.0))
    if name == "cpu_shared":  # the shared-frame point map, fine-tuned from the ``cpu`` weights (--init-from)
        return TrainConfig(
            steps=3000,
            lr=5e-4,
            model=ModelConfig(shared_points=True),
            data=DataConfig(max_views=6, min_views=2),
            loss=LossConfig(camera=0.1, fg=1.0, shared_point=2.0),
            val_every=1000,
        )
    if name == "gpu":
        return TrainConfig(
            batch_size=32,
            steps=20000,
            lr=8e-4,
            warmup_steps=500,
            val_every=1000,
            ckpt_every=1000,
            num_workers=6,
            val_objects=64,
        )
    raise ValueError(f"model/training/train.py: unknown preset {name!r}; expected tiny, cpu, cpu_shared or gpu")


# --- helpers ---------------------------------------------------------------------------------------


#: Convolutions that read the normalized input image (its channels: RGB, extra sensors, background cue).
_INPUT_CONVS = ("patch_embed.weight", "detail.enc.0.0.weight", "refine1.weight")


def grow_input_channels(state: dict[str, torch.Tensor], model: ReconNet) -> dict[str, torch.Tensor]:
    """``state`` (weights of a network with fewer input channels, e.g. RGB only) fitted to ``model``'s extra
    sensor channels: in every convolution that reads the input image, the new channels get zero weights, so the
    fine-tuned network starts as the given one and learns what the extra sensors add. The extra channels sit
    between RGB and the background cue (model/network.py builds the input that way)."""
    out = dict(state)
    target = model.state_dict()
    cue = int(model.cfg.background_cue)
    for name in _INPUT_CONVS:
        if name not in state or name not in target or state[name].shape == target[name].shape:
            continue
        w_old, w_new = state[name], torch.zeros_like(target[name])
        extra = w_new.shape[1] - w_old.shape[1]
        if extra <= 0 or w_old.shape[0] != w_new.shape[0] or w_old.shape[2:] != w_new.shape[2:]:
            continue  # not a channel growth: load_state_dict reports the mismatch
        keep = w_old.shape[1] - cue  # channels before the cue (head features + RGB, or RGB)
        w_new[:, :keep] = w_old[:, :keep]
        if cue:
            w_new[:, -1] = w_old[:, -1]
        out[name] = w_new
    return out


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up then cosine decay to 10 % of ``cfg.lr``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, t))))


class StepBatchSampler(torch.utils.data.Sampler):
    """Yields, for steps ``start..steps-1``, this rank's list of ``(object_index, item_seed, n_views)`` keys.

    Objects are visited in per-epoch permutations of ``seed``; ``n_views`` is drawn from ``(seed, step)``
    so every rank uses the same number of views at each step.
    """

    def __init__(self, n_objects: int, cfg: TrainConfig, rank: int, world: int, start_step: int) -> None:
        if n_objects < 1:
            raise ValueError("model/training/train.py: the training split has no objects")
        self.n, self.cfg, self.rank, self.world, self.start = n_objects, cfg, rank, world, start_step

    def __len__(self) -> int:
        return max(0, self.cfg.steps - self.start)

    def keys_for_step(self, step: int) -> list[tuple[int, int, int]]:
        cfg = self.cfg
        per_step = cfg.batch_size * self.world
        step_rng = np.random.default_rng([cfg.seed, step, 7])
        n_views = int(step_rng.integers(cfg.data.min_views, cfg.data.max_views + 1))
        keys = []
        for slot in range(self.rank * cfg.batch_size, (self.rank + 1) * cfg.batch_size):
            flat = step * per_step + slot
            epoch, pos = divmod(flat, self.n)
            perm = np.random.default_rng([cfg.seed, epoch, 11]).permutation(self.n)
            keys.append((int(perm[pos]), int(cfg.seed * 1_000_003 + flat), n_views))
        return keys

    def __iter__(self):
        for step in range(self.start, self.cfg.steps):
            yield self.keys_for_step(step)


def weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 over all parameters (to compare replicas)."""
    h = hashlib.sha256()
    for name, p in sorted(ckpt.unwrap(model).state_dict().items()):
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _batch_to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


@torch.no_grad()
def validate(model: torch.nn.Module, ds: ObjectDataset, cfg: TrainConfig, device: torch.device) -> dict[str, float]:
    """Mean loss terms on the first ``val_objects`` held-out objects (fixed views and background)."""
    net = ckpt.unwrap(model)
    was_training = net.training
    net.eval()
    n = min(len(ds), cfg.val_objects)
    sums: dict[str, float] = {}
    count = 0
    for start in range(0, n, cfg.batch_size):
        items = [ds[(i, 12345, cfg.val_views)] for i in range(start, min(n, start + cfg.batch_size))]
        batch = _batch_to(collate(items), device)
        out = net(batch["images"])
        terms = compute_losses(out, batch, cfg.loss, generator=torch.Generator(device=device).manual_seed(0))
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(items)
        count += len(items)
    net.train(was_training)
    return {f"val_{k}": v / max(1, count) for k, v in sums.items()}


def write_curve(run_dir: Path, curve: list[dict]) -> None:
    """curve.json, curve.csv and curve.png (train loss and validation loss against step)."""
    (run_dir / "curve.json").write_text(json.dumps(curve, indent=1))
    keys = sorted({k for r in curve for k in r})
    lines = [",".join(keys)] + [",".join(str(r.get(k, "")) for k in keys) for r in curve]
    (run_dir / "curve.csv").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    tr = [r for r in curve if "loss" in r]
    va = [r for r in curve if "val_total" in r]
    ax[0].plot([r["step"] for r in tr], [r["loss"] for r in tr], label="train total")
    if va:
        ax[0].plot([r["step"] for r in va], [r["val_total"] for r in va], "o-", label="val total")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].legend()
    if va:
        ax[1].plot([r["step"] for r in va], [r["val_chamfer"] for r in va], "o-", label="val Chamfer / s")
        ax[1].plot([r["step"] for r in va], [r["val_point_err"] for r in va], "s-", label="val point err / s")
        ax[1].set_xlabel("step")
        ax[1].legend()
    fig.tight_layout()
    fig.savefig(run_dir / "curve.png", dpi=100)
    plt.close(fig)


# --- the loop --------------------------------------------------------------------------------------


def train(cfg: TrainConfig) -> dict:
    """Run (or resume) training; returns a summary dict (steps, final losses, digest, paths)."""
    if not cfg.data_roots:
        raise ValueError("model/training/train.py: no --data-roots given")
    expected_in = 3 + extra_channels(cfg.data.sensors)
    if cfg.model.in_channels != expected_in:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, in_channels=expected_in))
    if cfg.model.image_size != cfg.data.image_size:
        raise ValueError(
            f"model/training/train.py: model.image_size {cfg.model.image_size} != data.image_size {cfg.data.image_size}"
        )
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    use_cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    if use_cuda:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    else:
        device = torch.device("cpu")
    distributed = world > 1
    if distributed and not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if use_cuda else "gloo")
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    is_main = rank == 0
    run_dir = Path(cfg.run_dir)
    if is_main:
        (run_dir / "last").mkdir(parents=True, exist_ok=True)
        (run_dir / "train_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=1))

    torch.manual_seed(cfg.seed)
    model = ReconNet(cfg.model).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start_step, curve = 0, []
    last = run_dir / "last" / "model.safetensors"
    if cfg.init_from and not (cfg.resume and last.is_file()):
        init = grow_input_channels(ckpt.read_safetensors(Path(cfg.init_from)), model)
        missing, unexpected = model.load_state_dict(init, strict=False)
        new_modules = [k for k in missing if not k.startswith(_GROWABLE)]
        if new_modules or unexpected:
            raise ValueError(
                f"{cfg.init_from}: weights do not fit --model (missing {new_modules[:5]}, unexpected {unexpected[:5]})"
            )
        if missing and is_main:
            print(
                f"init_from {cfg.init_from}: {len(missing)} tensors of added modules start fresh "
                f"({sorted({k.split('.')[0] for k in missing})})"
            )
    if cfg.resume and last.is_file():
        state = ckpt.read_safetensors(last)
        model.load_state_dict(state)
        extra = ckpt.load_optimizer(run_dir / "last" / "optimizer.safetensors", optimizer)
        start_step = int(extra["step"])
        if (run_dir / "curve.json").is_file():
            curve = [r for r in json.loads((run_dir / "curve.json").read_text()) if r["step"] <= start_step]
    if distributed:
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if use_cuda else None)

    train_ds = ObjectDataset(cfg.data_roots, cfg.data, "train", progress=cfg.progress and is_main)
    val_ds = (
        ObjectDataset(
            cfg.data_roots,
            dataclasses.replace(cfg.data, background="fixed", max_objects=cfg.val_objects),
            "val",
            progress=cfg.progress and is_main,
        )
        if cfg.val_every > 0
        else None
    )
    sampler = StepBatchSampler(len(train_ds), cfg, rank, world, start_step)
    loader = torch.utils.data.DataLoader(
        train_ds,
        batch_sampler=sampler,
        collate_fn=collate,
        num_workers=cfg.num_workers,
        pin_memory=use_cuda,
        persistent_workers=cfg.num_workers > 0,
    )
    bar = None
    if is_main and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start_step, desc="train", dynamic_ncols=True)

    def save(step: int) -> None:
        if not is_main:
            return
        ckpt.save_model(last, model, meta={"step": step})
        ckpt.save_optimizer(run_dir / "last" / "optimizer.safetensors", optimizer, extra={"step": step})
        write_curve(run_dir, curve)

    model.train()
    step, last_terms = start_step, {}
    wait_s = compute_s = 0.0
    samples = 0
    t_prev = time.perf_counter()
    for batch in loader:
        t_data = time.perf_counter()
        wait_s += t_data - t_prev
        batch = _batch_to(batch, device)
        for g in optimizer.param_groups:
            g["lr"] = lr_at(step, cfg)
        out = model(batch["images"])
        terms = compute_losses(
            out, batch, cfg.loss, generator=torch.Generator(device=device).manual_seed(cfg.seed + step)
        )
        optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        step += 1
        samples += batch["images"].shape[0] * world
        t_prev = time.perf_counter()
        compute_s += t_prev - t_data
        last_terms = {k: float(v.detach()) for k, v in terms.items()}
        if is_main:
            rec = {
                "step": step,
                "loss": last_terms["total"],
                "lr": lr_at(step - 1, cfg),
                "grad_norm": float(grad_norm),
                "views": int(batch["images"].shape[1]),
                **{f"train_{k}": v for k, v in last_terms.items() if k != "total"},
            }
            if step % max(1, cfg.steps // 200) == 0 or step == cfg.steps:
                curve.append(rec)
            if bar is not None:
                elapsed = wait_s + compute_s
                bar.update(1)
                bar.set_postfix(
                    loss=f"{last_terms['total']:.3f}",
                    sps=f"{samples / max(elapsed, 1e-9):.1f}",
                    wait=f"{100 * wait_s / max(elapsed, 1e-9):.1f}%",
                    v=rec["views"],
                )
        if val_ds is not None and len(val_ds) and (step % cfg.val_every == 0 or step == cfg.steps):
            if is_main:
                vrec = {"step": step, **validate(model, val_ds, cfg, device)}
                curve.append(vrec)
                if bar is not None:
                    bar.write(
                        f"step {step}: val total {vrec['val_total']:.4f} chamfer {vrec['val_chamfer']:.4f} "
                        f"point_err {vrec['val_point_err']:.4f}"
                    )
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save(step)
    if bar is not None:
        bar.close()
    elapsed = wait_s + compute_s
    summary = {
        "start_step": start_step,
        "final_step": step,
        "final_terms": last_terms,
        "run_dir": str(run_dir),
        "samples_per_s": samples / max(elapsed, 1e-9),
        "data_wait_fraction": wait_s / max(elapsed, 1e-9),
        "digest": weights_digest(model),
        "rank": rank,
        "world_size": world,
    }
    if is_main:
        final = ckpt.save_model(
            run_dir / "model.safetensors",
            model,
            meta={"step": step, "train_config": cfg.run_dir, "sensors": list(cfg.data.sensors)},
        )
        write_curve(run_dir, curve)
        if cfg.export:
            export = Path(cfg.export)
            export.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(final, export)
            shutil.copyfile(ckpt.config_path(final), ckpt.config_path(export))
            summary["export"] = str(export)
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    if distributed:
        torch.distributed.barrier()
    return summary


def cli_main(argv: list[str] | None = None) -> int:
    """``polysense train [--preset tiny|cpu|cpu_shared|gpu] [fields ...]`` (tyro CLI over TrainConfig)."""
    import sys

    import tyro

    args = list(sys.argv[1:] if argv is None else argv)
    name = "cpu"
    for i, a in enumerate(args):
        if a == "--preset" and i + 1 < len(args):
            name = args[i + 1]
            del args[i : i + 2]
            break
        if a.startswith("--preset="):
            name = a.split("=", 1)[1]
            del args[i]
            break
    cfg = tyro.cli(
        TrainConfig,
        default=preset(name),
        args=args,
        description=f"Train the polysense reconstruction model (preset {name!r}; --preset tiny|cpu|cpu_shared|gpu).",
    )
    summary = train(cfg)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({k: v for k, v in summary.items() if k != "final_terms"}))
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(cli_main())
