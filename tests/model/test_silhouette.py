"""Silhouette consistency (model/reconstruction/silhouette.py) on ray-cast views."""

import numpy as np
import trimesh

from polysense.core import frames
from polysense.core.cameras import Camera
from polysense.generator.geometry_render import raycast_view
from polysense.model.reconstruction import silhouette as sil

S = 32


def _K(f: float = 1.094 * S) -> np.ndarray:
    return np.array([[f, 0, S / 2], [0, f, S / 2], [0, 0, 1.0]])


def _asymmetric_mesh() -> trimesh.Trimesh:
    """A box with a long arm on one side and a post on top: no rotational symmetry about the up axis."""
    parts = [
        trimesh.creation.box([0.5, 0.35, 0.3]),
        trimesh.creation.box([0.45, 0.1, 0.1], transform=trimesh.transformations.translation_matrix([0.4, 0.1, -0.05])),
        trimesh.creation.box(
            [0.1, 0.1, 0.35], transform=trimesh.transformations.translation_matrix([-0.15, -0.1, 0.3])
        ),
    ]
    return trimesh.util.concatenate(parts)


def _view(mesh, azimuth_deg: float, elevation_deg: float = 20.0, radius: float = 1.9):
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    eye = radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    cam = Camera(_K(), frames.look_at_world_from_cam_cv(eye, [0, 0, 0]), S, S)
    g = raycast_view(mesh, cam)
    fg = np.isfinite(g.depth_z)
    pts = frames.depth_z_to_points_cam_cv(np.where(fg, g.depth_z, 0.0), cam.K_px)
    return cam, pts, fg


def test_inside_silhouette_matches_reference_twin(rng):
    fg = rng.random((S, S)) > 0.4
    T = frames.look_at_world_from_cam_cv([0.3, -0.2, -1.5], [0, 0, 0.2])
    pts = rng.normal(size=(300, 3)) * [0.6, 0.6, 0.8] + [0, 0, 0.5]
    np.testing.assert_array_equal(
        sil.inside_silhouette(pts, T, _K(), fg), sil.inside_silhouette_reference(pts, T, _K(), fg)
    )


def test_the_surface_is_inside_every_silhouette_and_a_floater_is_not():
    mesh = _asymmetric_mesh()
    views = [_view(mesh, az) for az in (0.0, 70.0, 160.0, 250.0)]
    cam0_from_world = views[0][0].cam_from_world
    surf = frames.transform_points(cam0_from_world, mesh.sample(2000, seed=1))
    floater = frames.transform_points(cam0_from_world, np.array([[0.0, 0.0, 0.6], [0.45, -0.4, 0.0]]))
    T = frames.ref_from_cam(views[0][0].world_from_cam, np.stack([c.world_from_cam for c, _, _ in views]))
    fg = sil.dilate_masks(np.stack([m for _, _, m in views]), 1)
    inside = np.stack([sil.inside_silhouette(np.concatenate([surf, floater]), T[k], _K(), fg[k]) for k in range(4)])
    assert inside[:, : len(surf)].all(0).mean() > 0.99
    assert not inside[:, len(surf) :].all(0).any()
    assert (sil.dilate_masks(fg, 0) == fg).all() and sil.dilate_masks(fg, 2).sum() > fg.sum()


def test_inside_silhouette_many_matches_one_pose_at_a_time(rng):
    fg = rng.random((32, 32)) > 0.4
    pts = rng.normal(size=(200, 3)) * [0.6, 0.6, 0.8] + [0, 0, 0.5]
    poses = np.stack(
        [frames.look_at_world_from_cam_cv(rng.normal(size=3) * 0.3 + [0, 0, -1.5], [0, 0, 0.3]) for _ in range(5)]
    )
    many = sil.inside_silhouette_many(pts, np.linalg.inv(poses), _K(), fg)
    for p, T in enumerate(poses):
        np.testing.assert_array_equal(many[p], sil.inside_silhouette_reference(pts, T, _K(), fg))
