"""The orbit-pose network (model/orbit_pose.py) and its training (model/training/train_orbit_pose.py)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from polysense.core import frames
from polysense.core.errors import InputError
from polysense.model.orbit_pose import (
    OrbitAngles,
    OrbitPoseConfig,
    OrbitPoseNet,
    cam0_from_cam_from_orbit,
    circular_mode,
    circular_soft_labels,
    window_confidence,
    world_from_cam_orbit,
)
from polysense.model.training import train_orbit_pose as top
from tests.model.fake_dataset import write_fake_dataset


def test_world_from_cam_orbit_matches_the_look_at_reference():
    rng = np.random.default_rng(0)
    for _ in range(20):
        az, el, r = rng.uniform(-math.pi, math.pi), rng.uniform(-0.3, 0.8), rng.uniform(1.5, 2.2)
        ref = frames.look_at_world_from_cam_cv(frames.orbit_eye_world(r, el, az), np.zeros(3))
        got = world_from_cam_orbit(*(torch.tensor(x, dtype=torch.float64) for x in (az, el, r))).numpy()
        np.testing.assert_allclose(got, ref, atol=1e-12)
        np.testing.assert_allclose(frames.orbit_angles_from_eye_world(got[:3, 3]), [az, el, r], atol=1e-9)


def test_relative_cameras_do_not_depend_on_the_world_azimuth():
    """cam0_from_cam from (azimuth relative to view 0, elevation, radius) equals inv(W0) @ Wi of the absolute
    cameras, whatever the world's azimuth origin."""
    rng = np.random.default_rng(1)
    az = torch.tensor(rng.uniform(-math.pi, math.pi, (1, 5)))
    el = torch.tensor(rng.uniform(-0.2, 0.7, (1, 5)))
    r = torch.tensor(rng.uniform(1.5, 2.2, (1, 5)))
    w = world_from_cam_orbit(az, el, r)
    truth = torch.linalg.inv(w[:, :1]) @ w
    rel = torch.remainder(az - az[:, :1], 2 * math.pi)
    got = cam0_from_cam_from_orbit(OrbitAngles(rel, el, r, torch.ones_like(r)))
    torch.testing.assert_close(got, truth, atol=1e-10, rtol=0)


def test_pair_rotation_errors_match_the_evaluation_metric():
    from polysense.model.evaluation.metrics import camera_errors
    from polysense.model.orbit_pose import pair_rotation_errors_deg

    rng = np.random.default_rng(2)
    ang = torch.tensor(rng.uniform([-3, -0.2, 1.5], [3, 0.7, 2.2], (3, 5, 3)))
    noisy = ang + torch.tensor(rng.normal(0, 0.3, (3, 5, 3)))
    to_c0 = lambda a: (lambda w: torch.linalg.inv(w[:, :1]) @ w)(world_from_cam_orbit(a[..., 0], a[..., 1], a[..., 2]))  # noqa: E731
    pred, gt = to_c0(noisy), to_c0(ang)
    got = (pair_rotation_errors_deg(pred, gt) < 15).double().mean(1)
    want = [camera_errors(p.numpy(), g.numpy())["rra@15"] for p, g in zip(pred, gt)]
    np.testing.assert_allclose(got.numpy(), want)
    assert 0 < float(got.mean()) < 1  # the noise leaves some pairs within 15 degrees and some beyond


def test_soft_labels_decode_back_to_their_angle():
    cfg = OrbitPoseConfig()
    angles = torch.tensor([0.0, 0.3, 3.0, 6.1, 2 * math.pi - 0.05])
    prob = circular_soft_labels(angles, cfg.azimuth_centres_rad, math.radians(10))
    torch.testing.assert_close(prob.sum(-1), torch.ones(5))
    got = torch.remainder(circular_mode(prob, cfg.azimuth_centres_rad), 2 * math.pi)
    err = torch.remainder(got - angles + math.pi, 2 * math.pi) - math.pi
    assert err.abs().max() < math.radians(2)
    assert (window_confidence(prob) > 0.7).all()
    flat = torch.full((1, cfg.azimuth_bins), 1.0 / cfg.azimuth_bins)
    assert float(window_confidence(flat)) == pytest.approx(3 / cfg.azimuth_bins)


