"""Rotation losses: the chordal option is smooth where the geodesic angle's gradient blows up (180 deg)."""

import torch

from polysense.model.gaussians import quat_wxyz_to_matrix
from polysense.model.training.losses import rotation_geodesic


def test_geodesic_angle_values():
    R0 = torch.eye(3)[None]
    for deg in (0.0, 30.0, 90.0, 170.0):
        a = torch.tensor(deg).deg2rad()
        R = quat_wxyz_to_matrix(
            torch.stack([torch.cos(a / 2), torch.zeros(()), torch.sin(a / 2), torch.zeros(())])[None]
        )
        assert abs(float(rotation_geodesic(R, R0)) - float(a)) < 1e-3


def test_chordal_gradient_finite_near_180_degrees():
    a = torch.tensor(179.9).deg2rad()
    q = torch.stack([torch.cos(a / 2), torch.zeros(()), torch.sin(a / 2), torch.zeros(())])[None].requires_grad_(True)
    R = quat_wxyz_to_matrix(q)
    chordal = ((R - torch.eye(3)) ** 2).sum() / 8.0
    chordal.backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().max() < 10
    assert abs(float(chordal.detach()) - float(torch.sin(a / 2) ** 2)) < 1e-4  # ||R - I||_F^2 = 8 sin^2(theta/2)
