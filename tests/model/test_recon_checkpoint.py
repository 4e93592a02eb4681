"""Checkpoints: safetensors only, bit-identical reload, optimizer state round trip."""

from __future__ import annotations

import pickle

import pytest
import torch

from polysense.model import checkpoint as ckpt
from polysense.model.network import ReconNet
from polysense.model.training.train import preset


def _model() -> ReconNet:
    torch.manual_seed(3)
    m = ReconNet(preset("tiny").model)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return m.eval()


def test_save_load_bit_identical(tmp_path):
    torch.set_num_threads(1)
    m = _model()
    path = ckpt.save_model(tmp_path / "m.safetensors", m, meta={"step": 7})
    assert ckpt.config_path(path).is_file()
    m2, cfg = ckpt.load_model(path)
    assert cfg == m.cfg and not m2.training
    x = torch.rand(1, 3, 3, 32, 32)
    with torch.no_grad():
        a, b = m(x), m2(x)
    for k, t in vars(a).items():
        assert (t is None and getattr(b, k) is None) or torch.equal(t, getattr(b, k)), k


def test_pickle_checkpoint_is_rejected(tmp_path):
    m = _model()
    path = ckpt.save_model(tmp_path / "m.safetensors", m)
    with open(path, "wb") as f:
        pickle.dump(m.state_dict(), f)
    with pytest.raises(ValueError, match="safetensors"):
        ckpt.load_model(path)
    torch.save(m.state_dict(), path)  # torch's zip+pickle format is rejected as well
    with pytest.raises(ValueError, match="m.safetensors"):
        ckpt.load_model(path)


def test_missing_checkpoint_and_bad_suffix(tmp_path):
    with pytest.raises(FileNotFoundError):
        ckpt.load_model(tmp_path / "none.safetensors")
    with pytest.raises(ValueError, match="safetensors"):
        ckpt.save_model(tmp_path / "m.pt", _model())


def test_mismatched_config_is_rejected(tmp_path):
    path = ckpt.save_model(tmp_path / "m.safetensors", _model())
    cfgp = ckpt.config_path(path)
    cfgp.write_text(cfgp.read_text().replace('"dim": 32', '"dim": 64'))
    with pytest.raises((ValueError, RuntimeError)):
        ckpt.load_model(path)


def test_optimizer_round_trip(tmp_path):
    m = _model().train()
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    for _ in range(2):
        loss = m(torch.rand(1, 2, 3, 32, 32)).points_cam0.square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    ckpt.save_optimizer(tmp_path / "opt.safetensors", opt, extra={"step": 2})
    opt2 = torch.optim.AdamW(m.parameters(), lr=5.0)
    extra = ckpt.load_optimizer(tmp_path / "opt.safetensors", opt2)
    assert extra == {"step": 2}
    s1, s2 = opt.state_dict(), opt2.state_dict()
    assert s2["param_groups"][0]["lr"] == pytest.approx(1e-3)
    for idx, st in s1["state"].items():
        for k, v in st.items():
            assert torch.equal(torch.as_tensor(v), torch.as_tensor(s2["state"][idx][k])), (idx, k)


def test_config_without_later_fields_loads_as_the_older_architecture(tmp_path):
    """A checkpoint written before surfels keeps loading as what it was (learned Gaussian rotations)."""
    import json

    path = ckpt.save_model(tmp_path / "m.safetensors", _model())
    cfgp = ckpt.config_path(path)
    data = json.loads(cfgp.read_text())
    data["model_config"].pop("surfel_thickness")
    cfgp.write_text(json.dumps(data))
    cfg, _ = ckpt.load_model_config(path)
    assert cfg.surfel_thickness == 0.0
