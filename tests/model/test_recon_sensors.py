"""Sensor checkpoints at inference: DoLP / AoLP and sparse LiDAR depth prepared as training prepares them
(model/reconstruction/views.py against model/training/data.py), the checkpoint's sensors entry, the shipped
polarization checkpoint end to end, and the errors."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from fake_dataset import write_fake_dataset

from polysense.cli.reconstruct import cli_main
from polysense.core import dataset_format, exr_io, frames
from polysense.core.errors import InputError
from polysense.model import checkpoint as ckpt
from polysense.model.network import ModelConfig, ReconNet
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstruct import Reconstructor, ViewSensors, prepare_view, view_sensors
from polysense.model.reconstruction.views import sensor_channels
from polysense.model.training.data import DataConfig, load_object, nearest_indices, sparse_depth_image
from polysense.model.training.train import preset

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SIZE = 48  # view side (px): a multiple of the 16 px the training comparisons resize to


def _add_sensor_files(obj_dir, rng) -> None:
    """DoLP / AoLP EXRs per view (a toy from the normals: DoLP grows at grazing angles, AoLP is the normal's
    image-plane azimuth) and one LiDAR scan (surface points), listed as the generator lists them."""
    cams, files = dataset_format.read_cameras(obj_dir)
    (obj_dir / "polarization").mkdir(exist_ok=True)
    for v, (cam, f) in enumerate(zip(cams, files)):
        n_world = exr_io.read_rgb_exr(obj_dir / f["normal"])[..., :3].reshape(-1, 3)
        n_cam = (n_world @ frames.invert_rigid(cam.world_from_cam)[:3, :3].T).reshape(cam.height, cam.width, 3)
        hit = np.linalg.norm(n_cam, axis=-1) > 0.5
        dolp = np.where(hit, 0.6 * (1 - np.abs(n_cam[..., 2])) + rng.uniform(0, 0.05, hit.shape), 0.0)
        aolp = np.where(hit, np.mod(np.arctan2(n_cam[..., 1], n_cam[..., 0]), np.pi), 0.0)
        f["dolp"], f["aolp"] = f"polarization/{v:04d}_dolp.exr", f"polarization/{v:04d}_aolp.exr"
        exr_io.write_exr(obj_dir / f["dolp"], {"Y": dolp})
        exr_io.write_exr(obj_dir / f["aolp"], {"Y": aolp})
    dataset_format.write_json_atomic(
        obj_dir / "cameras.json", dataset_format.cameras_json(cams, dict(enumerate(files)))
    )
    with np.load(obj_dir / "points" / "surface.npz") as z:
        scan = z["points_world"][::3]
    (obj_dir / "lidar").mkdir(exist_ok=True)
    np.savez(obj_dir / "lidar" / "scan_00.npz", points_world=scan)
    meta = json.loads((obj_dir / "meta.json").read_text())
    meta["files"]["lidar_scan_00"] = "lidar/scan_00.npz"
    dataset_format.write_json_atomic(obj_dir / "meta.json", meta)


@pytest.fixture(scope="module")
def obj_dir(tmp_path_factory):
    root = write_fake_dataset(tmp_path_factory.mktemp("fake"), families=("box",), views=2, size=SIZE)
    obj = root / "fake-box-000"
    _add_sensor_files(obj, np.random.default_rng(3))
    return obj


def _view_sensors(obj_dir, v: int) -> ViewSensors:
    _, files = dataset_format.read_cameras(obj_dir)
    return ViewSensors(dolp=obj_dir / files[v]["dolp"], aolp_rad=obj_dir / files[v]["aolp"])


def _lidar_depth_image(obj_dir, v: int) -> np.ndarray:
    """View v's sparse LiDAR depth image at its own resolution (z of the nearest return, inf where none)."""
    cams, _ = dataset_format.read_cameras(obj_dir)
    with np.load(obj_dir / "lidar" / "scan_00.npz") as z:
        scan = z["points_world"].astype(np.float64)
    img = sparse_depth_image(scan, cams[v].K_px, cams[v].world_from_cam, SIZE)
    return np.where(img[..., 1] > 0, 4.0 * img[..., 0], np.inf).astype(np.float32)


