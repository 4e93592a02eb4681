"""The two-view azimuth classifier (model/relative_azimuth.py), its training command (model/train_azimuth.py)
and its use in registration (view_alignment.lookat_search, Reconstructor(azimuth_checkpoint=...))."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from fake_dataset import write_fake_dataset
from test_silhouette import _K, _asymmetric_mesh, _view

from polysense.core import frames
from polysense.core.cameras import CameraConfig, sample_cameras
from polysense.model import relative_azimuth as ra
from polysense.model.reconstruction import silhouette as sil
from polysense.model.reconstruction import view_alignment as va

pytestmark = pytest.mark.usefixtures("one_torch_thread")
TINY = ra.AzimuthConfig(width=8, crop_px=16, source_px=32)


def _rot_err_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def _planted_logp(truth: np.ndarray, bins: int, rng, noise: float = 1.0) -> np.ndarray:
    """Pair log-probabilities peaked at the true differences, plus noise, as the classifier would give."""
    v = len(truth)
    logits = rng.normal(scale=noise, size=(v, v, bins))
    for i in range(v):
        for j in range(v):
            logits[i, j, (truth[j] - truth[i]) % bins] += 3.0
    logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    logp[np.arange(v), np.arange(v)] = 0.0
    return logp


@pytest.mark.parametrize("views,bins", [(2, 24), (3, 24), (4, 24), (4, 7)])
def test_synchronize_is_exact_up_to_four_views(views, bins, rng):
    logp = np.log(rng.dirichlet(np.ones(bins), size=(views, views)))
    fast, slow = ra.synchronize(logp), ra.synchronize_exhaustive(logp)
    assert fast[0] == 0 and slow[0] == 0
    assert ra.total_log_prob(logp, fast) == pytest.approx(ra.total_log_prob(logp, slow), abs=1e-9)


def test_synchronize_coordinate_ascent_finds_the_optimum(rng):
    bins = 6
    for trial in range(5):
        truth = np.concatenate([[0], rng.integers(0, bins, 4)])
        logp = _planted_logp(truth, bins, rng)
        fast, slow = ra.synchronize(logp, np.random.default_rng(trial)), ra.synchronize_exhaustive(logp)
        assert ra.total_log_prob(logp, fast) == pytest.approx(ra.total_log_prob(logp, slow))
    # a pure-noise problem: the ascent's best is still at least its direct reading
    logp = np.log(rng.dirichlet(np.ones(bins), size=(6, 6)))
    a = ra.synchronize(logp)
    direct = logp[0].argmax(1)
    direct[0] = 0
    assert ra.total_log_prob(logp, a) >= ra.total_log_prob(logp, direct)


def test_synchronization_corrects_a_wrong_direct_reading(rng):
    """View 2's pair with view 0 says the wrong bin; its pairs with views 1 and 3 outvote it."""
    bins, truth = 24, np.array([0, 5, 11, 17])
    logp = _planted_logp(truth, bins, rng, noise=0.1)
    logp[0, 2] = np.log(np.full(bins, 0.2 / (bins - 1)))
    logp[0, 2, 3] = np.log(0.8)
    assert logp[0, 2].argmax() != truth[2]
    np.testing.assert_array_equal(ra.synchronize(logp), truth)


def test_orbit_angles_invert_orbit_eye(rng):
    for _ in range(20):
        r, el, az = rng.uniform(0.5, 3), rng.uniform(-1.4, 1.4), rng.uniform(-np.pi, np.pi)
        got = frames.orbit_angles_from_eye_world(frames.orbit_eye_world(r, el, az))
        np.testing.assert_allclose(got, (az, el, r), atol=1e-9)


def test_rotation_hypotheses_contain_the_generators_relative_rotation(rng):
    cams = sample_cameras(CameraConfig(views=6, width=32, height=32), rng)
    angles = [frames.orbit_angles_from_eye_world(c.world_from_cam[:3, 3]) for c in cams]
    for k in range(1, len(cams)):
        true_R = (frames.invert_rigid(cams[0].world_from_cam) @ cams[k].world_from_cam)[:3, :3]
        daz = np.mod(angles[k][0] - angles[0][0], 2 * np.pi)
        b = int(np.round(daz / (2 * np.pi) * 24)) % 24
        hyp = ra.rotation_hypotheses(np.array([b]), angles[0][1], angles[k][1])
        assert len(hyp) == 27
        assert min(_rot_err_deg(R, true_R) for R in hyp) < 3.0  # the bin's 5-deg grid, exact elevations
        far = ra.rotation_hypotheses(np.array([(b + 12) % 24]), angles[0][1], angles[k][1])
        assert min(_rot_err_deg(R, true_R) for R in far) > 100.0


