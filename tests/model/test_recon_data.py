"""Data loading: targets in view 0's frame agree with the GT geometry; split; collate; image resizing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fake_dataset import write_fake_dataset

from polysense.core import frames
from polysense.model.training.data import (
    DataConfig,
    ObjectDataset,
    collate,
    load_object,
    make_item,
    resize_area,
    split_of,
)


@pytest.fixture(scope="module")
def fake_root(tmp_path_factory):
    return write_fake_dataset(
        tmp_path_factory.mktemp("fake"),
        families=("box", "sphere", "cylinder"),
        views=4,
        size=32,
        splits=("train", "train", "val"),
    )


def test_split_rules():
    cfg = DataConfig()
    assert split_of({"uid": "a", "split": "val"}, cfg) == "val"
    assert split_of({"uid": "a", "family": "vase"}, cfg) == "val"
    uids = [f"proc-blob-{i:05d}" for i in range(200)]
    frac = np.mean([split_of({"uid": u, "family": "blob"}, cfg) == "val" for u in uids])
    assert 0.03 < frac < 0.2


def test_splits_are_disjoint(fake_root):
    cfg = DataConfig(image_size=32, max_views=4)
    tr, va = ObjectDataset(fake_root, cfg, "train"), ObjectDataset(fake_root, cfg, "val")
    assert len(tr) == 2 and len(va) == 1
    assert not {o.uid for o in tr.objects} & {o.uid for o in va.objects}


@pytest.mark.parametrize("size", [32, 16, 24])
def test_targets_lie_on_the_surface_in_view0_frame(fake_root, size):
    cfg = DataConfig(image_size=size, max_views=4, surface_points=2048)
    obj = load_object(fake_root / "fake-box-000", cfg)
    rng = np.random.default_rng(0)
    item = make_item(obj, np.array([2, 0, 3]), cfg, rng)
    assert item["images"].shape == (3, 3, size, size)
    np.testing.assert_allclose(item["cam0_from_cam"][0], np.eye(4), atol=1e-6)
    # every valid pixel point (any view, view-0 frame) lies on the box surface = near GT surface points
    pts = item["points_cam0"][item["valid"]]
    surf = item["surface_cam0"]
    d = np.sqrt(((pts[:, None] - surf[None]) ** 2).sum(-1)).min(1)
    assert np.median(d) < 0.03 and d.max() < 0.1
    # view 0's points project back onto their own pixels with the resized K
    K0 = obj.K_px[2]
    v, u = np.nonzero(item["valid"][0])
    uv = frames.project_points_cv(item["points_cam0"][0][v, u].astype(np.float64), K0)
    np.testing.assert_allclose(uv, np.stack([u + 0.5, v + 0.5], -1), atol=1e-3)
    # normals are unit in the foreground and face view 0's camera where view 0 sees them
    n0 = item["normals_cam0"][0][item["valid"][0]]
    np.testing.assert_allclose(np.linalg.norm(n0, axis=-1), 1.0, atol=1e-2)
    p0 = item["points_cam0"][0][item["valid"][0]]
    assert ((n0 * p0).sum(-1) < 1e-3).mean() > 0.97
    # focal fraction is scale invariant
    np.testing.assert_allclose(item["focal_frac"], obj.K_px[[2, 0, 3], 0, 0] / size)


def test_rgb_is_composited_and_fg_matches_valid(fake_root):
    cfg = DataConfig(image_size=32, max_views=4)
    ds = ObjectDataset(fake_root, cfg, "val")
    item = ds[(0, 5)]
    bg = item["rgb"][~item["valid"]]
    np.testing.assert_allclose(bg, 0.5, atol=1e-3)  # fixed grey for validation
    assert ((item["fg"] > 0.5) == item["valid"]).mean() > 0.99
    assert item["images"].min() >= 0 and item["images"].max() <= 1


def test_items_are_reproducible_and_orders_random(fake_root):
    ds = ObjectDataset(fake_root, DataConfig(image_size=32, max_views=4), "train")
    a, b = ds[(0, 1)], ds[(0, 1)]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    orders = {ds[(0, s, 4)]["cam0_from_cam"][1].tobytes() for s in range(8)}
    assert len(orders) > 1


def test_collate_truncates_views(fake_root):
    ds = ObjectDataset(fake_root, DataConfig(image_size=32, max_views=4), "train")
    batch = collate([ds[(0, 0)], ds[(1, 0)]], n_views=2)
    assert batch["images"].shape == (2, 2, 3, 32, 32)
    assert batch["surface_cam0"].shape[0] == 2
    assert batch["valid"].dtype == torch.bool
    assert ds[(0, 0, 1)]["images"].shape[0] == 1


def test_resize_area_matches_block_mean_reference(rng):
    img = rng.random((12, 12, 2)).astype(np.float32)
    ref = np.array([[img[i * 3 : i * 3 + 3, j * 3 : j * 3 + 3].mean((0, 1)) for j in range(4)] for i in range(4)])
    np.testing.assert_allclose(resize_area(img, 4), ref, atol=1e-6)
    # the PIL box path (non-integer factor) keeps the mean
    assert abs(resize_area(img, 5).mean() - img.mean()) < 0.02


def test_missing_manifest_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="manifest"):
        ObjectDataset(tmp_path, DataConfig(), "train")
