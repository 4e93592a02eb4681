"""Exposure: the clipped-pixel measure, the highlight-cap rule (pure numpy), and the pipeline end to end:
an untextured mesh file keeps its shading, meta.json records the per-view clipped fraction, and the run
summary warns about a view over 2 %."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import require

from polysense.generator import exposure
from polysense.generator.lights import Light, LightConfig, LightRig


def test_clip_level_is_243_of_255():
    rgb = np.array([[[243, 243, 243], [242, 255, 255], [255, 255, 255], [10, 10, 10]]], np.uint8)
    np.testing.assert_array_equal(exposure.clipped_mask(rgb), [[True, False, True, False]])
    fg = np.array([[True, True, False, True]])
    assert exposure.clipped_fraction(rgb, fg) == pytest.approx(1 / 3)
    assert exposure.clipped_fraction(rgb, np.zeros_like(fg)) == 0.0
    assert exposure.CLIP_LINEAR == pytest.approx(((0.95 + 0.055) / 1.055) ** 2.4)


def _encode(straight: np.ndarray) -> np.ndarray:
    from polysense.generator.cycles_render import premultiplied_to_png_rgba

    rgba = np.concatenate([straight, np.ones_like(straight[..., :1])], -1)
    return premultiplied_to_png_rgba(rgba)[..., :3]


@pytest.mark.parametrize("max_clipped", [0.0, 0.01, 0.05])
def test_limit_is_the_largest_factor_within_the_allowance(rng, max_clipped):
    straight = rng.gamma(2.0, 1.5, size=(40, 50, 3))  # HDR values, many above 1
    fg = rng.random((40, 50)) < 0.6
    k = exposure.view_exposure_limit(straight, fg, max_clipped)
    allowed = np.floor(max_clipped * fg.sum())
    assert exposure.clipped_mask(_encode(straight * k))[fg].sum() <= allowed
    # Tight: 1 % more exposure clips more pixels than allowed.
    assert exposure.clipped_mask(_encode(straight * k * 1.01))[fg].sum() > allowed


def test_counted_pixels_only_and_no_limit_without_any(rng):
    straight = np.full((10, 10, 3), 0.1)
    straight[:5] = 50.0  # half the view is a mirror image of a light
    fg = np.ones((10, 10), bool)
    assert exposure.view_exposure_limit(straight, fg, 0.01) < 0.02
    counted = np.zeros((10, 10), bool)
    counted[5:] = True
    assert exposure.view_exposure_limit(straight, fg, 0.01, counted) > 8.0
    assert exposure.view_exposure_limit(straight, np.zeros((10, 10), bool), 0.01) == np.inf
    assert exposure.highlight_cap_scale([straight * 0.0], [fg], 0.01) == 1.0
    assert exposure.highlight_cap_scale([straight, straight * 0.5], [fg, fg], 0.01) == pytest.approx(
        exposure.view_exposure_limit(straight, fg, 0.01)
    )


def test_diffuse_lit_excludes_specular_highlights():
    combined = np.array([[[2.0, 2.0, 2.0], [2.0, 2.0, 2.0], [0.0, 0.0, 0.0]]])
    diffuse = np.array([[[1.9, 1.8, 1.9], [0.1, 0.1, 0.1], [0.0, 0.0, 0.0]]])  # diffuse; metal; black
    lit = exposure.diffuse_lit(combined, diffuse, np.ones((1, 3), bool))
    np.testing.assert_array_equal(lit, [[True, False, False]])


def test_light_rig_scaled():
    rig = LightRig((Light("area", (1.0, 0.0, 2.0), (1.0, 1.0, 1.0), 200.0, 1.0),), (0.2, 0.2, 0.2))
    half = rig.scaled(0.5)
    assert half.lights[0].power_w == 100.0 and half.ambient_rgb == (0.1, 0.1, 0.1)
    assert dataclasses.replace(half.lights[0], power_w=200.0) == rig.lights[0]


# --- the pipeline (Blender) -------------------------------------------------------------------------


def _icosphere_file(tmp_path: Path) -> Path:
    """A material-less mesh file (PLY): the loader gives it the default untextured material."""
    import trimesh

    path = tmp_path / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=3).export(path)
    return path


def _run(tmp_path: Path, source: Path, name: str, **kw):
    from polysense.generator.config import GenerateConfig, RunConfig
    from polysense.generator.cycles_render import CyclesConfig
    from polysense.generator.runner import run

    cycles = kw.pop("cycles", CyclesConfig())
    cfg = GenerateConfig(
        out=str(tmp_path / name),
        source=str(source),
        count=0,
        views=2,
        resolution=32,
        samples=8,
        sensors=("rgb", "mask"),
        write_glb=False,
        cycles=dataclasses.replace(cycles, threads=1),
        run=RunConfig(workers=0),
        **kw,
    )
    summary = run(cfg, progress=False)
    assert not summary.failed, summary.failed
    (uid,) = summary.done
    return summary, uid, json.loads((tmp_path / name / uid / "meta.json").read_text())


@pytest.mark.blender
def test_untextured_mesh_keeps_its_shading_and_meta_records_it(tmp_path):
    require("bpy")
    from polysense.generator.cycles_render import CyclesConfig

    src = _icosphere_file(tmp_path)
    fixed_summary, _, fixed = _run(tmp_path, src, "fixed", cycles=CyclesConfig(exposure="fixed"))
    summary, uid, meta = _run(tmp_path, src, "rule")
    # The rig as sampled blows the white sphere out; the rule keeps every view under 2 %.
    assert max(fixed["exposure"]["clipped_fraction"]) > 0.1 and fixed["exposure"]["scale"] == 1.0
    assert fixed_summary.warnings
    clipped = meta["exposure"]["clipped_fraction"]
    assert len(clipped) == 2 and max(clipped) < 0.02, clipped
    assert meta["exposure"]["rule"] == "highlight_cap" and 0.0 < meta["exposure"]["scale"] < 1.0
    assert summary.warnings == []
    # The recorded rig is the one the images saw: the sampled rig times the exposure factor.
    k = meta["exposure"]["scale"]
    for lit, sampled in zip(meta["lights"]["lights"], fixed["lights"]["lights"]):
        assert lit["power_w"] == pytest.approx(sampled["power_w"] * k)
    assert meta["lights"]["ambient_rgb"][0] == pytest.approx(fixed["lights"]["ambient_rgb"][0] * k)
    # The recorded fraction is the one of the PNG as written, on the mask.
    from PIL import Image

    obj = tmp_path / "rule" / uid
    views = json.loads((obj / "cameras.json").read_text())["views"]
    for v, c in zip(views, clipped):
        rgb = np.asarray(Image.open(obj / v["files"]["rgb"]))[..., :3]
        fg = np.asarray(Image.open(obj / v["files"]["mask"])) > 0
        assert exposure.clipped_fraction(rgb, fg) == pytest.approx(c, abs=1e-6)
        assert rgb[fg].astype(float).std() > 10.0, "shading left"


@pytest.mark.blender
def test_run_summary_warns_about_a_clipped_view(tmp_path):
    require("bpy")
    from polysense.generator.cycles_render import CyclesConfig

    huge = LightConfig(key_power_w=(2e4, 2e4), rim_power_w=(2e3, 2e3))
    summary, uid, meta = _run(
        tmp_path, _icosphere_file(tmp_path), "ds", lights=huge, cycles=CyclesConfig(exposure="fixed")
    )
    over = [i for i, c in enumerate(meta["exposure"]["clipped_fraction"]) if c > exposure.WARN_CLIPPED_FRACTION]
    assert over, meta["exposure"]
    assert [w.split(":")[0] for w in summary.warnings] == [uid] * len(over)
    assert [f"view {i}" in w for i, w in zip(over, summary.warnings)] == [True] * len(over)
    assert any("clipped" in w for w in meta["warnings"])
    manifest = (tmp_path / "ds" / "manifest.jsonl").read_text()
    assert "clip_warnings" not in manifest


@pytest.mark.blender
def test_real_untextured_mesh_clips_under_two_percent(tmp_path, real_assets_dir):
    require("bpy")
    path = real_assets_dir / "teapot.stl"
    if not path.is_file():
        pytest.skip(f"{path} missing")
    summary, _, meta = _run(tmp_path, path, "teapot")
    assert max(meta["exposure"]["clipped_fraction"]) < 0.02, meta["exposure"]
    assert summary.warnings == []


def test_later_sensors_see_the_exposed_rig(tmp_path, monkeypatch):
    """Polarization renders under the rig Cycles' exposure factor scaled (fakes stand in for both renderers)."""
    from polysense.core.cameras import CameraConfig, sample_cameras
    from polysense.generator import cycles_render, mitsuba_render, object_pipeline
    from polysense.generator.config import GenerateConfig
    from polysense.generator.lights import sample_light_rig
    from polysense.generator.sensor_api import SensorContext, SensorOutput

    seen = {}

    def fake_polarization(ctx, cfg):
        seen["rig"] = ctx.lights
        return SensorOutput()

    monkeypatch.setattr(cycles_render, "render", lambda ctx, cfg, s: SensorOutput(meta={"exposure_scale": 0.25}))
    monkeypatch.setattr(mitsuba_render, "render", fake_polarization)
    rng = np.random.default_rng(0)
    rig = sample_light_rig(LightConfig(), rng)
    cams = tuple(sample_cameras(CameraConfig(views=1, width=8, height=8), rng))
    ctx = SensorContext(None, cams, rig, tmp_path, dataset_seed=0)
    object_pipeline.run_sensors(ctx, GenerateConfig(sensors=("rgb", "polarization")))
    assert seen["rig"] == rig.scaled(0.25)
