"""``polysense compare`` end to end on a tiny ray-cast dataset: outputs, resume, the stability perturbations."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import require
from fake_dataset import write_fake_dataset

from polysense.core import frames
from polysense.model.evaluation import compare as C
from polysense.model.evaluation import compare_report as R
from polysense.model.evaluation import stability as S

FAST = ("ball", "hull-gt", "tsdf-gt")


def _cfg(tmp_path, **kw) -> C.CompareConfig:
    base = dict(dataset=tmp_path / "data", out=tmp_path / "out", methods=FAST, views=(1, 2), points=2048,
                hull_resolution=32, tsdf_resolution=32, progress=False)  # fmt: skip
    return C.CompareConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    require("skimage")
    return write_fake_dataset(tmp_path_factory.mktemp("cmp") / "data", ("box", "sphere"), views=4, size=32)


def test_compare_writes_tables_charts_and_resumes(dataset, tmp_path, monkeypatch):
    require("matplotlib")
    cfg = _cfg(tmp_path, dataset=dataset)
    summary = C.run_compare(cfg)
    out = cfg.out
    assert len(summary["records"]) == 2 * 2 * len(FAST)
    for name in ("compare.json", "compare.md", "accuracy_vs_time.png", "fscore_vs_views.png"):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / "objects").iterdir()) == ["fake-box-000.json", "fake-sphere-001.json"]
    md = (out / "compare.md").read_text()
    assert "polysense compare" in md and "## Failures" in md and "| hull-gt |" in md
    t = summary["by_method_views"]
    assert t["hull-gt|2"]["runs"] == 2 and t["tsdf-gt|2"]["strict_fscore@0.05_all"] > 0.5
    rec = summary["records"][0]
    assert {"strict", "icp", "seconds", "status", "failure", "view_ids"} <= set(rec)

    calls = []
    real = C.run_one
    monkeypatch.setattr(C, "run_one", lambda *a: calls.append(a[1]) or real(*a))
    again = C.run_compare(cfg)  # everything recorded: nothing reruns, same numbers
    assert calls == []
    assert again["by_method_views"]["hull-gt|2"] == t["hull-gt|2"]
    C.run_compare(dataclasses.replace(cfg, methods=FAST + ("colmap",)))  # a new method: only it runs
    assert set(calls) == {"colmap"} and len(calls) == 4
    saved = json.loads((out / "objects" / "fake-box-000.json").read_text())
    assert len(saved["records"]) == 2 * (len(FAST) + 1)


def test_compare_counts_a_crashing_method_as_a_failure(dataset, tmp_path, monkeypatch):
    from polysense.model.evaluation.baselines import ball

    monkeypatch.setattr(ball, "run", lambda v: 1 / 0)
    summary = C.run_compare(_cfg(tmp_path, dataset=dataset, methods=("ball",), views=(1,)))
    row = summary["by_method_views"]["ball|1"]
    assert row["failures"] == 2 and row["failure_reasons"] == {"error": 2}
    assert row["strict_fscore@0.05_all"] == 0.0 and row["strict_fscore@0.05"] is None
    assert "ZeroDivisionError" in summary["records"][0]["detail"]


def test_polysense_methods_run_and_share_one_reconstruction(dataset, tmp_path, one_torch_thread):
    require("torch")
    cfg = _cfg(tmp_path, dataset=dataset, methods=("polysense", "pixel", "hull", "polysense-oracle"), views=(2,),
               max_objects=1)  # fmt: skip
    summary = C.run_compare(cfg)
    recs = {r["method"]: r for r in summary["records"]}
    assert set(recs) == set(cfg.methods)
    for r in recs.values():
        assert r["status"] in ("ok", "partial"), r["detail"]
        # the poses given fix the oracle's frame (view 0's camera, scale 1); the pose-free outputs are fitted
        want = "reference_camera" if r["method"] == "polysense-oracle" else "pixels"
        assert r["alignment"]["method"] == want and r["strict"] is not None
    assert recs["pixel"]["seconds"] <= recs["polysense"]["seconds"]
    assert "minus" in recs["pixel"]["seconds_note"] and "cameras given" in recs["polysense-oracle"]["seconds_note"]
    assert recs["polysense-oracle"]["reference_view"] == 0


def test_pareto_front():
    secs = np.array([1.0, 2.0, 0.5, 3.0, 2.5])
    f = np.array([0.5, 0.7, 0.2, 0.6, 0.9])
    assert R.pareto_front(secs, f).tolist() == [2, 0, 1, 4]


@pytest.mark.parametrize("kind", ["res64", "crop", "jpeg30", "noise0.05", "dark"])
def test_perturbations_keep_pixels_and_cameras_consistent(dataset, kind):
    """After a perturbation the GT depth, masks and K still describe the image: a surface point of a view
    projects into that view's (new) foreground; the image loses its alpha."""
    obj = C.load_object(dataset / "fake-box-000")
    obj = dataclasses.replace(obj, rgb=np.repeat(np.repeat(obj.rgb, 4, 1), 4, 2),
                              alpha=np.repeat(np.repeat(obj.alpha, 4, 1), 4, 2),
                              depth_z=np.repeat(np.repeat(obj.depth_z, 4, 1), 4, 2),
                              K_px=np.stack([frames.scale_K(K, 4, 4) for K in obj.K_px]))  # 128^2, as the suite  # fmt: skip
    p = S.perturb(obj, kind, np.random.default_rng(0))
    assert p.alpha is None and p.rgb.shape[:3] == p.depth_z.shape and p.rgb.dtype == np.float32
    assert 0 <= p.rgb.min() and p.rgb.max() <= 1
    v = 0
    d = p.depth_z[v]
    fg = np.isfinite(d)
    pts = frames.depth_z_to_points_world(np.where(fg, d, 0.0), p.K_px[v], p.world_from_cam[v])[fg]
    uv = frames.project_points_cv(frames.transform_points(frames.invert_rigid(p.world_from_cam[v]), pts), p.K_px[v])
    col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    assert p.masks[v][row, col].all()
    if kind == "res64":
        assert p.rgb.shape[1:3] == (64, 64)
    if kind == "crop":
        assert p.rgb.shape[1:3] == (88, 88) and p.K_px[0, 0, 2] == pytest.approx(obj.K_px[0, 0, 2] - 36)
    if kind == "dark":
        assert p.rgb.mean() < 0.6 * S._composited(obj).mean()