def test_inside_silhouette_many_matches_one_pose_at_a_time(rng):
    fg = rng.random((32, 32)) > 0.4
    pts = rng.normal(size=(200, 3)) * [0.6, 0.6, 0.8] + [0, 0, 0.5]
    poses = np.stack(
        [frames.look_at_world_from_cam_cv(rng.normal(size=3) * 0.3 + [0, 0, -1.5], [0, 0, 0.3]) for _ in range(5)]
    )
    many = sil.inside_silhouette_many(pts, np.linalg.inv(poses), _K(), fg)
    for p, T in enumerate(poses):
        np.testing.assert_array_equal(many[p], sil.inside_silhouette_reference(pts, T, _K(), fg))


def test_lookat_search_places_a_view_from_its_rotation(rng):
    mesh = _asymmetric_mesh()
    (c0, p0, f0), (c1, p1, f1) = _view(mesh, 0.0), _view(mesh, 160.0, elevation_deg=5.0)
    T_true = c0.cam_from_world @ c1.world_from_cam
    completion = frames.transform_points(c0.cam_from_world, mesh.sample(300, seed=2))
    completion += rng.normal(scale=0.02, size=completion.shape)
    wrong = [
        frames.invert_rigid(c0.world_from_cam)[:3, :3] @ _view(mesh, az, 5.0)[0].world_from_cam[:3, :3]
        for az in (40.0, 100.0, 250.0)
    ]
    poses, info = va.align_views(
        np.stack([p0, p1]),
        np.stack([f0, f1]).astype(float),
        np.repeat(np.eye(4)[None], 2, 0),
        completion,
        rng=rng,
        K_px=np.stack([_K(), _K()]),
        rotation_hypotheses=[[], wrong[:2] + [T_true[:3, :3]] + wrong[2:]],
    )
    assert info[1]["method"].startswith("azimuth classifier")
    assert _rot_err_deg(poses[1][:3, :3], T_true[:3, :3]) < 1e-6
    assert np.linalg.norm(poses[1][:3, 3] - T_true[:3, 3]) < 0.15, (poses[1][:3, 3], T_true[:3, 3])


def test_pair_log_probs_are_normalized_and_swap_symmetric(rng):
    torch.manual_seed(0)
    model = ra.AzimuthPairNet(TINY).eval()
    rgb = torch.full((3, 3, 32, 32), 0.5)
    rgb[:, :, 8:24, 10:20] = torch.from_numpy(rng.uniform(size=(3, 3, 16, 10))).float()
    logp, sin_el = ra.pair_log_probs(model, rgb)
    assert logp.shape == (3, 3, TINY.bins) and sin_el.shape == (3, 3, 2)
    off = ~np.eye(3, dtype=bool)
    # an average of log-softmaxes: its exp sums to at most 1 (Jensen), and is finite
    assert np.isfinite(logp).all() and (np.exp(logp[off]).sum(-1) <= 1 + 1e-6).all()
    neg = (-np.arange(TINY.bins)) % TINY.bins
    np.testing.assert_allclose(logp[1, 0], logp[0, 1][neg], atol=1e-5)  # swapping a pair negates the difference
    np.testing.assert_allclose(sin_el[1, 0], sin_el[0, 1][::-1], atol=1e-6)
    assert len(ra.view_elevations(sin_el)) == 3
    hyp = ra.view_hypotheses(logp, sin_el, top_bins=2)
    assert hyp[0] == [] and all(len(h) == 2 * 27 for h in hyp[1:])


def test_foreground_box_of_background_difference():
    rgb = torch.full((1, 3, 32, 32), 0.5)
    rgb[0, :, 4:12, 20:30] = 0.9
    box = ra.foreground_boxes(rgb, TINY)[0]
    np.testing.assert_allclose(box, [(20 + 30) / 32 - 1, (4 + 12) / 32 - 1, 10 / 32], atol=1e-6)
    np.testing.assert_array_equal(ra.foreground_box(np.zeros((8, 8), bool)), [0, 0, 1])


