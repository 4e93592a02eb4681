"""LiDAR presets, ray pattern, Embree vs reference caster, noise model statistics and the sensor's files."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from conftest import normalized_asset, require

from polysense.generator import lidar
from polysense.generator.asset import Material, ObjectAsset, Part
from polysense.generator.lidar_presets import (
    HDL64E,
    OS1_64,
    VLP16,
    LidarScaling,
    custom_preset,
    fit_elevations_deg,
    get_preset,
)
from polysense.generator.lights import LightRig
from polysense.generator.sensor_api import SensorContext

trimesh = require("trimesh")


@pytest.fixture(scope="module")
def two_part_asset() -> ObjectAsset:
    box = trimesh.creation.box(extents=(1.0, 0.8, 0.6))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.35)
    ball.apply_translation((0.0, 0.0, 0.65))
    return normalized_asset([(box, "metal"), (ball, "glass")], uid="box_ball")


@pytest.fixture(scope="module")
def sphere_asset() -> ObjectAsset:
    return normalized_asset([(trimesh.creation.icosphere(subdivisions=3, radius=1.0), "textureless")], uid="ball")


def _ctx(asset: ObjectAsset, out_dir: Path, seed: int = 7) -> SensorContext:
    return SensorContext(
        asset=asset, cameras=(), lights=LightRig((), (0.1, 0.1, 0.1)), out_dir=out_dir, dataset_seed=seed
    )


def _load(out_dir: Path, k: int, clean: bool = False) -> dict:
    with np.load(out_dir / "lidar" / f"scan_{k:02d}{'_clean' if clean else ''}.npz") as z:
        return {key: z[key] for key in z.files}


def _elevation_deg_in_sensor(scan: dict) -> np.ndarray:
    w = scan["world_from_sensor"]
    local = (scan["xyz_world"] - w[:3, 3]) @ w[:3, :3]
    return np.degrees(np.arctan2(local[:, 2], np.linalg.norm(local[:, :2], axis=1)))


# --- presets and patterns ---------------------------------------------------------------------


def test_preset_tables():
    np.testing.assert_allclose(VLP16.elevations_deg, np.arange(-15, 16, 2))
    assert VLP16.azimuth_resolution_deg == pytest.approx(0.2)
    assert VLP16.range_sigma_m == pytest.approx(0.03) and VLP16.max_range_m == 100.0
    assert HDL64E.rings == 64 and HDL64E.elevations_deg[0] == pytest.approx(-24.89)
    assert HDL64E.elevations_deg[-1] == pytest.approx(1.97)
    spacing = np.diff(HDL64E.elevations_deg)
    assert spacing[:31].mean() > 0.45 and spacing[-31:].mean() < 0.36  # lower block coarser than the upper
    assert OS1_64.rings == 64
    assert OS1_64.elevations_deg[-1] - OS1_64.elevations_deg[0] == pytest.approx(45.0)
    for cols in (512, 1024, 2048):
        assert get_preset("OS1-64", cols).columns == cols
    with pytest.raises(ValueError, match="OS1-64"):
        get_preset("os1_64", 1000)
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("hdl32")
    assert custom_preset([5.0, -5.0, 0.0], 100).elevations_deg == (-5.0, 0.0, 5.0)
    with pytest.raises(ValueError):
        custom_preset([1.0, 1.0], 100)


def test_fit_elevations_keep_relative_spacing():
    table = np.asarray(HDL64E.elevations_deg)
    fitted = fit_elevations_deg(table, -20.0, 10.0)
    assert fitted[0] == pytest.approx(-20.0) and fitted[-1] == pytest.approx(10.0)
    np.testing.assert_allclose(np.diff(fitted) / np.diff(table), (30.0 / (table[-1] - table[0])), rtol=1e-12)


def test_ray_pattern_geometry():
    elev = np.array([-10.0, 0.0, 7.5])
    pat = lidar.ray_pattern(elev, columns=360, rotation_hz=10.0)
    assert pat.dirs_sensor.shape == (3 * 360, 3)
    np.testing.assert_allclose(np.linalg.norm(pat.dirs_sensor, axis=1), 1.0)
    got_elev = np.degrees(np.arcsin(pat.dirs_sensor[:, 2]))
    np.testing.assert_allclose(got_elev, elev[pat.ring], atol=1e-9)
    got_az = np.arctan2(pat.dirs_sensor[:, 1], pat.dirs_sensor[:, 0])
    np.testing.assert_allclose(np.cos(got_az - pat.azimuth_rad), 1.0, atol=1e-12)
    assert np.all(np.diff(pat.time_s) >= 0) and pat.time_s.max() < 0.1
    assert np.allclose(np.diff(np.unique(pat.azimuth_rad)), np.radians(1.0))


def test_world_from_sensor_is_upright_and_faces_target():
    w = lidar.world_from_sensor_at(np.array([2.0, -1.0, 0.4]))
    np.testing.assert_allclose(w[:3, :3].T @ w[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(w[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(w[:3, 2], [0, 0, 1])
    np.testing.assert_allclose(w[:3, 0], -np.array([2.0, -1.0, 0.0]) / np.sqrt(5.0))


# --- casting ------------------------------------------------------------------------------------


def test_embree_caster_matches_reference_twin(two_part_asset):
    require("embreex")
    mesh = two_part_asset.to_trimesh()
    w = lidar.world_from_sensor_at(np.array([1.7, 0.6, 0.3]))
    pat = lidar.ray_pattern(np.linspace(-25.0, 20.0, 24), columns=720, rotation_hz=10.0)
    keep = np.abs(pat.azimuth_rad) < np.radians(40.0)  # rays towards the object only, to keep the twin fast
    dirs = pat.dirs_sensor[keep] @ w[:3, :3].T
    origins = np.broadcast_to(w[:3, 3], dirs.shape).copy()
    face_e, t_e = lidar.cast_first_embree(lidar.make_embree_caster(mesh), origins, dirs)
    face_r, t_r = lidar.cast_first_reference(mesh, origins, dirs)
    hit_e, hit_r = face_e >= 0, face_r >= 0
    assert hit_e.sum() > 500
    assert (hit_e != hit_r).mean() < 0.002  # only rays grazing an edge may disagree
    both = hit_e & hit_r
    np.testing.assert_allclose(t_e[both], t_r[both], atol=1e-6)
    assert (face_e[both] == face_r[both]).mean() > 0.99  # ties on shared edges may pick the neighbour


# --- the sensor ---------------------------------------------------------------------------------


def test_clean_points_on_mesh_and_attributes(two_part_asset, tmp_path):
    require("embreex")
    cfg = lidar.LidarConfig(preset="vlp16", scans=2)
    out = lidar.render(_ctx(two_part_asset, tmp_path), cfg)
    mesh = two_part_asset.to_trimesh()
    _, _, part = two_part_asset.merged()
    refl = {"metal": 0.9, "glass": 0.05}
    for k in range(2):
        clean = _load(tmp_path, k, clean=True)
        assert len(clean["range"]) > 300
        _, dist, _ = trimesh.proximity.closest_point(mesh, clean["xyz_world"])
        assert dist.max() < 1e-5  # object size is 1
        np.testing.assert_allclose(clean["normal_world"], mesh.face_normals[clean["face"]], atol=1e-6)
        origin = clean["world_from_sensor"][:3, 3]
        np.testing.assert_allclose(np.linalg.norm(clean["xyz_world"] - origin, axis=1), clean["range"], atol=1e-9)
        # intensity = reflectivity(material of the hit part) * |cos incidence| * exp(-a * range_m)
        dirs = (clean["xyz_world"] - origin) / clean["range"][:, None]
        cos_inc = np.abs(np.einsum("ij,ij->i", dirs, mesh.face_normals[clean["face"]]))
        want = np.array([refl[two_part_asset.parts[p].material.category] for p in part[clean["face"]]])
        want = want * cos_inc * np.exp(-0.004 * clean["range"])
        np.testing.assert_allclose(clean["intensity"], want, rtol=1e-5, atol=1e-7)
        assert set(np.unique(part[clean["face"]])) == {0, 1}  # both materials seen
        assert out.meta["scans"][k]["clean_points"] == len(clean["range"])


def test_ring_elevations_match_table(sphere_asset, tmp_path):
    require("embreex")
    # "real": the preset's table itself
    cfg = lidar.LidarConfig(preset="vlp16", scans=1, distance_range=(1.6, 1.6), height_range=(0.0, 0.0),
                            scaling=LidarScaling(vertical_fov="real"))  # fmt: skip
    lidar.render(_ctx(sphere_asset, tmp_path / "real"), cfg)
    clean = _load(tmp_path / "real", 0, clean=True)
    table = np.asarray(VLP16.elevations_deg)
    np.testing.assert_allclose(_elevation_deg_in_sensor(clean), table[clean["ring"]], atol=1e-6)
    assert len(np.unique(clean["ring"])) >= 10
    # "fit_object": an affine image of the table covering the object (+5 % margin): nearly every ring hits
    cfg = dataclasses.replace(cfg, preset="hdl64e", scaling=LidarScaling(vertical_fov="fit_object"))
    out = lidar.render(_ctx(sphere_asset, tmp_path / "fit"), cfg)
    clean = _load(tmp_path / "fit", 0, clean=True)
    resolved = clean["elevations_deg"]
    np.testing.assert_allclose(resolved, out.meta["scans"][0]["elevations_deg"])
    table = np.asarray(HDL64E.elevations_deg)
    slope, icpt = np.polyfit(table, resolved, 1)
    np.testing.assert_allclose(slope * table + icpt, resolved, atol=1e-9)
    np.testing.assert_allclose(_elevation_deg_in_sensor(clean), resolved[clean["ring"]], atol=1e-6)
    assert len(np.unique(clean["ring"])) >= 56


def _noise_cfg(**kw) -> lidar.LidarConfig:
    base = dict(preset="custom", custom_elevations_deg=tuple(np.linspace(-10, 10, 64)), columns=4096, scans=3,
                per_beam_bias_sigma_m=0.0, dropout_prob=0.0, grazing_dropout_deg=90.0, min_intensity=0.0)  # fmt: skip
    base.update(kw)
    return lidar.LidarConfig(**base)


def _paired_errors(out_dir: Path, scans: int):
    errs, kept, total = [], 0, 0
    for k in range(scans):
        meas, clean = _load(out_dir, k), _load(out_dir, k, clean=True)
        idx = np.searchsorted(clean["ray_index"], meas["ray_index"])
        assert np.array_equal(clean["ray_index"][idx], meas["ray_index"])
        errs.append(meas["range"] - clean["range"][idx])
        kept, total = kept + len(meas["range"]), total + len(clean["range"])
    return np.concatenate(errs), kept, total


def test_noise_sigma_and_dropout_match_config(sphere_asset, tmp_path):
    require("embreex")
    sigma_m, drop = 0.01, 0.2
    out = lidar.render(_ctx(sphere_asset, tmp_path), _noise_cfg(range_sigma_m=sigma_m, dropout_prob=drop))
    err, kept, total = _paired_errors(tmp_path, 3)
    assert total > 20000
    assert abs(err.std() / sigma_m - 1.0) < 0.10
    assert abs((1.0 - kept / total) / drop - 1.0) < 0.10
    assert abs(err.mean()) < 4 * sigma_m / np.sqrt(len(err))
    meas = _load(tmp_path, 0)
    origin = meas["world_from_sensor"][:3, 3]
    np.testing.assert_allclose(np.linalg.norm(meas["xyz_world"] - origin, axis=1), meas["range"], atol=1e-9)
    assert out.meta["noise_units"]["range_sigma"] == pytest.approx(sigma_m)


def test_scaling_converts_metres_to_units(sphere_asset, tmp_path):
    require("embreex")
    cfg = _noise_cfg(range_sigma_m=0.01, scaling=LidarScaling(object_size_m=0.5), scans=2)
    lidar.render(_ctx(sphere_asset, tmp_path), cfg)
    err, _, _ = _paired_errors(tmp_path, 2)
    assert abs(err.std() / 0.02 - 1.0) < 0.10  # 1 cm on a 0.5 m object = 0.02 units


def test_per_beam_bias_grazing_intensity_and_range_cuts(two_part_asset, tmp_path):
    require("embreex")
    cfg = _noise_cfg(range_sigma_m=1e-4, per_beam_bias_sigma_m=0.02, grazing_dropout_deg=60.0,
                     min_intensity=0.3, max_range_m=2.2, distance_range=(1.8, 2.0), scans=1)  # fmt: skip
    out = lidar.render(_ctx(two_part_asset, tmp_path), cfg)
    meas, clean = _load(tmp_path, 0), _load(tmp_path, 0, clean=True)
    bias = np.asarray(out.meta["scans"][0]["bias_per_ring"])
    assert bias.shape == (64,) and bias.std() > 0.005
    idx = np.searchsorted(clean["ray_index"], meas["ray_index"])
    err = meas["range"] - clean["range"][idx]
    for ring in np.unique(meas["ring"]):
        sel = meas["ring"] == ring
        assert abs(err[sel].mean() - bias[ring]) < 1e-4
    origin = meas["world_from_sensor"][:3, 3]
    dirs = (meas["xyz_world"] - origin) / meas["range"][:, None]
    cos_inc = np.abs(np.einsum("ij,ij->i", dirs, meas["normal_world"]))
    assert cos_inc.min() >= np.cos(np.radians(60.0)) - 1e-6
    assert meas["intensity"].min() >= 0.3  # glass (0.05) never returns
    assert clean["range"].max() <= 2.2 and meas["range"].max() <= 2.2
    assert out.meta["scans"][0]["dropped"]["low_intensity"] > 0


def test_noise_off_equals_clean_and_determinism(two_part_asset, tmp_path):
    require("embreex")
    lidar.render(_ctx(two_part_asset, tmp_path / "off"), lidar.LidarConfig(scans=1, noise=False))
    a, b = _load(tmp_path / "off", 0), _load(tmp_path / "off", 0, clean=True)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    cfg = lidar.LidarConfig(preset="os1_64", columns=512, scans=2)
    lidar.render(_ctx(two_part_asset, tmp_path / "a"), cfg)
    lidar.render(_ctx(two_part_asset, tmp_path / "b"), cfg)
    lidar.render(_ctx(two_part_asset, tmp_path / "c", seed=8), cfg)
    for k in range(2):
        a, b, c = _load(tmp_path / "a", k), _load(tmp_path / "b", k), _load(tmp_path / "c", k)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
        assert not np.array_equal(a["world_from_sensor"], c["world_from_sensor"])


def test_files_ply_and_meta(two_part_asset, tmp_path):
    require("embreex")
    plyfile = require("plyfile")
    out = lidar.render(_ctx(two_part_asset, tmp_path), lidar.LidarConfig(preset="vlp16", scans=2))
    assert set(out.object_files) == {f"lidar_scan_{k:02d}{s}" for k in range(2) for s in ("", "_npz", "_clean")}
    for path in out.object_files.values():
        assert (tmp_path / path).is_file()
    ply = plyfile.PlyData.read(str(tmp_path / out.object_files["lidar_scan_01"]))
    assert not ply.text and ply.byte_order == "<"
    vert = ply["vertex"].data
    assert list(vert.dtype.names) == [name for name, _ in lidar.PLY_FIELDS]
    npz = _load(tmp_path, 1)
    assert len(vert) == len(npz["range"]) == out.meta["scans"][1]["points"]
    np.testing.assert_allclose(np.stack([vert["x"], vert["y"], vert["z"]], 1), npz["xyz_world"], atol=1e-6)
    np.testing.assert_array_equal(vert["ring"], npz["ring"])
    np.testing.assert_array_equal(vert["face"], npz["face"])
    assert npz["world_from_sensor"].shape == (4, 4)
    meta = out.meta
    assert meta["preset"]["name"] == "vlp16" and len(meta["preset"]["elevations_deg"]) == 16
    assert meta["scaling"]["object_size_m"] == 1.0 and meta["noise_on"] is True
    assert len(meta["scans"]) == 2 and np.asarray(meta["scans"][0]["world_from_sensor"]).shape == (4, 4)


def test_bad_config_raises():
    with pytest.raises(ValueError, match="scans"):
        lidar.LidarConfig(scans=0)
    with pytest.raises(ValueError, match="dropout_prob"):
        lidar.LidarConfig(dropout_prob=1.5)
    with pytest.raises(ValueError, match="distance_range"):
        lidar.LidarConfig(distance_range=(3.0, 1.0))
    with pytest.raises(ValueError, match="reflectivity"):
        asset = ObjectAsset("x", "p", (Part(np.eye(3), np.array([[0, 1, 2]]), Material("metal")),))
        lidar.reflectivity_per_face(asset, (("glass", 0.1),))


def test_real_mesh_clean_points_on_mesh(real_assets_dir, tmp_path):
    require("embreex")
    mesh = trimesh.load(real_assets_dir / "bunny.ply", force="mesh")
    asset = normalized_asset([(mesh, "textured_diffuse")], uid="bunny")
    lidar.render(_ctx(asset, tmp_path), lidar.LidarConfig(preset="os1_64", columns=1024, scans=1))
    clean = _load(tmp_path, 0, clean=True)
    assert len(clean["range"]) > 1000
    _, dist, _ = trimesh.proximity.closest_point(asset.to_trimesh(), clean["xyz_world"])
    assert dist.max() < 1e-5