def test_polarization_channels_equal_training(obj_dir):
    """The same DoLP / AoLP files through load_object (training) and prepare_view (inference), a square view:
    identical channels (training keeps them as float16); arrays give what files give."""
    obj = load_object(obj_dir, DataConfig(image_size=16, sensors=("polarization",)))
    _, files = dataset_format.read_cameras(obj_dir)
    for v in range(2):
        sensors = _view_sensors(obj_dir, v)
        pv = prepare_view(obj_dir / files[v]["rgb"], 16, v, sensors, ("polarization",))
        assert pv.extras.shape == (16, 16, 3) and np.abs(pv.extras[..., 0]).max() > 0.1
        np.testing.assert_array_equal(pv.extras.astype(np.float16), obj.extras[v])
        arrays = ViewSensors(
            dolp=exr_io.read_exr(sensors.dolp)["Y"], aolp_rad=exr_io.read_exr(sensors.aolp_rad)["Y"][..., None]
        )
        np.testing.assert_array_equal(
            prepare_view(obj_dir / files[v]["rgb"], 16, v, arrays, ("polarization",)).extras, pv.extras
        )


def test_lidar_channels_equal_training(obj_dir):
    """A scan's points: training projects them into the 16² view (load_object), inference reads the view's
    full-resolution sparse depth image of the same scan; identical channels."""
    obj = load_object(obj_dir, DataConfig(image_size=16, sensors=("polarization", "lidar")))
    _, files = dataset_format.read_cameras(obj_dir)
    for v in range(2):
        depth = _lidar_depth_image(obj_dir, v)
        assert np.isfinite(depth).sum() > 20
        sensors = dataclasses.replace(_view_sensors(obj_dir, v), lidar_depth_z=depth)
        pv = prepare_view(obj_dir / files[v]["rgb"], 16, v, sensors, ("polarization", "lidar"))
        assert pv.extras.shape == (16, 16, 5) and pv.extras[..., 4].sum() > 5
        np.testing.assert_array_equal(pv.extras.astype(np.float16), obj.extras[v])


@pytest.mark.parametrize("width, height", [(40, 24), (24, 40)])
def test_extras_are_padded_like_the_rgb(width, height):
    """A non-square image: the extra channels are zero ("no signal") where the RGB is the grey padding and carry
    the signal where the image is, row / column for row / column by the nearest-centre resize."""
    rgb = np.zeros((height, width, 3), np.float32)
    rgb[..., 0] = 1.0  # red image, grey padding
    sensors = ViewSensors(
        dolp=np.full((height, width), 0.5, np.float32),
        aolp_rad=np.zeros((height, width), np.float32),
        lidar_depth_z=np.full((height, width), 2.0, np.float32),
    )
    pv = prepare_view(rgb, 16, 0, sensors, ("polarization", "lidar"))
    side, offset, extent = 40, (40 - min(width, height)) // 2, min(width, height)
    idx = nearest_indices(side, 16)
    inside_1d = (idx >= offset) & (idx < offset + extent)
    inside = np.broadcast_to(inside_1d[:, None] if height < width else inside_1d[None, :], (16, 16))
    expected = np.stack([0.5 * inside, 0.5 * inside, 0 * inside, 0.5 * inside, 1.0 * inside], -1)
    np.testing.assert_allclose(pv.extras, expected, atol=1e-7)
    grey = np.all(np.abs(pv.image - 0.5) < 1e-6, axis=-1)
    red = np.all(np.abs(pv.image - [1, 0, 0]) < 1e-6, axis=-1)
    assert grey.any() and red.any() and not inside[grey].any() and inside[red].all()


