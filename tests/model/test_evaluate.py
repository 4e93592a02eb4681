"""``polysense eval`` end to end on a tiny ray-cast dataset with an untrained tiny model (plumbing, not accuracy)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from conftest import require
from fake_dataset import write_fake_dataset

from polysense.model import checkpoint as ckpt
from polysense.model.evaluation.evaluate import EvalConfig, cli_main, held_out_objects, run_eval, view_order
from polysense.model.network import ReconNet
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.mesh_extract import MeshConfig
from polysense.model.reconstruction.reconstruct import Reconstructor
from polysense.model.training.train import preset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    require("skimage")
    return write_fake_dataset(
        tmp_path_factory.mktemp("evalds"), families=("box", "sphere"), views=4, size=32, splits=("val", "train")
    )


def test_view_order_is_deterministic_and_nested():
    a = view_order("obj-1", 8, 0)
    assert (a == view_order("obj-1", 8, 0)).all() and sorted(a) == list(range(8))
    assert not (a == view_order("obj-2", 8, 0)).all() or not (a == view_order("obj-1", 8, 1)).all()


def test_run_eval_writes_reports(dataset, tmp_path):
    torch.manual_seed(0)
    rec = Reconstructor(model=ReconNet(preset("tiny").model))
    assert [d.name for d in held_out_objects(dataset, "val")] == ["fake-box-000"]
    cfg = EvalConfig(
        dataset=dataset,
        out=tmp_path / "ev",
        view_counts=(1, 2, 4, 8),
        points=2048,
        reconstruct=ReconstructConfig(mesh=MeshConfig(resolution=32)),
    )
    summary = run_eval(cfg, reconstructor=rec)
    assert set(summary["by_views"]) == {"1", "2", "4"}  # the object has 4 views: 8 is skipped
    recs = summary["records"]
    assert [r["views"] for r in recs] == [1, 2, 4]
    for r in recs:
        for name in ("merged", "pixel"):
            s = r[name]
            assert np.isfinite(s["chamfer"]) and 0 <= s["fscore@0.05"] <= 1
        assert r["count_pixel"] >= r["count_merged"] > 0
        assert np.isfinite(r["depth"]["abs_rel"]) and r["camera"]["views"] == r["views"]
    assert recs[2]["count_pixel"] > recs[0]["count_pixel"]
    data = json.loads((tmp_path / "ev" / "eval.json").read_text())
    assert "by_category" in data and "textureless" in data["by_category"] and "box" in data["by_family"]
    md = (tmp_path / "ev" / "eval.md").read_text()
    assert "| 4 |" in md and "merged_fscore@0.05" in md
    for png in ("fscore_vs_views.png", "count_vs_views.png", "accuracy_vs_runtime.png"):
        assert (tmp_path / "ev" / png).stat().st_size > 1000


def test_cli_with_checkpoint(dataset, tmp_path):
    torch.manual_seed(0)
    path = ckpt.save_model(tmp_path / "m.safetensors", ReconNet(preset("tiny").model))
    rc = cli_main(
        [
            "--dataset",
            str(dataset),
            "--checkpoint",
            str(path),
            "--out",
            str(tmp_path / "o"),
            "--view-counts",
            "1",
            "--points",
            "1024",
            "--mesh.resolution",
            "24",
        ]
    )
    assert rc == 0 and (tmp_path / "o" / "eval.md").is_file()


def test_no_objects_error(tmp_path):
    (tmp_path / "manifest.jsonl").write_text("")
    with pytest.raises(ValueError, match="evaluate.py"):
        run_eval(EvalConfig(dataset=tmp_path), reconstructor=object())


def test_oracle_poses_give_zero_pose_errors(dataset, tmp_path):
    """--oracle-poses hands the ground-truth relative poses to the reconstructor: the rotation error vanishes
    (the registration error also mixes in the untrained model's arbitrary scale, so only its presence is checked)."""
    torch.manual_seed(0)
    rec = Reconstructor(model=ReconNet(preset("tiny").model))
    cfg = EvalConfig(
        dataset=dataset,
        out=tmp_path / "ev",
        view_counts=(2, 4),
        points=2048,
        reconstruct=ReconstructConfig(mesh=MeshConfig(resolution=32)),
        oracle_poses=True,
    )
    recs = run_eval(cfg, reconstructor=rec)["records"]
    for r in recs:
        assert r["camera"]["rotation_error_deg_mean"] < 0.01  # float32 round trip through the network output
        assert np.isfinite(r["camera"]["registration_error"])
        assert r["strict_alignment"] == "view 0's given camera"  # the poses fix the frame: nothing is fitted


def test_an_empty_reconstruction_scores_zero_instead_of_stopping_the_eval(dataset, tmp_path):
    """Known cameras whose masks disagree can carve every Gaussian away: that run is a failure with F 0 in the
    means (not a crash, not a run left out of them)."""
    torch.manual_seed(0)
    rec = Reconstructor(model=ReconNet(preset("tiny").model))
    real = rec.reconstruct

    def carve_everything(images, *args, **kwargs):
        result = real(images, *args, **kwargs)
        if len(images) == 4:
            return dataclasses.replace(
                result, gaussians=result.gaussians.index(torch.zeros(len(result.gaussians), dtype=torch.bool))
            )
        return result

    rec.reconstruct = carve_everything
    cfg = EvalConfig(
        dataset=dataset, out=tmp_path / "ev", view_counts=(2, 4), points=2048, oracle_poses=True,
        reconstruct=ReconstructConfig(mesh=MeshConfig(resolution=32)),
    )  # fmt: skip
    out = run_eval(cfg, reconstructor=rec)
    four = [r for r in out["records"] if r["views"] == 4]
    assert four and all(r["merged_empty"] and r["merged_strict"]["fscore@0.05"] == 0.0 for r in four)
    assert out["by_views"]["4"]["merged_strict_fscore@0.05"] == 0.0
    assert out["by_views"]["2"]["merged_strict_fscore@0.05"] > 0.0
    json.loads((tmp_path / "ev" / "eval.json").read_text())  # strict JSON


def test_diagnose_views_table(dataset, tmp_path):
    from polysense.model.evaluation import diagnose_views as D

    torch.manual_seed(0)
    path = ckpt.save_model(tmp_path / "m.safetensors", ReconNet(preset("tiny").model))
    rows = D.view_rows(str(path), dataset, views=2)
    assert len(rows) == 4 and {r["view"] for r in rows} == {0, 1}  # 2 objects x 2 views
    for r in rows:
        assert 0 <= r["fg_iou"] <= 1 and 0 <= r["threshold_iou"] <= 1 and r["depth_err"] >= 0
    table = D.summary_table(rows)
    assert "| view 0 | 2 |" in table and "| views 1.. | 2 |" in table