def test_stability_conditions_cover_the_issue():
    names = {c.name for c in S.CONDITIONS}
    assert {"glass", "metal", "textureless", "thin", "one_view", "opposite", "arc_30deg", "res64", "jpeg30",
            "noise0.05", "offcentre_crop", "dark"} <= names  # fmt: skip
    assert all(c.source in S.SOURCES for c in S.CONDITIONS)
    rng = np.random.default_rng(0)
    from polysense.cli import stability_data as SD

    a, b = SD.opposite_eyes(rng)
    cos = np.dot(a[:2], b[:2]) / np.linalg.norm(a[:2]) / np.linalg.norm(b[:2])
    assert np.degrees(np.arccos(cos)) > 170
    arc = np.array(SD.arc_eyes(rng))
    az = np.degrees(np.unwrap(np.arctan2(arc[:, 1], arc[:, 0])))
    assert len(arc) == 8 and az.max() - az.min() == pytest.approx(30.0)


def test_stability_suite_counts_failures_per_method_and_condition(tmp_path):
    """The suite's plumbing on ray-cast stand-ins for its generated sets (no Blender): every condition x method
    is run and counted, and the report says n failed / n."""
    require("skimage")
    require("matplotlib")
    data = tmp_path / "suite"
    for name, src in S.SOURCES.items():
        write_fake_dataset(data / name, ("box", "sphere"), views=src.views, size=32)
    cfg = _cfg(tmp_path, dataset=None, methods=("ball", "hull-gt"), suite="stability", suite_data=data, quick=True)
    summary = S.run_stability(cfg, {name: data / name for name in S.SOURCES})
    t = summary["by_method_condition"]
    assert len(summary["records"]) == len(S.CONDITIONS) * 2 * 2
    assert all(t[f"{m}|{c.name}"]["runs"] == 2 for m in cfg.methods for c in S.CONDITIONS)
    md = (cfg.out / "stability.md").read_text()
    assert "## Failures (n failed / n)" in md and "| hull-gt |" in md and " / 2 |" in md
    assert (cfg.out / "failure_rates.png").is_file()


def test_cli(dataset, tmp_path, capsys):
    from polysense.cli.compare import cli_main

    out = tmp_path / "cli"
    rc = cli_main(["--dataset", str(dataset), "--methods", "ball", "--views", "1", "--out", str(out), "--no-progress",
                   "--points", "1024"])  # fmt: skip
    assert rc == 0 and (out / "compare.md").is_file()
    assert "polysense compare" in capsys.readouterr().out
    assert cli_main(["--methods", "ball", "--out", str(out), "--no-progress"]) == 2  # no --dataset