def test_checkpoint_sensors_entry_and_inference(tmp_path):
    cfg = ModelConfig(in_channels=6)
    assert ckpt.checkpoint_sensors(cfg, {"sensors": ["polarization"]}) == ("polarization",)
    assert ckpt.checkpoint_sensors(cfg, {}) == ("polarization",)  # no entry: inferred from in_channels
    assert ckpt.checkpoint_sensors(ModelConfig(in_channels=5), {}) == ("lidar",)
    assert ckpt.checkpoint_sensors(ModelConfig(in_channels=8), {"sensors": ["lidar", "polarization"]}) == (
        "polarization",
        "lidar",
    )
    assert ckpt.checkpoint_sensors(ModelConfig(), {}) == ()
    with pytest.raises(InputError, match="m.json: meta 'sensors' \\['lidar'\\] make 5 input channels.*in_channels 6"):
        ckpt.checkpoint_sensors(cfg, {"sensors": ["lidar"]}, "m.json")
    with pytest.raises(InputError, match="unknown sensors \\['sonar'\\]"):
        ckpt.checkpoint_sensors(cfg, {"sensors": ["sonar"]}, "m.json")
    with pytest.raises(InputError, match="in_channels 4 is no combination"):
        ckpt.checkpoint_sensors(ModelConfig(in_channels=4), {}, "m.json")
    # the shipped option says what its channels are, and the default is RGB
    assert ckpt.load_sensors(ckpt.POLARIZATION_CHECKPOINT) == ("polarization",)
    assert json.loads(ckpt.config_path(ckpt.POLARIZATION_CHECKPOINT).read_text())["meta"]["sensors"] == ["polarization"]
    assert ckpt.load_sensors(None) == ()


def test_shipped_polarization_checkpoint_reconstructs_with_dolp_aolp(obj_dir, tmp_path, capsys):
    """``polysense reconstruct`` with the shipped polarization checkpoint and two views' DoLP / AoLP files; the
    network reads the prepared channels (its output differs from the same images with the channels zeroed)."""
    _, files = dataset_format.read_cameras(obj_dir)
    imgs = [str(obj_dir / files[v]["rgb"]) for v in range(2)]
    pol = [_view_sensors(obj_dir, v) for v in range(2)]
    out = tmp_path / "out"
    argv = [*imgs, "-o", str(out), "--checkpoint", str(ckpt.POLARIZATION_CHECKPOINT), "--no-merge"]
    argv += ["--outputs", "gaussians", "cameras", "--dolp", *(str(s.dolp) for s in pol)]
    argv += ["--aolp", *(str(s.aolp_rad) for s in pol)]
    assert cli_main(argv) == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["sensors"] == ["polarization"] and report["counts"]["written_gaussians"] > 0
    assert report["sensor_inputs"][1]["aolp"] == str(pol[1].aolp_rad.resolve())
    cams = json.loads((out / "cameras.json").read_text())
    assert cams["views"][0]["files"]["dolp"] == str(pol[0].dolp.resolve())

    rec = Reconstructor(ReconstructConfig(checkpoint=ckpt.POLARIZATION_CHECKPOINT, merge=False, reference="first"))
    res = rec.reconstruct(imgs[:1], sensors=pol[:1])
    assert np.isfinite(res.gaussians.means.numpy()).all() and len(res.gaussians) > 0
    x = rec._network_input(rec.views)
    assert x.shape == (1, 1, 6, 64, 64) and x[0, 0, 3].abs().max() > 0.1
    with torch.inference_mode():
        zeroed = rec.model(torch.cat([x[:, :, :3], torch.zeros_like(x[:, :, 3:])], 2))
    assert (res.output.points_own - zeroed.points_own).abs().max() > 0


@pytest.fixture(scope="module")
def tiny_pol(tmp_path_factory):
    torch.manual_seed(0)
    model = ReconNet(dataclasses.replace(preset("tiny").model, in_channels=6))
    return ckpt.save_model(tmp_path_factory.mktemp("ck") / "pol.safetensors", model, {"sensors": ["polarization"]})


