"""Inference end to end: the reconstruct CLI on the fake dataset's images."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from fake_dataset import write_fake_dataset
from PIL import Image

from polysense.cli.reconstruct import cli_main
from polysense.model import checkpoint as ckpt
from polysense.model.network import ReconNet
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstruct import Reconstructor, prepare_view, reconstruct_files
from polysense.model.training.train import preset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = write_fake_dataset(tmp_path_factory.mktemp("fake"), families=("box",), views=3, size=48)
    torch.manual_seed(0)
    model = ReconNet(preset("tiny").model)
    path = ckpt.save_model(tmp_path_factory.mktemp("ck") / "tiny.safetensors", model)
    return root, path


def test_cli_writes_valid_ply_cameras_report(setup, tmp_path, capsys):
    from plyfile import PlyData

    root, path = setup
    imgs = [str(root / "fake-box-000" / "rgb" / f"{i:04d}.png") for i in range(3)]
    rc = cli_main([*imgs, "-o", str(tmp_path / "out"), "--checkpoint", str(path), "--progress-jsonl", "--no-merge"])
    assert rc == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert all("stage" in x and 0.0 <= x["progress"] <= 1.0 for x in lines[:-1])
    assert lines[-1]["done"] is True and "gaussians" in lines[-1]["outputs"]
    v = PlyData.read(str(tmp_path / "out" / "gaussians.ply"))["vertex"]
    names = v.data.dtype.names
    for n in ("x", "y", "z", "f_dc_0", "opacity", "scale_0", "rot_0", "rot_3"):
        assert n in names
    arr = np.stack([v[n] for n in names], -1)
    assert len(arr) > 0 and np.isfinite(arr).all()
    q = np.stack([v[f"rot_{i}"] for i in range(4)], -1)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    op = 1 / (1 + np.exp(-v["opacity"]))
    assert ((op > 0) & (op < 1)).all()
    cams = json.loads((tmp_path / "out" / "cameras.json").read_text())
    assert len(cams["views"]) == 3
    ref = cams["reference_view"]  # the output frame is the consensus reference's camera
    assert ref in (0, 1, 2) and cams["views"][ref]["files"]["rgb"].endswith(f"{ref:04d}.png")
    np.testing.assert_allclose(cams["views"][ref]["world_from_cam"], np.eye(4), atol=1e-6)
    assert cams["views"][1]["width"] == 48
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["views"] == 3 and report["merged"] is False and report["peak_memory_mb"] > 0
    assert {"network", "load_images", "write_gaussians", "reference_view"} <= set(report["timings_s"])
    assert report["reference_view"] == ref == report["reference"]["reference_view"]
    assert len(report["reference"]["mean_shape_distance"]) == 3 and sorted(a["view"] for a in report["alignment"]) == [
        0,
        1,
        2,
    ]


def test_consensus_reference_equals_that_view_given_first(setup, monkeypatch):
    """Bookkeeping of the reference choice (forced to input 2 here): the result equals a reconstruction with that
    image passed first and ``reference="first"``, with every per-view field back in input order."""
    from polysense.model.reconstruction import reference_view as rv

    root, path = setup
    imgs = [root / "fake-box-000" / "rgb" / f"{i:04d}.png" for i in range(3)]
    monkeypatch.setattr(rv, "choose_reference", lambda D, fg, mirror=None: 2)
    res = Reconstructor(ReconstructConfig(checkpoint=path)).reconstruct(imgs)
    first = Reconstructor(ReconstructConfig(checkpoint=path, reference="first")).reconstruct(
        [imgs[2], imgs[0], imgs[1]]
    )
    assert res.reference_view == 2 and first.reference_view == 0 and list(res.input_order) == [2, 0, 1]
    torch.testing.assert_close(res.gaussians.means, first.gaussians.means, atol=0, rtol=0)
    pos = {2: 0, 0: 1, 1: 2}  # input index -> row of `first`
    for i in range(3):
        np.testing.assert_array_equal(res.cam0_from_cam[i], first.cam0_from_cam[pos[i]])
        np.testing.assert_array_equal(res.depth_z[i], first.depth_z[pos[i]])
        np.testing.assert_array_equal(res.colors_rgb[i], first.colors_rgb[pos[i]])
        assert res.cameras[i].width == first.cameras[pos[i]].width
    np.testing.assert_allclose(res.cam0_from_cam[2], np.eye(4), atol=1e-6)
    vi_res, vi_first = res.pixel_gaussians.view_index, first.pixel_gaussians.view_index
    lut = torch.tensor([2, 0, 1])  # row of `first` -> input index
    assert torch.equal(vi_res, torch.where(vi_first >= 0, lut[vi_first.clamp_min(0)], vi_first))


def test_consensus_reference_does_not_depend_on_the_input_order(setup):
    root, path = setup
    imgs = [root / "fake-box-000" / "rgb" / f"{i:04d}.png" for i in range(3)]
    model, _ = ckpt.load_model(path)
    with torch.no_grad():  # an untrained network predicts no foreground: make every pixel foreground
        model.pixel_out.bias[7] = 3.0
    a = Reconstructor(model=model).reconstruct(imgs)
    b = Reconstructor(model=model).reconstruct(imgs[::-1])
    assert imgs[a.reference_view] == imgs[::-1][b.reference_view]


def test_max_gaussians_and_merge(setup, tmp_path):
    root, path = setup
    imgs = [root / "fake-box-000" / "rgb" / f"{i:04d}.png" for i in range(2)]
    out = reconstruct_files(
        imgs, tmp_path / "o", ReconstructConfig(checkpoint=path, outputs=("gaussians",), max_gaussians=100)
    )
    report = json.loads(open(out["report"]).read())
    assert report["counts"]["written_gaussians"] <= 100


def test_corrupt_image_is_named(setup, tmp_path, capsys):
    _, path = setup
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n...")
    rc = cli_main([str(bad), "-o", str(tmp_path / "o"), "--checkpoint", str(path)])
    assert rc == 2 and "broken.png" in capsys.readouterr().err


def test_any_size_and_mode_inputs_and_K_mapping(setup, tmp_path):
    _, path = setup
    Image.fromarray(np.full((30, 50), 128, np.uint8), "L").save(tmp_path / "g.png")
    Image.fromarray(np.zeros((70, 20, 3), np.uint8)).save(tmp_path / "b.jpg")
    rec = Reconstructor(ReconstructConfig(checkpoint=path))
    res = rec.reconstruct([tmp_path / "g.png", tmp_path / "b.jpg"])
    assert [(c.width, c.height) for c in res.cameras] == [(50, 30), (20, 70)]
    # the principal point lands at the original image centre (padding undone)
    np.testing.assert_allclose(res.cameras[0].K_px[:2, 2], [25.0, 15.0], atol=1e-6)
    np.testing.assert_allclose(res.cameras[1].K_px[:2, 2], [10.0, 35.0], atol=1e-6)
    assert np.isfinite(res.depth_z).all() and res.depth_z.shape == (2, 32, 32)
    # adding a view reruns on all three
    res3 = rec.add_views([tmp_path / "g.png"])
    assert len(res3.cameras) == 3
    pv = prepare_view(np.ones((10, 10, 4), np.float32), 32)
    assert pv.image.shape == (32, 32, 3)


def test_in_memory_model_matches_checkpoint(setup):
    root, path = setup
    m, _ = ckpt.load_model(path)
    img = [root / "fake-box-000" / "rgb" / "0000.png"]
    a = Reconstructor(ReconstructConfig(checkpoint=path, merge=False)).reconstruct(img)
    b = Reconstructor(ReconstructConfig(merge=False), model=m).reconstruct(img)
    assert torch.equal(a.pixel_gaussians.means, b.pixel_gaussians.means)
    assert dataclasses.is_dataclass(a)


def test_add_views_one_at_a_time_matches_all_at_once(setup):
    """The network attends over all views jointly, so add_views reruns it on every view so far: the result
    after adding k views one by one equals reconstructing the k views at once (tolerance: float round-off)."""
    root, path = setup
    imgs = [root / "fake-box-000" / "rgb" / f"{i:04d}.png" for i in range(3)]
    inc = Reconstructor(ReconstructConfig(checkpoint=path))
    inc.reconstruct(imgs[:1])
    for img in imgs[1:]:
        res_inc = inc.add_views([img])
    res_all = Reconstructor(ReconstructConfig(checkpoint=path)).reconstruct(imgs)
    assert len(res_inc.gaussians) == len(res_all.gaussians)
    torch.testing.assert_close(res_inc.gaussians.means, res_all.gaussians.means, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(res_inc.cam0_from_cam, res_all.cam0_from_cam, atol=1e-5)


def test_same_image_twice_costs_no_more_gaussians(setup):
    """A repeated image: the output is the reference view and the queries (the other view is not placed), so
    the count is that of one image (the economy check: the same image twice gives at most 1.05x)."""
    root, path = setup
    img = root / "fake-box-000" / "rgb" / "0000.png"
    model, _ = ckpt.load_model(path)
    with torch.no_grad():  # an untrained network predicts no foreground: make every pixel foreground
        model.pixel_out.bias[7] = 3.0
    rec = Reconstructor(model=model)
    once, twice = rec.reconstruct([img]), rec.reconstruct([img, img])
    assert twice.view_trusted.tolist().count(True) == 1
    assert len(twice.gaussians) <= 1.05 * len(once.gaussians)


def test_report_lists_alignment_and_views_left_out(setup, tmp_path):
    root, path = setup
    imgs = [root / "fake-box-000" / "rgb" / f"{i:04d}.png" for i in range(3)]
    reconstruct_files(imgs, tmp_path, ReconstructConfig(checkpoint=path, outputs=("gaussians",)))
    report = json.loads((tmp_path / "report.json").read_text())
    assert [a["view"] for a in report["alignment"]] == [0, 1, 2]
    assert all(0 <= v < 3 for v in report["views_left_out"])
    assert {"carve", "merge", "reference_view", "network"} <= set(report["timings_s"])
    placed = [a["method"] for a in report["alignment"]]
    assert sorted(placed) == ["not placed", "not placed", "reference"]
    assert sorted(report["views_left_out"]) == [a["view"] for a in report["alignment"] if a["method"] == "not placed"]
    reconstruct_files(imgs, tmp_path / "c", ReconstructConfig(checkpoint=path, outputs=("cameras",)))
    cams = json.loads((tmp_path / "c" / "cameras.json").read_text())
    assert cams["placed_views"] == [cams["reference_view"]] and len(cams["views"]) == 3


def test_known_poses_replace_registration(setup, tmp_path, capsys):
    """--poses: the file's poses (relative to view 0) are the written cameras; the scale is reported."""
    from polysense.core import dataset_format
    from polysense.model.reconstruction import known_poses

    root, path = setup
    obj = root / "fake-box-000"
    imgs = [str(obj / "rgb" / f"{i:04d}.png") for i in (2, 0, 1)]
    rc = cli_main(
        [
            *imgs,
            "-o",
            str(tmp_path / "out"),
            "--checkpoint",
            str(path),
            "--outputs",
            "gaussians",
            "cameras",
            "--poses",
            str(obj / "cameras.json"),
            "--pose-scale",
            "1",
        ]
    )
    assert rc == 0
    cams, _ = dataset_format.read_cameras(obj)
    want = known_poses.relative_poses(np.stack([cams[i].world_from_cam for i in (2, 0, 1)]))
    got = json.loads((tmp_path / "out" / "cameras.json").read_text())
    np.testing.assert_allclose([v["world_from_cam"] for v in got["views"]], want, atol=1e-5)
    assert "given poses" in got["world"]
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["poses"]["pose_scale"] == 1.0 and "hull_fusion" in report["timings_s"]
    assert [a["method"] for a in report["alignment"]] == ["given"] * 3
    np.testing.assert_allclose(report["poses"]["world_from_cam0"], cams[2].world_from_cam, atol=1e-9)
    # fitted scale: positive and finite (the tiny untrained model predicts no useful silhouettes)
    cams, files = dataset_format.read_cameras(obj)  # the same poses as nerfstudio transforms.json
    ns = dataset_format.transforms_json(cams, {i: {"rgb": str(obj / f["rgb"])} for i, f in enumerate(files)})
    dataset_format.write_json_atomic(tmp_path / "transforms.json", ns)
    reconstruct_files(
        imgs,
        tmp_path / "auto",
        ReconstructConfig(
            checkpoint=path, outputs=("gaussians",), poses=tmp_path / "transforms.json", pose_scale="auto"
        ),
    )
    s = json.loads((tmp_path / "auto" / "report.json").read_text())["poses"]["pose_scale"]
    assert np.isfinite(s) and s > 0
    capsys.readouterr()
    assert (
        cli_main([*imgs, "-o", str(tmp_path / "bad"), "--checkpoint", str(path), "--poses", str(obj / "meta.json")])
        == 2
    )
    assert "meta.json: neither a polysense cameras.json" in capsys.readouterr().err
    assert (
        cli_main([*imgs, "-o", str(tmp_path / "bad"), "--poses", str(obj / "cameras.json"), "--pose-scale", "-1"]) == 2
    )
    assert "pose_scale must be 'auto' or a positive number" in capsys.readouterr().err


