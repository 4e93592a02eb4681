"""Training losses on 3D signals: per-pixel geometry in each view's own camera frame, the rest in view 0's.

Scale normalization: objects are normalized (largest bbox side 1) and cameras sit 1.5-2.2 from them, so the
absolute scale is learnable; we therefore normalize prediction and target by the **same** ground-truth
factor ``s`` = mean distance of the valid GT points to view 0's centre (per item), making every distance
loss relative to the viewing distance (DUSt3R's normalization with the GT scale shared by both sides).

Terms (weights in :class:`LossConfig`):
* ``point``: confidence-weighted regression ``c * ||p - p*|| / s - alpha * log c`` over valid GT pixels, in
  each view's own camera frame (the network's ``points_own``; the GT point map is moved there with the GT pose,
  so geometry never pays for pose errors and the pose is learnt by the camera term alone);
* ``normal``: ``1 - cos`` on foreground pixels (own frame);
* ``fg``: binary cross-entropy of the foreground logit against GT coverage (alpha);
* ``shared_point``: the same confidence-weighted regression for the shared-frame point map (every view's
  pixels in view 0's frame, ``points_shared``; models with ``shared_points`` only), views 1..V-1 (view 0's
  shared points are its own-frame ones). Their pose is the Procrustes fit onto this map, so this term is
  what trains it;
* ``camera``: rotation geodesic angle + translation L1 / s for views 1..V-1, |log focal error| for all (with
  ``shared_points`` the pose is a closed-form fit without gradient: the term then reports it and trains the
  focal length only);
* ``chamfer``: symmetric Chamfer (L2 distances / s) between {query means + GT-foreground pixel points moved
  into view 0's frame with the GT poses, subsampled} and the GT surface points (which include surfaces no input view sees);
* ``query_opacity``: BCE of each query Gaussian's opacity against ``exp(-(d/tau)^2)``, d its (detached)
  distance to the GT surface, so stray queries fade out;
* ``colour``: L1 of pixel colours on foreground and of query colours against the nearest coloured GT pixel
  point of *all* the object's views (weighted by the opacity target);
* ``scale``: log-L1 of the pixel Gaussians' in-plane sigmas to 0.7 x the GT pixel footprint (depth / focal px);
* ``pixel_opacity``: BCE of the pixel opacity against GT coverage;
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import Tensor

from polysense.model.network import ReconOutput


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Loss weights and constants."""

    point: float = 1.0
    shared_point: float = 1.0
    normal: float = 0.5
    fg: float = 0.5
    camera: float = 0.5
    chamfer: float = 1.0
    query_opacity: float = 0.2
    colour: float = 0.5
    scale: float = 0.05
    pixel_opacity: float = 0.1
    conf_alpha: float = 0.2
    """Weight of -log(confidence) in the point loss (DUSt3R's alpha)."""
    chamfer_pixel_points: int = 1024
    """Foreground pixel points per item entering the Chamfer term (random subsample)."""
    opacity_tau: float = 0.03
    """Distance (object units) at which a query Gaussian's opacity target falls to 1/e."""
    rotation_loss: str = "geodesic"
    """"geodesic": the angle (radians); "chordal": ||R - R*||_F^2 / 8 (smooth everywhere, no blow-up near 180 deg)."""


def rotation_geodesic(R_pred: Tensor, R_gt: Tensor) -> Tensor:
    """Angle (radians) between rotations [..., 3, 3], from the chordal distance (finite gradient at 0)."""
    chord = torch.sqrt(((R_pred - R_gt) ** 2).sum((-1, -2)) + 1e-10)  # = 2*sqrt(2)*sin(theta/2)
    return 2.0 * torch.asin((chord / (2.0 * 2.0**0.5)).clamp(max=1.0 - 1e-6))