def test_local_correlation_matches_a_per_pixel_reference():
    from polysense.model.orbit_pose import local_correlation

    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(2, 3, 5, 6, generator=g), torch.randn(2, 3, 5, 6, generator=g)
    got = local_correlation(a, b, (1, 2))
    shifts = [(dy, dx) for dy in range(-1, 2) for dx in range(-2, 3)]
    want = torch.zeros_like(got)
    for n in range(2):
        for y in range(5):
            for x in range(6):
                for k, (dy, dx) in enumerate(shifts):
                    if 0 <= y + dy < 5 and 0 <= x + dx < 6:
                        want[n, k, y, x] = (a[n, :, y, x] * b[n, :, y + dy, x + dx]).sum()
    torch.testing.assert_close(got, want)


def test_local_correlation_matches_its_shift_and_multiply_twin_with_gradients():
    from polysense.model.orbit_pose import local_correlation, local_correlation_reference

    g = torch.Generator().manual_seed(1)
    for shape, radius in (((3, 8, 7, 9), (2, 3)), ((2, 4, 16, 16), (1, 4)), ((1, 5, 4, 4), (0, 6))):
        a = torch.randn(*shape, generator=g, requires_grad=True)
        b = torch.randn(*shape, generator=g, requires_grad=True)
        w = torch.randn(shape[0], (2 * radius[0] + 1) * (2 * radius[1] + 1), *shape[2:], generator=g)
        got, want = local_correlation(a, b, radius), local_correlation_reference(a, b, radius)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        grads = [
            torch.autograd.grad((f(a, b, radius) * w).sum(), (a, b))
            for f in (local_correlation, local_correlation_reference)
        ]
        for x, y in zip(*grads):
            torch.testing.assert_close(x, y, atol=1e-4, rtol=1e-4)


def test_synchronize_finds_the_exhaustive_optimum_and_recovers_consistent_readings():
    from polysense.model.orbit_pose import synchronize, synchronize_exhaustive

    g = torch.Generator().manual_seed(0)
    for v in (2, 3, 4):
        logp = torch.randn(v, v, 8, generator=g).log_softmax(-1)
        bins, cond = synchronize(logp)
        best = synchronize_exhaustive(logp)
        pairs = [(i, j) for i in range(v) for j in range(v) if i != j]
        total = [sum(float(logp[i, j, (a[j] - a[i]) % 8]) for i, j in pairs) for a in (bins, best)]
        assert total[0] == pytest.approx(total[1])  # the same optimum (ties aside)
        torch.testing.assert_close(cond.sum(-1), torch.ones(v, dtype=cond.dtype))
    truth = torch.tensor([0, 5, 2, 7, 3])  # consistent but noisy readings: every pair sees truth_j - truth_i
    noisy = torch.randn(5, 5, 8, generator=g) * 0.5
    for i in range(5):
        for j in range(5):
            noisy[i, j, (truth[j] - truth[i]) % 8] += 3.0
    noisy[0, 1] = torch.roll(noisy[0, 1], 3)  # one wrong direct reading of view 1
    bins, _ = synchronize(noisy.log_softmax(-1))
    assert bins.tolist() == truth.tolist()


def test_all_pair_logits_agree_with_the_reference_first_forward():
    torch.manual_seed(0)
    net = OrbitPoseNet().eval()
    rgb = torch.rand(1, 4, 3, 64, 64)
    with torch.no_grad():
        a, b = net(rgb), net.all_pair_logits(rgb, mirror_average=False)
    torch.testing.assert_close(b.azimuth_logits[0, 1:], a.azimuth_logits[0, 1:], atol=1e-5, rtol=0)
    torch.testing.assert_close(b.elevation_logits, a.elevation_logits)
    assert (b.azimuth_logits.diagonal(dim1=0, dim2=1) == 0).all()
    with torch.no_grad():  # the mirror-averaged reading of a set equals that of the mirrored set, negated
        m, mm = net.all_pair_logits(rgb), net.all_pair_logits(rgb.flip(-1))
    rev = torch.remainder(-torch.arange(net.cfg.azimuth_bins), net.cfg.azimuth_bins)
    torch.testing.assert_close(mm.azimuth_logits[..., rev], m.azimuth_logits, atol=1e-5, rtol=0)
    torch.testing.assert_close(mm.log_radius, m.log_radius, atol=1e-6, rtol=0)