def test_mesh_fuses_only_the_placed_views(setup, monkeypatch):
    """Pose-free: the mesh's TSDF takes the reference view's depth alone; given poses: every view. Checked on
    the arrays handed to ``extract_mesh``."""
    from polysense.core import dataset_format
    from polysense.model.reconstruction import known_poses, mesh_extract
    from polysense.model.reconstruction.reconstruct import result_mesh

    root, path = setup
    obj = root / "fake-box-000"
    imgs = [obj / "rgb" / f"{i:04d}.png" for i in range(3)]
    model, _ = ckpt.load_model(path)
    with torch.no_grad():  # every pixel foreground, so that each view has a surface
        model.pixel_out.bias[7] = 3.0
    seen = []
    monkeypatch.setattr(
        mesh_extract,
        "extract_mesh",
        lambda depth, K, T, fg, rgb, cfg=None, completion=None: seen.append(depth) or len(depth),
    )
    res = Reconstructor(model=model).reconstruct(imgs)
    assert not res.poses_given and res.mesh_views().sum() == 1 and res.mesh_views()[res.reference_view]
    assert result_mesh(res) == 1
    np.testing.assert_array_equal(seen[-1][0], res.depth_z[res.reference_view])
    cams, _ = dataset_format.read_cameras(obj)
    given = Reconstructor(model=model).reconstruct(
        imgs, cam0_from_cam=known_poses.relative_poses(np.stack([c.world_from_cam for c in cams]))
    )
    assert given.poses_given and result_mesh(given) == 3
    one = Reconstructor(model=model).reconstruct(imgs[:1])
    assert result_mesh(one) == 1