def nearest_distance(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """For points a [N,3], the distance to and index of the nearest of b [M,3] (brute force)."""
    d = torch.cdist(a[None], b[None])[0]  # [N, M]
    return d.min(1)


def nearest_distance_reference(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Slow reference twin of :func:`nearest_distance` (explicit differences)."""
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1).sqrt()
    return d.min(1)


def gt_scale(batch: dict[str, Tensor]) -> Tensor:
    """Per-item normalization s [B]: mean distance of valid GT points to view 0's camera centre."""
    valid = batch["valid"].float()
    dist = batch["points_cam0"].norm(dim=-1)
    s = (dist * valid).flatten(1).sum(1) / valid.flatten(1).sum(1).clamp_min(1.0)
    fallback = batch["surface_cam0"].norm(dim=-1).mean(1)
    return torch.where(valid.flatten(1).sum(1) > 0, s, fallback).clamp_min(1e-3)


def compute_losses(
    out: ReconOutput, batch: dict[str, Tensor], cfg: LossConfig, generator: torch.Generator | None = None
) -> dict[str, Tensor]:
    """All loss terms (scalars) and their weighted sum under key ``total``."""
    b, v, H, W = out.fg_logit.shape
    s = gt_scale(batch)  # [B]
    valid = batch["valid"]
    validf = valid.float()
    fg = batch["fg"]
    n_valid = validf.sum().clamp_min(1.0)
    terms: dict[str, Tensor] = {}

    gt_T = batch["cam0_from_cam"]
    gt_own, gt_n_own = own_frame_targets(batch)
    # point regression (confidence-weighted), own camera frames
    err = (out.points_own - gt_own).norm(dim=-1) / s.view(b, 1, 1, 1)
    conf = out.confidence
    terms["point"] = ((conf * err - cfg.conf_alpha * torch.log(conf)) * validf).sum() / n_valid
    terms["point_err"] = ((err * validf).sum() / n_valid).detach()

    if out.points_shared is not None and v > 1:  # shared frame (view 0's), views 1..V-1
        err_s = (out.points_shared[:, 1:] - batch["points_cam0"][:, 1:]).norm(dim=-1) / s.view(b, 1, 1, 1)
        conf_s, valid_s = out.shared_confidence[:, 1:], validf[:, 1:]
        n_s = valid_s.sum().clamp_min(1.0)
        terms["shared_point"] = ((conf_s * err_s - cfg.conf_alpha * torch.log(conf_s)) * valid_s).sum() / n_s
        terms["shared_err"] = ((err_s * valid_s).sum() / n_s).detach()
    else:
        terms["shared_point"] = out.points_own.sum() * 0.0

    # normals
    gt_n = F.normalize(gt_n_own, dim=-1)
    nmask = validf * (batch["normals_cam0"].norm(dim=-1) > 0.5).float()
    cos = (out.normals_own * gt_n).sum(-1)
    terms["normal"] = ((1.0 - cos) * nmask).sum() / nmask.sum().clamp_min(1.0)

    # foreground
    terms["fg"] = F.binary_cross_entropy_with_logits(out.fg_logit, fg)
    terms["pixel_opacity"] = F.binary_cross_entropy(out.pixel_opacity.clamp(1e-6, 1 - 1e-6), fg)

    # cameras
    if v > 1:
        rot = rotation_geodesic(out.cam0_from_cam[:, 1:, :3, :3], gt_T[:, 1:, :3, :3])
        trans = (out.cam0_from_cam[:, 1:, :3, 3] - gt_T[:, 1:, :3, 3]).abs().sum(-1) / s.view(b, 1)
        if cfg.rotation_loss == "chordal":
            rot_term = ((out.cam0_from_cam[:, 1:, :3, :3] - gt_T[:, 1:, :3, :3]) ** 2).sum((-1, -2)) / 8.0
        else:
            rot_term = rot
        cam = rot_term.mean() + trans.mean()
        terms["rot_deg"] = (rot.mean() * 180.0 / torch.pi).detach()
        terms["rra15_ref"] = (rot < 15.0 * torch.pi / 180.0).float().mean().detach()  # views within 15 deg of view 0
    else:
        cam = out.cam0_from_cam.sum() * 0.0
    focal = (torch.log(out.focal_frac) - torch.log(batch["focal_frac"])).abs().mean()
    terms["camera"] = cam + focal

    # Chamfer against GT surface, query opacity and colours (per item: point counts differ)
    R_gt, t_gt = gt_T[..., :3, :3], gt_T[..., :3, 3]
    pix_cam0_gt_pose = torch.einsum("bvij,bvhwj->bvhwi", R_gt, out.points_own) + t_gt[:, :, None, None, :]
    cham, qop, qcol = [], [], []
    for i in range(b):
        surf = batch["surface_cam0"][i]  # [P, 3]
        vm = valid[i] & (fg[i] > 0.5)
        pix = pix_cam0_gt_pose[i][vm]  # [K, 3]
        if len(pix) > cfg.chamfer_pixel_points:
            sel = torch.randperm(len(pix), generator=generator, device=pix.device)[: cfg.chamfer_pixel_points]
            pix = pix[sel]
        qm = out.query_means[i]
        pred = torch.cat([qm, pix], 0)
        d_pred, _ = nearest_distance(pred, surf)
        d_gt, _ = nearest_distance(surf, pred)
        cham.append((d_pred.mean() + d_gt.mean()) / s[i])
        target = torch.exp(-((d_pred[: len(qm)].detach() / cfg.opacity_tau) ** 2))
        qop.append(F.binary_cross_entropy(out.query_opacity[i].clamp(1e-6, 1 - 1e-6), target))
        _, near = nearest_distance(qm.detach(), batch["colour_points_cam0"][i])
        col_t = batch["colour_points_rgb"][i][near]
        qcol.append(((out.query_rgb[i] - col_t).abs().sum(-1) * target).sum() / target.sum().clamp_min(1.0))
    terms["chamfer"] = torch.stack(cham).mean()
    terms["query_opacity"] = torch.stack(qop).mean()
    fgm = validf * (fg > 0.5).float()
    pix_col = ((out.pixel_rgb - batch["rgb"]).abs().sum(-1) * fgm).sum() / fgm.sum().clamp_min(1.0)
    terms["colour"] = pix_col + torch.stack(qcol).mean()

    # pixel Gaussian scale ~ footprint (GT depth / GT focal in px)
    depth_own = _gt_own_depth(batch)  # [B, V, H, W]
    foot = depth_own / (batch["focal_frac"] * W).view(b, v, 1, 1)
    target_sigma = (0.7 * foot).clamp_min(1e-4)
    log_err = (
        (torch.log(out.pixel_scales[..., :2]) - torch.log(target_sigma)[..., None]).abs().mean(-1)
    )  # in-plane sigmas (a surfel's third is derived)
    terms["scale"] = (log_err * validf).sum() / n_valid

    names = [
        "point",
        "shared_point",
        "normal",
        "fg",
        "pixel_opacity",
        "camera",
        "chamfer",
        "query_opacity",
        "colour",
        "scale",
    ]
    terms["total"] = sum(getattr(cfg, k) * terms[k] for k in names)
    return terms


def own_frame_targets(batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    """GT point map and normals [B, V, H, W, 3] in each view's own camera frame (R^T (p - t), R^T n)."""
    T = batch["cam0_from_cam"]
    R, t = T[..., :3, :3], T[..., :3, 3]
    pts = torch.einsum("bvji,bvhwj->bvhwi", R, batch["points_cam0"] - t[:, :, None, None, :])
    nrm = torch.einsum("bvji,bvhwj->bvhwi", R, batch["normals_cam0"])
    return pts, nrm


def _gt_own_depth(batch: dict[str, Tensor]) -> Tensor:
    """GT z-depth of each pixel in its own camera [B, V, H, W] (from points_cam0 and GT cam0_from_cam)."""
    T = batch["cam0_from_cam"]  # [B, V, 4, 4]
    p = batch["points_cam0"]  # [B, V, H, W, 3]
    R, t = T[..., :3, :3], T[..., :3, 3]
    # own = R^T (p - t); only z is needed: z = R[:, :, 2] . (p - t)
    rel = p - t[:, :, None, None, :]
    return torch.einsum("bvk,bvhwk->bvhw", R[..., :, 2], rel)
