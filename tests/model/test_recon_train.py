"""Training: overfitting one scene, resume, DDP with 2 gloo processes, the CLI."""

from __future__ import annotations

import dataclasses
import json
import socket
from pathlib import Path

import pytest
import torch
from fake_dataset import write_fake_dataset

from polysense.model import checkpoint as ckpt
from polysense.model.network import ReconNet
from polysense.model.training.data import ObjectDataset, collate
from polysense.model.training.losses import compute_losses
from polysense.model.training.train import StepBatchSampler, cli_main, lr_at, preset, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def fake_root(tmp_path_factory):
    return write_fake_dataset(
        tmp_path_factory.mktemp("fake"),
        families=("box", "sphere", "cylinder", "box"),
        views=4,
        size=32,
        splits=("train", "train", "train", "val"),
    )


def _geometric(terms) -> float:
    """Non-negative geometry terms (the confidence term of ``total`` can go negative)."""
    return float((terms["point_err"] + terms["chamfer"] + terms["normal"] + terms["fg"]).detach())


@pytest.mark.slow
def test_overfitting_one_scene_drops_loss_10x(fake_root):
    cfg = preset("tiny")
    ds = ObjectDataset(fake_root, cfg.data, "train")
    batch = collate([ds[(0, 0, 2)]])
    torch.manual_seed(0)
    model = ReconNet(cfg.model)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = last = None
    for _ in range(450):
        terms = compute_losses(model(batch["images"]), batch, cfg.loss, torch.Generator().manual_seed(0))
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        first = first if first is not None else _geometric(terms)
        last = _geometric(terms)
    assert last < first / 10.0, (first, last)


def test_shared_points_learn_the_relative_pose_of_one_scene(fake_root):
    """The shared-frame point term alone moves the pose: view 1's Procrustes pose (no gradient of its own)
    goes from the camera head's start to the true relative pose when one scene is fitted."""
    cfg = preset("tiny")
    ds = ObjectDataset(fake_root, cfg.data, "train")
    batch = collate([ds[(1, 0, 2)]])
    torch.manual_seed(0)
    model = ReconNet(dataclasses.replace(cfg.model, shared_points=True))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    rot = []
    for _ in range(300):
        terms = compute_losses(model(batch["images"]), batch, cfg.loss, torch.Generator().manual_seed(0))
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        rot.append(float(terms["rot_deg"]))
    assert rot[0] > 20.0 and rot[-1] < rot[0] / 4.0, (rot[0], rot[-1])
    assert float(terms["shared_err"]) < 0.1


def test_sampler_is_deterministic_and_shares_views_across_ranks():
    cfg = dataclasses.replace(preset("tiny"), batch_size=3)
    s0, s1 = StepBatchSampler(10, cfg, 0, 2, 0), StepBatchSampler(10, cfg, 1, 2, 0)
    for step in range(5):
        k0, k1 = s0.keys_for_step(step), s1.keys_for_step(step)
        assert {k[2] for k in k0} == {k[2] for k in k1} and len({k[2] for k in k0}) == 1
        assert not {k[1] for k in k0} & {k[1] for k in k1}
    assert list(StepBatchSampler(10, cfg, 0, 1, 3))[0] == StepBatchSampler(10, cfg, 0, 1, 0).keys_for_step(3)
    assert lr_at(0, cfg) < lr_at(cfg.warmup_steps, cfg)


@pytest.mark.slow
def test_train_writes_checkpoints_and_resumes(fake_root, tmp_path):
    cfg = dataclasses.replace(
        preset("tiny"),
        data_roots=(str(fake_root),),
        run_dir=str(tmp_path / "run"),
        steps=4,
        ckpt_every=2,
        val_every=2,
        threads=1,
    )
    s1 = train(cfg)
    assert s1["start_step"] == 0 and s1["final_step"] == 4
    run = tmp_path / "run"
    for name in (
        "model.safetensors",
        "model.json",
        "curve.csv",
        "curve.json",
        "curve.png",
        "last/optimizer.safetensors",
    ):
        assert (run / name).is_file(), name
    curve = json.loads((run / "curve.json").read_text())
    assert any("val_total" in r for r in curve)
    s2 = train(dataclasses.replace(cfg, steps=6))
    assert s2["start_step"] == 4 and s2["final_step"] == 6
    assert json.loads(ckpt.config_path(run / "last" / "model.safetensors").read_text())["meta"]["step"] == 6
    model, mcfg = ckpt.load_model(run / "model.safetensors")
    assert mcfg == cfg.model