def test_given_intrinsics_come_back_as_the_cameras_and_need_given_poses(setup):
    """Known cameras: the intrinsics given in each image's pixels are the Result's cameras (the round trip through
    the network's padded, resized grid), a crop's K moves the fused points; K without poses is refused."""
    from polysense.core import dataset_format
    from polysense.model.reconstruction import known_poses

    root, path = setup
    obj = root / "fake-box-000"
    imgs = [obj / "rgb" / f"{i:04d}.png" for i in range(3)]
    model, _ = ckpt.load_model(path)
    cams, _ = dataset_format.read_cameras(obj)
    T = known_poses.relative_poses(np.stack([c.world_from_cam for c in cams]))
    K = np.stack([c.K_px for c in cams]).copy()
    K[:, 0, 0] *= 1.3
    K[:, 1, 1] *= 1.3
    K[1, 0, 2] += 3.0
    rec = Reconstructor(model=model, config=ReconstructConfig(merge=False))
    res = rec.reconstruct(imgs, cam0_from_cam=T, K_px=K)
    for k, cam in enumerate(res.cameras):
        np.testing.assert_allclose(cam.K_px, K[k], atol=1e-9)
    plain = rec.reconstruct(imgs, cam0_from_cam=T)
    assert not np.allclose(plain.cameras[1].K_px, K[1])
    assert not torch.allclose(res.pixel_gaussians.means, plain.pixel_gaussians.means)
    with pytest.raises(ValueError, match="needs cam0_from_cam"):
        rec.reconstruct(imgs, K_px=K)
    with pytest.raises(ValueError, match="K_px must be finite"):
        rec.reconstruct(imgs, cam0_from_cam=T, K_px=K[:2])