def test_sensor_checkpoint_without_its_inputs_is_an_error(obj_dir, tiny_pol, tmp_path, capsys):
    _, files = dataset_format.read_cameras(obj_dir)
    imgs = [obj_dir / files[v]["rgb"] for v in range(2)]
    with pytest.raises(
        ValueError, match=r"pol\.safetensors reads polarization channels \(in_channels 6\); missing: --dolp"
    ):
        Reconstructor(ReconstructConfig(checkpoint=tiny_pol)).reconstruct(imgs)
    with pytest.raises(ValueError, match=r"missing: --aolp for view 1 \("):  # one view given only its DoLP
        Reconstructor(ReconstructConfig(checkpoint=tiny_pol)).reconstruct(
            imgs, sensors=[_view_sensors(obj_dir, 0), ViewSensors(dolp=_view_sensors(obj_dir, 1).dolp)]
        )
    assert cli_main([*map(str, imgs), "-o", str(tmp_path / "o"), "--checkpoint", str(tiny_pol)]) == 2
    err = capsys.readouterr().err
    assert "pol.safetensors" in err and "--dolp" in err and "--aolp" in err
    # the LiDAR a polarization checkpoint does not read, and any sensor input to an RGB checkpoint
    with pytest.raises(ValueError, match="reads polarization channels only.*--lidar-depth for view 0"):
        Reconstructor(ReconstructConfig(checkpoint=tiny_pol)).reconstruct(
            imgs[:1], sensors=[dataclasses.replace(_view_sensors(obj_dir, 0), lidar_depth_z=np.ones((SIZE, SIZE)))]
        )
    rgb = Reconstructor(model=ReconNet(preset("tiny").model))
    with pytest.raises(ValueError, match="<in-memory model> is an RGB checkpoint.*--dolp for view 0"):
        rgb.reconstruct(imgs[:1], sensors=[_view_sensors(obj_dir, 0)])
    assert not rgb.views  # nothing was prepared


def test_sensor_file_count_mismatch_names_the_flag(obj_dir, tiny_pol, tmp_path, capsys):
    _, files = dataset_format.read_cameras(obj_dir)
    imgs = [str(obj_dir / files[v]["rgb"]) for v in range(2)]
    pol = _view_sensors(obj_dir, 0)
    argv = [*imgs, "-o", str(tmp_path / "o"), "--checkpoint", str(tiny_pol), "--dolp", str(pol.dolp)]
    assert cli_main([*argv, "--aolp", str(pol.aolp_rad), str(pol.aolp_rad)]) == 2
    assert "--dolp: 1 files for 2 images" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--lidar-depth: 3 files for 2 images"):
        view_sensors(2, lidar_depth=["a.exr"] * 3)
    assert view_sensors(2) is None
    with pytest.raises(ValueError, match="sensors: 1 entries for 2 images"):
        Reconstructor(ReconstructConfig(checkpoint=tiny_pol)).reconstruct(imgs, sensors=[pol])


def test_bad_sensor_files_are_named(obj_dir, tmp_path):
    _, files = dataset_format.read_cameras(obj_dir)
    rgb = obj_dir / files[0]["rgb"]
    good = _view_sensors(obj_dir, 0)
    garbage = tmp_path / "garbage_dolp.exr"
    garbage.write_bytes(b"v/1\x01 this is not an EXR")
    small = tmp_path / "small_aolp.exr"
    exr_io.write_exr(small, {"Y": np.zeros((10, 12), np.float32)})
    nan = tmp_path / "nan_dolp.exr"
    exr_io.write_exr(nan, {"Y": np.full((SIZE, SIZE), np.nan, np.float32)})
    negative = tmp_path / "negative_depth.exr"
    exr_io.write_exr(negative, {"Z": np.full((SIZE, SIZE), -1.0, np.float32)})
    cases = [
        (dataclasses.replace(good, dolp=tmp_path / "absent.exr"), r"absent\.exr: no such DoLP file"),
        (dataclasses.replace(good, dolp=garbage), r"garbage_dolp\.exr: not a readable EXR"),
        (
            dataclasses.replace(good, aolp_rad=small),
            rf"small_aolp\.exr: AoLP is 12x10 px, the image .*is {SIZE}x{SIZE}",
        ),
        (dataclasses.replace(good, dolp=nan), rf"nan_dolp\.exr: DoLP holds {SIZE * SIZE} NaN or infinite"),
        (dataclasses.replace(good, lidar_depth_z=negative), r"negative_depth\.exr: LiDAR depth holds .* negative"),
    ]
    for sensors, message in cases:
        with pytest.raises(InputError, match=message):
            prepare_view(rgb, 16, 0, sensors, ("polarization", "lidar"))
    with pytest.raises(ValueError, match="DoLP must be an \\[H, W\\] array"):
        sensor_channels(ViewSensors(np.zeros((2, 2, 2)), np.zeros((2, 2))), ("polarization",), prepare_view(rgb, 16))