def test_pair_head_is_equivariant_to_the_order_of_the_other_views():
    torch.manual_seed(0)
    net = OrbitPoseNet().eval()
    rgb = torch.rand(2, 4, 3, 64, 64)
    perm = torch.tensor([0, 3, 1, 2])
    with torch.no_grad():
        a, b = net(rgb), net(rgb[:, perm])
        one = net(rgb[:, :1])
    torch.testing.assert_close(b.azimuth_logits, a.azimuth_logits[:, perm], atol=1e-5, rtol=0)
    torch.testing.assert_close(b.elevation_logits, a.elevation_logits[:, perm], atol=1e-5, rtol=0)
    torch.testing.assert_close(one.elevation_logits, a.elevation_logits[:, :1], atol=1e-5, rtol=0)
    assert one.azimuth_logits.shape == (2, 1, net.cfg.azimuth_bins)


def test_mirrored_batches_negate_the_relative_azimuth():
    rng = np.random.default_rng(3)
    rgba = rng.integers(0, 255, (6, 4, 64, 64, 4), dtype=np.uint8)
    angles = np.stack([rng.uniform(-3, 3, (6, 4)), rng.uniform(0, 0.5, (6, 4)), rng.uniform(1.5, 2, (6, 4))], -1)
    plain, t_plain = top.make_batch(rgba, angles.astype(np.float32), None, 4)

    class FixedRng:  # the same order as `plain`, every object mirrored, a grey background
        def permutation(self, n):
            return np.arange(n)

        def uniform(self, lo=0.0, hi=1.0, size=None):
            return np.full(size, 0.5) if isinstance(size, tuple) else np.zeros(size)  # background, mirror draw

    mirrored, t_mirror = top.make_batch(rgba, angles.astype(np.float32), FixedRng(), 4)
    torch.testing.assert_close(mirrored, plain.flip(-1))
    d = torch.remainder(t_mirror[..., 0] + t_plain[..., 0] + math.pi, 2 * math.pi) - math.pi
    assert d.abs().max() < 1e-5
    torch.testing.assert_close(t_mirror[..., 1:], t_plain[..., 1:])


def test_combined_elevations_match_the_least_squares_twin_and_use_the_pair_readings():
    from polysense.model.orbit_pose import combine_elevations, combine_elevations_reference

    cfg = OrbitPoseConfig(elevation_delta_bins=20)
    g = torch.Generator().manual_seed(1)
    el, de = torch.randn(5, cfg.elevation_bins, generator=g) * 3, torch.randn(5, 5, 20, generator=g) * 3
    star = torch.zeros(5, 5, dtype=torch.bool)
    star[0, 1:] = True
    for pairs in (None, star):
        torch.testing.assert_close(
            combine_elevations(el, de, cfg, pairs), combine_elevations_reference(el, de, cfg, pairs).float()
        )
    # sharp, consistent pair readings of the true differences pull noisy per-view readings onto the truth
    truth = torch.deg2rad(torch.tensor([5.0, 20.0, -5.0, 30.0]))
    el_c, de_c = cfg.elevation_centres_rad, cfg.elevation_delta_centres_rad
    vague = torch.stack([-((el_c - t - 0.1 * (-1) ** k) ** 2) / (2 * 0.3**2) for k, t in enumerate(truth)])
    sharp = -((de_c - (truth[None, :] - truth[:, None])[..., None]) ** 2) / (2 * math.radians(2.0) ** 2)
    alone = (vague.softmax(-1) * el_c).sum(-1)
    both = combine_elevations(vague, sharp, cfg)
    spread = lambda e: float(((e - truth) - (e - truth).mean()).abs().max())  # noqa: E731
    assert spread(both) < 0.25 * spread(alone)  # the differences come from the pairs
    assert float((both - truth).mean().abs()) < 0.05  # the common level from the views' own readings