def test_masks_that_carve_everything_away_leave_the_reference_view_not_nothing(setup):
    """Known poses with predicted masks that miss each other (each view's foreground a different corner): hull
    fusion keeps no Gaussian, and the output falls back to the reference view's geometry, the other views marked
    unplaced."""
    from polysense.core import dataset_format
    from polysense.model.reconstruction import known_poses

    root, path = setup
    obj = root / "fake-box-000"
    imgs = [obj / "rgb" / f"{i:04d}.png" for i in range(3)]
    model, _ = ckpt.load_model(path)
    network = model.forward

    def wrong_mask(x):
        out = network(x)
        fg = torch.full_like(out.fg_logit, -10.0)
        fg[:, 0, 2:6, 2:6] = fg[:, 1, 2:6, -6:-2] = fg[:, 2, -6:-2, 2:6] = 10.0  # 16 pixels each: enough to vote
        return dataclasses.replace(out, fg_logit=fg)

    model.forward = wrong_mask
    cams, _ = dataset_format.read_cameras(obj)
    T = known_poses.relative_poses(np.stack([c.world_from_cam for c in cams]))
    res = Reconstructor(model=model).reconstruct(imgs, cam0_from_cam=T)
    assert len(res.gaussians) > 0
    assert res.view_trusted.tolist() == [True, False, False]
    assert (res.gaussians.view_index <= 0).all()  # the reference view's Gaussians and the queries only


