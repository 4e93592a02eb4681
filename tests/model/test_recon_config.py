"""ReconstructConfig: one spelling of every reconstruction setting (library, CLI, eval, report.json)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from fake_dataset import write_fake_dataset

from polysense.cli.reconstruct import cli_main
from polysense.model import checkpoint as ckpt
from polysense.model.evaluation.evaluate import EvalConfig
from polysense.model.network import ReconNet
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.hull_fusion import HullFusionConfig
from polysense.model.reconstruction.mesh_extract import MeshConfig
from polysense.model.reconstruction.reconstruct import Reconstructor, reconstruct_files
from polysense.model.training.train import preset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = write_fake_dataset(tmp_path_factory.mktemp("fake"), families=("box",), views=3, size=48)
    torch.manual_seed(0)
    path = ckpt.save_model(tmp_path_factory.mktemp("ck") / "tiny.safetensors", ReconNet(preset("tiny").model))
    return root, path


def test_dict_round_trip_keeps_nested_configs_and_paths():
    cfg = ReconstructConfig(
        checkpoint="w.safetensors",
        reference="first",
        outputs=("gaussians",),
        pose_scale="auto",
        hull_fusion=HullFusionConfig(mode="entry", mask_upsample=2),
        mesh=MeshConfig(watertight=True),
    )
    assert cfg.checkpoint == Path("w.safetensors")
    data = json.loads(json.dumps(cfg.to_dict()))
    assert data["hull_fusion"]["mode"] == "entry" and data["mesh"]["watertight"] is True
    assert ReconstructConfig.from_dict(data) == cfg
    assert ReconstructConfig.from_dict({}) == ReconstructConfig()


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"reference": "middle"}, "reference must be"),
        ({"outputs": ("gaussians", "points")}, "outputs must be"),
        ({"outputs": ()}, "outputs must be"),
        ({"pose_scale": -1.0}, "pose_scale must be"),
        ({"max_gaussians": 0}, "max_gaussians must be"),
    ],
)
def test_bad_fields_are_named(fields, message):
    with pytest.raises(ValueError, match=message):
        ReconstructConfig(**fields)


def test_unknown_keys_are_named():
    with pytest.raises(ValueError, match=r"unknown keys \['azimuth_checkpoint'\]"):
        ReconstructConfig.from_dict({"azimuth_checkpoint": "x"})
    with pytest.raises(ValueError, match=r"ReconstructConfig.hull_fusion: unknown keys \[.nope.\]"):
        ReconstructConfig.from_dict({"hull_fusion": {"nope": 1}})


def test_reconstructor_wants_a_config():
    with pytest.raises(TypeError, match="takes a ReconstructConfig"):
        Reconstructor("some/checkpoint.safetensors")


def test_eval_nests_the_same_config():
    fields = {f.name for f in dataclasses.fields(EvalConfig)}
    assert "reconstruct" in fields and not fields & {"checkpoint", "reference", "device", "mesh_resolution"}
    assert EvalConfig(dataset=Path(".")).reconstruct == ReconstructConfig()


def test_report_records_the_config_and_config_file_reproduces_it(setup, tmp_path):
    root, path = setup
    imgs = [root / "fake-box-000" / "rgb" / f"{i:04d}.png" for i in range(2)]
    cfg = ReconstructConfig(checkpoint=path, outputs=("gaussians",), max_gaussians=50, reference="first")
    written = reconstruct_files(imgs, tmp_path / "a", cfg)
    report = json.loads(Path(written["report"]).read_text())
    assert ReconstructConfig.from_dict(report["config"]) == cfg
    # the CLI started from that report (--config) with one flag on top
    rc = cli_main([*map(str, imgs), "-o", str(tmp_path / "b"), "--config", written["report"], "--max-gaussians", "40"])
    assert rc == 0
    again = json.loads((tmp_path / "b" / "report.json").read_text())["config"]
    assert ReconstructConfig.from_dict(again) == dataclasses.replace(cfg, max_gaussians=40)


def test_add_views_keeps_views_in_input_order(setup):
    """The consensus reference reorders the network's rows only: ``views`` and every per-view field of the
    result stay in input order, and a second Reconstructor on the same network gives the same result."""
    root, path = setup
    imgs = [root / "fake-box-000" / "rgb" / f"{i:04d}.png" for i in (2, 0, 1)]
    rec = Reconstructor(ReconstructConfig(checkpoint=path))
    res = rec.reconstruct(imgs)
    assert [v.source for v in rec.views] == [str(p) for p in imgs]
    assert sorted(r["view"] for r in rec.alignment_info) == [0, 1, 2]
    same = rec.with_config(rec.config)
    assert same.model is rec.model and same.views == []
    again = same.reconstruct(imgs)
    assert res.reference_view == again.reference_view
    torch.testing.assert_close(res.gaussians.means, again.gaussians.means)
