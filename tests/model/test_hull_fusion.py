"""Known-pose hull fusion: exact on a sphere's silhouettes, and the fast interval search agrees with its twin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from polysense.core import frames
from polysense.model.reconstruction import hull_fusion as hf

R_SPHERE = 0.4


def _sphere_views(n_views: int, size: int = 64, radius: float = 1.8):
    """Cameras on an orbit looking at a sphere of radius R_SPHERE at the origin; exact masks; world frame."""
    K = frames.K_from_fov(math.radians(49.1), size, size)
    world_from_cam, masks = [], []
    for k in range(n_views):
        eye = frames.orbit_eye_world(radius, math.radians(10 + 20 * (k % 2)), 2 * math.pi * k / n_views)
        T = frames.look_at_world_from_cam_cv(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))
        uv = np.stack(np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5), -1).reshape(-1, 2)
        rays = np.c_[(uv - K[:2, 2]) / np.diag(K)[:2], np.ones(len(uv))] @ T[:3, :3].T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        o = T[:3, 3]
        b = rays @ o
        disc = b * b - (o @ o - R_SPHERE**2)
        masks.append((disc > 0).reshape(size, size))
        world_from_cam.append(T)
    return np.stack(world_from_cam), np.repeat(K[None], n_views, 0), np.stack(masks)


def _foreground_rays(T, K, mask):
    rows, cols = np.nonzero(mask)
    d = np.c_[(cols + 0.5 - K[0, 2]) / K[0, 0], (rows + 0.5 - K[1, 2]) / K[1, 1], np.ones(len(rows))] @ T[:3, :3].T
    return T[:3, 3], d / np.linalg.norm(d, axis=1, keepdims=True)


def test_entry_mode_puts_wrong_depths_on_the_sphere():
    T, K, fg = _sphere_views(6)
    o, d = _foreground_rays(T[0], K[0], fg[0])
    rng = np.random.default_rng(0)
    t = np.linalg.norm(o) * rng.uniform(0.8, 1.2, len(d))  # depth off by up to 20 %
    means = o + t[:, None] * d
    moved, keep, ratio = hf.fuse_into_hull(means, np.zeros(len(d), int), T, K, fg, hf.HullFusionConfig(mode="entry"))
    r = np.linalg.norm(moved[keep], axis=1)
    voxel = 2 * R_SPHERE / fg.shape[1] * 4  # a few pixels' footprint at the sphere's distance
    assert keep.mean() > 0.9
    assert np.median(np.abs(r - R_SPHERE)) < 0.25 * voxel
    assert np.quantile(r, 0.95) < R_SPHERE + voxel  # the poles are seen by no view: the hull bulges there
    before = np.abs(np.linalg.norm(means, axis=1) - R_SPHERE)
    assert np.median(np.abs(r - R_SPHERE)) < 0.2 * np.median(before)
    assert np.all(ratio[keep] > 0)


def test_clip_mode_keeps_points_already_inside_and_pulls_in_those_outside():
    T, K, fg = _sphere_views(6)
    o, d = _foreground_rays(T[0], K[0], fg[0])
    b = d @ o
    t_true = -b - np.sqrt(np.maximum(b * b - (o @ o - R_SPHERE**2), 0))  # exact front surface
    means = np.concatenate([o + t_true[:, None] * d, o + (t_true - 0.3)[:, None] * d])  # exact, then 0.3 too near
    src = np.zeros(len(means), int)
    moved, keep, _ = hf.fuse_into_hull(means, src, T, K, fg, hf.HullFusionConfig(mode="clip"))
    n = len(t_true)
    inside = keep[:n] & (np.linalg.norm(means[:n], axis=1) < R_SPHERE - 0.02)
    np.testing.assert_allclose(moved[:n][inside], means[:n][inside])  # inside the hull: untouched
    pulled = np.linalg.norm(moved[n:][keep[n:]], axis=1)
    assert np.median(np.abs(pulled - R_SPHERE)) < 0.02


def test_queries_outside_the_hull_are_dropped_and_one_view_changes_nothing():
    T, K, fg = _sphere_views(4)
    means = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.9], [0.35, 0.0, 0.0]])
    _, keep, _ = hf.fuse_into_hull(means, np.full(3, -1), T, K, fg)
    assert keep.tolist() == [True, False, True]
    moved, keep1, ratio = hf.fuse_into_hull(means, np.zeros(3, int), T[:1], K[:1], fg[:1])
    assert keep1.all() and np.array_equal(moved, means) and np.all(ratio == 1)


def _cut_by_the_frame(n_views: int = 6, size: int = 64):
    """:func:`_sphere_views` with view 1's principal point moved so the frame cuts the sphere's left side."""
    T, K, fg = _sphere_views(n_views, size)
    K = K.copy()
    K[1, 0, 2] -= 0.45 * size  # the sphere's image moves left, past the frame's edge
    uv = np.stack(np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5), -1).reshape(-1, 2)
    rays = np.c_[(uv - K[1, :2, 2]) / np.diag(K[1])[:2], np.ones(len(uv))] @ T[1, :3, :3].T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    o1 = T[1, :3, 3]
    b = rays @ o1
    fg = fg.copy()
    fg[1] = (b * b - (o1 @ o1 - R_SPHERE**2) > 0).reshape(size, size)
    assert fg[1][:, 0].any()  # the frame cuts it
    return T, K, fg


def test_a_view_whose_frame_cuts_the_object_does_not_carve_it_there():
    """View 1's principal point is moved so part of the sphere falls outside its image: the part it does not
    see keeps its surface (the cut mask extends beyond the frame), and a mask that is background everywhere,
    its border included, still carves everything."""
    T, K, fg = _cut_by_the_frame()
    size = fg.shape[1]
    o, d = _foreground_rays(T[0], K[0], fg[0])
    bb = d @ o
    t_true = -bb - np.sqrt(np.maximum(bb * bb - (o @ o - R_SPHERE**2), 0))
    means = o + t_true[:, None] * d
    moved, keep, _ = hf.fuse_into_hull(means, np.zeros(len(d), int), T, K, fg, hf.HullFusionConfig(mode="entry"))
    cam1 = frames.transform_points(frames.invert_rigid(T[1]), means)
    u1 = K[1, 0, 0] * cam1[:, 0] / cam1[:, 2] + K[1, 0, 2]
    unseen = u1 < 0  # surface points outside view 1's image
    assert unseen.sum() > 50
    assert keep[unseen].mean() > 0.9
    r = np.linalg.norm(moved[keep & unseen], axis=1)
    assert np.median(np.abs(r - R_SPHERE)) < 2 * R_SPHERE / size * 4
    fg_bg = fg.copy()
    fg_bg[1] = False  # the same view now says background everywhere, its border too: everything is carved
    _, keep_bg, _ = hf.fuse_into_hull(means, np.zeros(len(d), int), T, K, fg_bg, hf.HullFusionConfig(mode="entry"))
    assert keep_bg.mean() < 0.1


@pytest.mark.parametrize("views", ["orbit", "cut by the frame"])
def test_interval_search_matches_its_slow_twin(views):
    T, K, fg = _sphere_views(5, size=32) if views == "orbit" else _cut_by_the_frame(5, size=32)
    src = 1 if views == "orbit" else 0  # the rays' own view (with the cut: the view the cut view sees across)
    o, d = _foreground_rays(T[src], K[src], fg[src])
    d = d[::7]
    origins = np.repeat(o[None], len(d), 0)
    t0 = np.full(len(d), 0.6)
    t1 = np.full(len(d), 3.0)
    own = np.full(len(d), src)
    e_ref, x_ref, h_ref = hf.ray_hull_interval_reference(origins, d, t0, t1, T, K, fg, own)
    tol = 2 * (3.0 - 0.6) / 4000
    # a fine first pass finds the same first interval on every ray
    e, x, h = hf.ray_hull_interval(origins, d, t0, t1, T, K, fg, own, hf.HullFusionConfig(samples=800, refine_steps=8))
    assert np.array_equal(h, h_ref)
    np.testing.assert_allclose(e[h], e_ref[h], atol=tol)
    np.testing.assert_allclose(x[h], x_ref[h], atol=tol)
    # the default coarse pass can step over a sliver the ray grazes; it agrees on nearly every ray
    e, x, h = hf.ray_hull_interval(origins, d, t0, t1, T, K, fg, own)
    assert (h == h_ref).mean() >= 0.9
    both = h & h_ref
    assert (np.abs(e[both] - e_ref[both]) < 0.01).mean() >= 0.85


def test_blend_is_clip_at_two_views_and_leans_to_the_hull_with_more():
    T, K, fg = _sphere_views(8)
    o, d = _foreground_rays(T[0], K[0], fg[0])
    means = o + (np.linalg.norm(o) * 1.1)[None, None] * d  # every prediction too deep
    src = np.zeros(len(d), int)
    two = [
        hf.fuse_into_hull(means, src, T[:2], K[:2], fg[:2], hf.HullFusionConfig(mode=m))[0] for m in ("blend", "clip")
    ]
    np.testing.assert_allclose(two[0], two[1])
    blend, entry, clip = (
        hf.fuse_into_hull(means, src, T, K, fg, hf.HullFusionConfig(mode=m))[0] for m in ("blend", "entry", "clip")
    )
    w = hf.HullFusionConfig().blend_views / 7  # blend_views / (V - 1)
    np.testing.assert_allclose(blend, entry + w * (clip - entry), atol=1e-9)


def test_fusion_masks_upsample_keeps_the_silhouette_and_accepts_no_views():
    yy, xx = np.mgrid[:16, :16] + 0.5
    prob = (np.hypot(xx - 8, yy - 8) < 5).astype(np.float64)[None]
    K = np.array([[[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]]])
    fg, K2 = hf.fusion_masks(prob, K, hf.HullFusionConfig(mask_upsample=2))
    assert fg.shape == (1, 32, 32) and np.allclose(K2[0], np.diag([2.0, 2.0, 1.0]) @ K[0])
    assert abs(fg.sum() / 4 - (prob > 0.5).sum()) < 0.1 * (prob > 0.5).sum()  # the same area at 4x the pixels
    empty, _ = hf.fusion_masks(np.zeros((0, 16, 16)), np.zeros((0, 3, 3)), hf.HullFusionConfig(mask_upsample=2))
    assert empty.shape == (0, 16, 16)