def test_hull_fill_adds_hull_surface_only_with_given_poses(setup):
    """Given poses: the visual hull's surface away from the fused Gaussians gets fill Gaussians (view_index -1 at
    the fill's opacity, every one inside each view's predicted silhouette); pose-free or disabled: none."""
    from polysense.core import dataset_format, frames
    from polysense.model.reconstruction import known_poses
    from polysense.model.reconstruction.hull_fill import HullFillConfig
    from polysense.model.reconstruction.silhouette import inside_silhouette_many

    root, path = setup
    obj = root / "fake-box-000"
    imgs = [obj / "rgb" / f"{i:04d}.png" for i in range(3)]
    model, _ = ckpt.load_model(path)
    with torch.no_grad():  # every pixel foreground, so that each view votes ...
        model.pixel_out.bias[7] = 3.0
    network = model.forward

    def framed_object(x):  # ... but the frame's edge, so that the hull is bounded (the object is in frame)
        out = network(x)
        fg = out.fg_logit.clone()
        fg[..., :2, :] = fg[..., -2:, :] = fg[..., :, :2] = fg[..., :, -2:] = -10.0
        return dataclasses.replace(out, fg_logit=fg)

    model.forward = framed_object
    cams, _ = dataset_format.read_cameras(obj)
    T = known_poses.relative_poses(np.stack([c.world_from_cam for c in cams]))
    cfg = ReconstructConfig(merge=False, hull_fill=HullFillConfig(max_gap_voxels=1e9))

    def fill_of(res):
        g = res.gaussians
        return g.means[(g.view_index == -1) & torch.isclose(g.opacities, torch.tensor(0.9))].double().numpy()

    given = Reconstructor(model=model, config=cfg).reconstruct(imgs, cam0_from_cam=T)
    fill = fill_of(given)
    assert len(fill) > 0 and "hull_fill" in given.timings_s
    cam_from_cam0 = np.stack([frames.invert_rigid(t) for t in given.cam0_from_cam])
    for k in range(len(T)):  # where a fill point lands in a view's frame, it lands on that view's silhouette
        p = frames.transform_points(cam_from_cam0[k], fill)
        uv = frames.project_points_cv(p, given.K_model_px[k])
        s = given.fg_prob.shape[-1]
        framed = (p[:, 2] > 0) & (uv >= 0).all(1) & (uv < s).all(1)
        on = inside_silhouette_many(fill, cam_from_cam0[k : k + 1], given.K_model_px[k], given.fg_prob[k] > 0.5)[0]
        assert framed.any() and on[framed].all()
    off = Reconstructor(model=model, config=dataclasses.replace(cfg, hull_fill=HullFillConfig(enabled=False)))
    assert len(fill_of(off.reconstruct(imgs, cam0_from_cam=T))) == 0
    assert len(fill_of(Reconstructor(model=model, config=cfg).reconstruct(imgs))) == 0