def test_save_load_round_trip_and_bad_files(tmp_path):
    torch.manual_seed(0)
    model = ra.AzimuthPairNet(TINY).eval()
    path = ra.save_azimuth_model(tmp_path / "az.safetensors", model, {"note": "test"})
    back = ra.load_azimuth_model(path)
    assert back.cfg == TINY
    x = torch.rand(2, 6, 16, 16) - 0.5
    with torch.no_grad():
        for a, b in zip(model(x), back(x)):
            assert torch.equal(a, b)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    (tmp_path / "bad.json").write_text(json.dumps({"azimuth_config": {}}))
    with pytest.raises(ValueError, match="bad.safetensors"):
        ra.load_azimuth_model(bad)
    with pytest.raises(ValueError, match="nothing.json"):
        ra.load_azimuth_model(tmp_path / "nothing.safetensors")
    other = tmp_path / "other.safetensors"  # weights of a different width under a config that does not fit
    ra.save_azimuth_model(other, ra.AzimuthPairNet(ra.AzimuthConfig(width=16, crop_px=16, source_px=32)))
    (tmp_path / "other.json").write_text(json.dumps({"azimuth_config": {"width": 8}}))
    with pytest.raises(ValueError, match="other.safetensors"):
        ra.load_azimuth_model(other)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """train-azimuth on three ray-cast boxes (train split; spheres and cylinders would look the same from every
    azimuth), validated on another box. Without augmentation, so that 15 epochs of 90 pairs must fit."""
    from polysense.model.train_azimuth import TrainAzimuthConfig, train_azimuth

    root = write_fake_dataset(
        tmp_path_factory.mktemp("az_train"), families=("box",) * 3, views=6, size=32, splits=("train",) * 3
    )
    val = write_fake_dataset(tmp_path_factory.mktemp("az_val"), families=("box",), views=4, size=32, seed=1)
    cfg = TrainAzimuthConfig(
        data_roots=(root,),
        val_root=val,
        out=tmp_path_factory.mktemp("az") / "az.safetensors",
        epochs=15,
        batch_size=8,
        lr=3e-3,
        max_views=6,
        threads=1,
        augment=False,
        model=ra.AzimuthConfig(width=16, crop_px=32, source_px=32),
    )
    return cfg, train_azimuth(cfg)


def test_train_azimuth_fits_and_writes_a_loadable_checkpoint(trained):
    cfg, summary = trained
    hist = summary["history"]
    assert summary["objects"] == 3 and summary["pairs"] == 3 * 6 * 5
    assert len(hist) == cfg.epochs and all(np.isfinite(h["loss"]) for h in hist)
    assert hist[-1]["loss"] < 0.9 * hist[0]["loss"], [h["loss"] for h in hist]
    assert hist[-1]["val"]["pairs"] == 12 and 0.0 <= hist[-1]["val"]["within1"] <= 1.0
    meta = json.loads(cfg.out.with_suffix(".json").read_text())
    assert meta["azimuth_config"]["width"] == 16 and meta["meta"]["history"][-1]["epoch"] == cfg.epochs
    assert ra.load_azimuth_model(cfg.out).cfg == cfg.model


def test_train_azimuth_names_an_empty_root(tmp_path):
    from polysense.model.train_azimuth import TrainAzimuthConfig, train_azimuth

    with pytest.raises(ValueError, match="no object folders"):
        train_azimuth(TrainAzimuthConfig(data_roots=(tmp_path,), val_root=None, model=TINY))


def test_reconstruct_with_the_azimuth_classifier(trained, tmp_path):
    """The shipped reconstruction checkpoint (a random one predicts no foreground to register) with the
    classifier trained above: views 1 and 2 are placed by the look-at search over its hypotheses."""
    from polysense.model.reconstruction.reconstruct import Reconstructor

    cfg, _ = trained
    root = cfg.data_roots[0]
    images = sorted((next(p for p in root.iterdir() if p.is_dir()) / "rgb").glob("*.png"))[:3]
    rec = Reconstructor(azimuth_checkpoint=cfg.out)
    res = rec.reconstruct([str(p) for p in images])
    assert "azimuth" in res.timings_s
    assert np.isfinite(res.output.cam0_from_cam.numpy()).all()
    assert [r["method"] for r in rec.alignment_info] == ["reference"] + [
        "azimuth classifier + look-at distance search"
    ] * 2


def test_reconstruct_cli_names_a_bad_azimuth_checkpoint(trained, tmp_path, capsys):
    from polysense.model.reconstruction.reconstruct import cli_main

    cfg, _ = trained
    img = sorted((next(p for p in cfg.data_roots[0].iterdir() if p.is_dir()) / "rgb").glob("*.png"))[0]
    rc = cli_main(
        [str(img), "-o", str(tmp_path / "out"), "--azimuth-checkpoint", str(tmp_path / "missing.safetensors")]
    )
    assert rc == 2
    assert "missing.json" in capsys.readouterr().err