def test_the_elevation_difference_head_reads_pairs_and_survives_the_mirror_average():
    torch.manual_seed(0)
    net = OrbitPoseNet(OrbitPoseConfig(elevation_delta_bins=20)).eval()
    rgb = torch.rand(1, 4, 3, 64, 64)
    with torch.no_grad():
        a, b = net(rgb), net.all_pair_logits(rgb, mirror_average=False)
        m, mm = net.all_pair_logits(rgb), net.all_pair_logits(rgb.flip(-1))
    assert a.elevation_delta_logits.shape == (1, 4, 20)
    torch.testing.assert_close(b.elevation_delta_logits[0, 1:], a.elevation_delta_logits[0, 1:], atol=1e-5, rtol=0)
    torch.testing.assert_close(mm.elevation_delta_logits, m.elevation_delta_logits, atol=1e-5, rtol=0)  # kept
    from polysense.model.orbit_pose import decode, decode_synchronized

    assert decode(a, net.cfg).elevation_rad.shape == (1, 4)
    assert torch.isfinite(decode_synchronized(m, net.cfg).elevation_rad).all()
    assert OrbitPoseNet().elevation_delta is None  # the shipped layout has no such head


def test_pack_and_train_on_a_real_dataset_folder_then_resume(tmp_path):
    """Packing reads the generator's on-disk format (targets equal the cameras' angles); a short run lowers
    its loss, writes weights + optimizer state, and a restart with more steps resumes from them."""
    root = tmp_path / "ds"
    write_fake_dataset(root, views=4, size=32, splits=("train", "train", "val"))
    pack = top.pack_root(root, 64)
    assert pack["rgba"].shape == (3, 4, 64, 64, 4) and pack["rgba"].dtype == np.uint8
    from polysense.core import dataset_format

    first = sorted(p for p in root.iterdir() if (p / "cameras.json").is_file())[0]
    cams, _ = dataset_format.read_cameras(first)
    want = frames.orbit_angles_from_eye_world(np.asarray(cams[2].world_from_cam)[:3, 3])
    np.testing.assert_allclose(pack["angles"][0, 2], want, atol=1e-6)

    small = OrbitPoseConfig(channels=(8, 16), head_channels=16, hidden=32)
    cfg = top.OrbitPoseTrainConfig(
        data_roots=(str(root),), run_dir=str(tmp_path / "run"), steps=30, batch=2, views=4, lr=3e-3, warmup=1,
        val_every=30, ckpt_every=15, val_objects=3, threads=1, model=small,
    )  # fmt: skip
    assert pack["val"].sum() == 1  # the fixture's one "val" object
    summary = top.train(cfg)
    assert (tmp_path / "run" / "pack_ds_3_64.npz").is_file()  # the packed cache the restart reads
    curve = json.loads((tmp_path / "run" / "curve.json").read_text())
    assert [row["step"] for row in curve] == [15, 30]
    assert curve[-1]["azimuth"] + curve[-1]["elevation"] < curve[0]["azimuth"] + curve[0]["elevation"]
    assert "val_rra15" in summary and 0.0 <= summary["val_rra15"] <= 1.0
    resumed = top.train(dataclasses.replace(cfg, steps=45))
    assert resumed["step"] == 45
    # a second stage starts from those weights with a head they lack (a fresh optimizer, its own run folder)
    stage2 = dataclasses.replace(
        cfg, run_dir=str(tmp_path / "run2"), steps=15, init_from=str(tmp_path / "run" / "orbit_pose.safetensors"),
        model=dataclasses.replace(small, elevation_delta_bins=8),
    )  # fmt: skip
    assert "elevation_delta" in top.train(stage2)
    with pytest.raises(InputError, match="do not fit"):  # weights of another layout are refused, named
        top.train(dataclasses.replace(stage2, run_dir=str(tmp_path / "run3"), model=OrbitPoseConfig()))
    from polysense.model.evaluation import orbit_pose_eval

    ev = orbit_pose_eval.evaluate(
        orbit_pose_eval.OrbitPoseEvalConfig(
            dataset=str(root), checkpoint=str(tmp_path / "run" / "orbit_pose.safetensors"),
            out=str(tmp_path / "ev"), view_counts=(2, 4), threads=1,
        )
    )  # fmt: skip
    assert set(ev) == {"2", "4"} and ev["4"]["objects"] == 3
    # the constant answer (every view at the reference's pose) is far off the fixture's sampled cameras
    assert ev["4"]["constant_rra@15"] < 1.0 and 0.0 <= ev["4"]["rra@15"] <= 1.0
    assert 0.0 <= ev["4"]["views_within7"] <= 1.0
    assert "far views (> 90°) within 7°" in (tmp_path / "ev" / "orbit_pose_eval.md").read_text()