def test_cli_tiny_preset(fake_root, tmp_path, capsys):
    export = tmp_path / "ship" / "small.safetensors"
    rc = cli_main(
        [
            "--preset",
            "tiny",
            "--data-roots",
            str(fake_root),
            "--run-dir",
            str(tmp_path / "r"),
            "--steps",
            "2",
            "--val-every",
            "0",
            "--threads",
            "1",
            "--export",
            str(export),
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["final_step"] == 2 and 0.0 <= summary["data_wait_fraction"] <= 1.0
    assert export.is_file() and ckpt.config_path(export).is_file()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, cfg_json: str, out_dir: str) -> None:
    import os

    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank)
    )
    torch.set_num_threads(1)
    from polysense.model.network import ModelConfig
    from polysense.model.training.data import DataConfig
    from polysense.model.training.losses import LossConfig
    from polysense.model.training.train import TrainConfig

    d = json.loads(cfg_json)
    cfg = TrainConfig(
        **{
            **d,
            "data_roots": tuple(d["data_roots"]),
            "model": ModelConfig(**d["model"]),
            "data": DataConfig(
                **{
                    **d["data"],
                    "sensors": tuple(d["data"]["sensors"]),
                    "val_families": tuple(d["data"]["val_families"]),
                }
            ),
            "loss": LossConfig(**d["loss"]),
        }
    )
    summary = train(cfg)
    with open(f"{out_dir}/rank{rank}.json", "w") as f:
        json.dump(summary, f)
    torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_ddp_two_gloo_processes_end_identical(fake_root, tmp_path):
    import torch.multiprocessing as mp

    cfg = dataclasses.replace(
        preset("tiny"),
        data_roots=(str(fake_root),),
        run_dir=str(tmp_path / "ddp"),
        steps=2,
        val_every=0,
        ckpt_every=2,
        threads=1,
        device="cpu",
    )
    mp.spawn(
        _ddp_worker, args=(2, _free_port(), json.dumps(dataclasses.asdict(cfg)), str(tmp_path)), nprocs=2, join=True
    )
    r0 = json.loads((tmp_path / "rank0.json").read_text())
    r1 = json.loads((tmp_path / "rank1.json").read_text())
    assert r0["world_size"] == r1["world_size"] == 2 and r0["final_step"] == r1["final_step"] == 2
    assert r0["digest"] == r1["digest"]
    torch.manual_seed(cfg.seed)
    assert r0["digest"] != __import__("polysense.model.training.train", fromlist=["weights_digest"]).weights_digest(
        ReconNet(cfg.model)
    )


@pytest.mark.slow
def test_torchrun_command_line_two_processes(fake_root, tmp_path):
    """The documented multi-process entry: torchrun with the gloo backend on the CPU."""
    import shutil
    import subprocess
    import sys

    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent))
    assert torchrun, "torchrun not found beside the Python interpreter"
    run_dir = tmp_path / "tr"
    cmd = [
        torchrun,
        "--standalone",
        "--nproc-per-node",
        "2",
        "-m",
        "polysense.model.training.train",
        "--preset",
        "tiny",
        "--data-roots",
        str(fake_root),
        "--run-dir",
        str(run_dir),
        "--steps",
        "2",
        "--val-every",
        "0",
        "--ckpt-every",
        "2",
        "--threads",
        "1",
        "--device",
        "cpu",
        "--no-progress",
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    summary = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("{")][-1])
    assert summary["world_size"] == 2 and summary["final_step"] == 2
    assert (run_dir / "model.safetensors").is_file()


def test_init_from_an_rgb_network_grows_the_sensor_channels_with_zero_weights():
    """--init-from RGB weights into a polarization network (3 extra channels between RGB and the background
    cue): every tensor loads, and the grown network ignores the new channels until it is trained."""
    from polysense.model.training.train import grow_input_channels

    torch.manual_seed(0)
    rgb_cfg = preset("tiny").model
    rgb = ReconNet(rgb_cfg).eval()
    with torch.no_grad():  # non-zero heads, so the comparison below sees the whole network
        for p in rgb.parameters():
            p.add_(0.05 * torch.randn_like(p))
    pol = ReconNet(dataclasses.replace(rgb_cfg, in_channels=6)).eval()
    missing, unexpected = pol.load_state_dict(grow_input_channels(rgb.state_dict(), pol), strict=False)
    assert not missing and not unexpected
    x = torch.rand(1, 2, 6, rgb_cfg.image_size, rgb_cfg.image_size)
    with torch.no_grad():
        a, b = rgb(x[:, :, :3]), pol(x)
    torch.testing.assert_close(a.points_own, b.points_own)
    torch.testing.assert_close(a.fg_logit, b.fg_logit)
    torch.testing.assert_close(a.query_means, b.query_means)
    with torch.no_grad():  # and the new channels are read once they have weights
        pol.patch_embed.weight[:, 3:6] += 1.0
        assert not torch.allclose(pol(x).points_own, b.points_own)