def test_placement_shares_count_the_far_views_apart():
    from polysense.model.evaluation.orbit_pose_eval import placement_shares

    # four views: two near the reference (both right), two on the far side (one right)
    within, far = placement_shares(np.array([2.0, 5.0, 30.0, 6.9]), np.array([20.0, 45.0, 120.0, 170.0]))
    assert within == 0.75 and far == 0.5
    assert placement_shares(np.array([8.0]), np.array([40.0])) == (0.0, None)  # no far view: None, not 0


def test_orbit_pose_checkpoints_that_do_not_fit_are_clear_errors(tmp_path):
    from polysense.core.errors import InputError
    from polysense.model.checkpoint import load_orbit_pose

    bad = tmp_path / "w.safetensors"
    bad.write_bytes(b"\x80\x04not a safetensors file")
    with pytest.raises(InputError, match="w.json"):
        load_orbit_pose(bad)
    bad.with_suffix(".json").write_text('{"orbit_pose_config": {"channels": [8, 16]}}')
    with pytest.raises(InputError, match="w.safetensors"):
        load_orbit_pose(bad)
    bad.with_suffix(".json").write_text('{"model_config": {}}')
    with pytest.raises(InputError, match="not an orbit-pose config"):
        load_orbit_pose(bad)


@pytest.fixture(scope="module")
def recon_setup(tmp_path_factory):
    from polysense.model import checkpoint as ckpt
    from polysense.model.network import ReconNet
    from polysense.model.training.train import preset

    root = write_fake_dataset(tmp_path_factory.mktemp("fake"), families=("box",), views=3, size=48)
    d = tmp_path_factory.mktemp("ck")
    torch.manual_seed(0)
    recon = ckpt.save_model(d / "tiny.safetensors", ReconNet(preset("tiny").model))
    pose = OrbitPoseNet(OrbitPoseConfig(channels=(8, 16), head_channels=16, hidden=32))
    ckpt.save_orbit_pose(d / "orbit.safetensors", pose)
    images = [str(root / "fake-box-000" / "rgb" / f"{i:04d}.png") for i in range(3)]
    return recon, d / "orbit.safetensors", images


def test_pose_free_cameras_come_from_the_orbit_pose_network(recon_setup):
    from polysense.model.orbit_pose import cam0_from_cam_from_orbit, decode_synchronized
    from polysense.model.reconstruction.config import ReconstructConfig
    from polysense.model.reconstruction.reconstruct import Reconstructor

    recon, orbit, images = recon_setup
    cfg = ReconstructConfig(checkpoint=recon, orbit_pose=orbit, reference="first")
    rec = Reconstructor(cfg)
    res = rec.reconstruct(images)
    assert [a["method"] for a in rec.alignment_info] == ["reference", "not placed", "not placed"]
    x = torch.from_numpy(np.stack([v.image for v in rec.views])).permute(0, 3, 1, 2)[None].float()
    x = torch.nn.functional.interpolate(x[0], size=(64, 64), mode="bilinear", antialias=True).clamp(0, 1)[None]
    with torch.no_grad():
        angles = decode_synchronized(rec.orbit_pose.all_pair_logits(x), rec.orbit_pose.cfg)
    want = cam0_from_cam_from_orbit(angles)[0].double().numpy()
    np.testing.assert_allclose(res.cam0_from_cam, want, atol=1e-5)
    assert set(res.gaussians.view_index.unique().tolist()) <= {-1, 0}  # only the reference view is placed


def test_without_an_orbit_pose_network_the_camera_head_gives_the_cameras(recon_setup, monkeypatch):
    from polysense.model import checkpoint as ckpt
    from polysense.model.reconstruction.config import ReconstructConfig
    from polysense.model.reconstruction.reconstruct import Reconstructor

    recon, _, images = recon_setup
    monkeypatch.setattr(ckpt, "ORBIT_POSE_CHECKPOINT", recon.with_name("absent.safetensors"))
    rec = Reconstructor(ReconstructConfig(checkpoint=recon, reference="first"))
    assert rec.orbit_pose is None
    res = rec.reconstruct(images)
    np.testing.assert_allclose(res.cam0_from_cam, res.output.cam0_from_cam[0].double().numpy(), atol=1e-6)
    assert all("azimuth_confidence" not in a for a in rec.alignment_info)
