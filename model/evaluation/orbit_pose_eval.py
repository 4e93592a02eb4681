"""``polysense eval-pose``: relative-pose accuracy of an orbit-pose checkpoint on a dataset folder.

Each object is read with the same view permutation as ``polysense eval`` (``evaluate.view_order``), its first
n views composited over the fixed grey and given to :class:`polysense.model.orbit_pose.OrbitPoseNet`. The
cameras decoded from every ordered pair's reading, synchronized (``orbit_pose.synchronize``: what ``polysense
reconstruct`` uses), are scored against the ground truth by ``metrics.camera_errors`` (RRA@15 over all view
pairs, mean pair rotation error). Beside them: the same from view 0's readings alone (``orbit_pose.decode``),
the azimuth within 15 deg of view 0, the elevation error, and a constant baseline (every view at view 0's
pose, the collapsed camera head's answer) on the same pairs. And what placing the views needs
(:func:`placement_shares`, docs/notes/0020): the share of views whose rotation relative to view 0 is within 7 deg,
over all views and over the far ones (truly more than 90 deg from view 0, the views that would add the unseen
side). Writes ``OUT/orbit_pose_eval.json`` (per object and summary) and ``OUT/orbit_pose_eval.md`` (the summary
table, also printed).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import torch


@dataclasses.dataclass(frozen=True)
class OrbitPoseEvalConfig:
    dataset: str = "data/eval"
    checkpoint: str = ""
    """Orbit-pose weights; empty: the shipped ``model/checkpoints/orbit_pose.safetensors``."""
    out: str = "out/orbit_pose_eval"
    view_counts: tuple[int, ...] = (2, 4, 8)
    seed: int = 0
    """``polysense eval``'s view-permutation seed (the same n-view sets)."""
    threads: int = 2


PLACE_TOL_DEG = 7.0
"""Rotation error up to which placed views pay (docs/notes/0020: every view 7 deg off still adds +0.12 F@0.05 at
8 views on data/eval)."""
FAR_DEG = 90.0


def placement_shares(
    rotation_error_deg: np.ndarray, true_angle_deg: np.ndarray, tol_deg: float = PLACE_TOL_DEG, far_deg: float = FAR_DEG
) -> tuple[float, float | None]:
    """(share of views within ``tol_deg``, the same among views more than ``far_deg`` from the reference, None when
    there are none), from per-view rotation errors and true rotation angles to the reference (degrees)."""
    err, ang = np.asarray(rotation_error_deg, np.float64), np.asarray(true_angle_deg, np.float64)
    ok = err <= tol_deg
    far = ang > far_deg
    return float(ok.mean()) if len(ok) else 0.0, (float(ok[far].mean()) if far.any() else None)


def evaluate(cfg: OrbitPoseEvalConfig) -> dict:
    from polysense.model.evaluation.evaluate import view_order
    from polysense.model.evaluation.metrics import camera_errors, rotation_angle_deg
    from polysense.model.orbit_pose import cam0_from_cam_from_orbit, decode, decode_synchronized, world_from_cam_orbit
    from polysense.model.training.train_orbit_pose import make_batch, pack_root

    torch.set_num_threads(cfg.threads)
    from polysense.model.checkpoint import ORBIT_POSE_CHECKPOINT, load_orbit_pose

    net = load_orbit_pose(cfg.checkpoint or ORBIT_POSE_CHECKPOINT)
    pack = pack_root(Path(cfg.dataset), net.cfg.image_size)
    rows = []
    for rgba, angles, uid in zip(pack["rgba"], pack["angles"], pack["uid"]):
        order = view_order(str(uid), len(rgba), cfg.seed)
        for n in cfg.view_counts:
            if n > len(rgba):
                continue
            sel = order[:n]
            rgb, tgt = make_batch(rgba[None, sel], angles[None, sel], None, n)
            with torch.no_grad():
                direct = decode(net(rgb), net.cfg)
                ang = decode_synchronized(net.all_pair_logits(rgb), net.cfg)
            pred = cam0_from_cam_from_orbit(ang)[0].double().numpy()
            a = torch.as_tensor(angles[sel], dtype=torch.float64)
            w = world_from_cam_orbit(a[:, 0], a[:, 1], a[:, 2])
            gt = (torch.linalg.inv(w[:1]) @ w).numpy()
            err = camera_errors(pred, gt)
            err_direct = camera_errors(cam0_from_cam_from_orbit(direct)[0].double().numpy(), gt)
            const = camera_errors(np.tile(np.eye(4), (n, 1, 1)), gt)
            d = torch.remainder(ang.azimuth_rad[0, 1:] - tgt[0, 1:, 0] + math.pi, 2 * math.pi) - math.pi
            true_angle = rotation_angle_deg(np.tile(np.eye(3), (n - 1, 1, 1)), gt[1:, :3, :3])
            within, far_within = placement_shares(np.asarray(err["rotation_error_deg"]), true_angle)
            rows.append({
                "uid": str(uid), "views": n, "rra@15": err["rra@15"], "pair_rre_deg_mean": err["pair_rre_deg_mean"],
                "direct_rra@15": err_direct["rra@15"],
                "constant_rra@15": const["rra@15"], "constant_pair_rre_deg_mean": const["pair_rre_deg_mean"],
                "azimuth_within15": float((d.abs() < math.radians(15)).float().mean()),
                "elevation_error_deg": math.degrees(float((ang.elevation_rad[0] - tgt[0, :, 1]).abs().mean())),
                "azimuth_confidence": ang.azimuth_confidence[0, 1:].tolist(),
                "azimuth_ok": (d.abs() < math.radians(15)).tolist(),
                "views_within7": within, "far_views_within7": far_within,
                "far_views": int((true_angle > FAR_DEG).sum()),
            })  # fmt: skip
    summary = {}
    for n in cfg.view_counts:
        r = [x for x in rows if x["views"] == n]
        if not r:
            continue
        rra = np.array([x["rra@15"] for x in r])
        far = [x for x in r if x["far_views"]]
        summary[str(n)] = {
            "objects": len(r),
            "rra@15": float(rra.mean()),
            "rra@15_se": float(rra.std(ddof=1) / math.sqrt(len(r))) if len(r) > 1 else 0.0,
            "pair_rre_deg_mean": float(np.mean([x["pair_rre_deg_mean"] for x in r])),
            "direct_rra@15": float(np.mean([x["direct_rra@15"] for x in r])),
            "constant_rra@15": float(np.mean([x["constant_rra@15"] for x in r])),
            "constant_pair_rre_deg_mean": float(np.mean([x["constant_pair_rre_deg_mean"] for x in r])),
            "azimuth_within15": float(np.mean([x["azimuth_within15"] for x in r])),
            "elevation_error_deg": float(np.mean([x["elevation_error_deg"] for x in r])),
            "views_within7": float(np.mean([x["views_within7"] for x in r])),
            # pooled over the far views of every object (objects without one do not count)
            "far_views_within7": (
                float(sum(x["far_views_within7"] * x["far_views"] for x in far) / sum(x["far_views"] for x in far))
                if far
                else None
            ),
        }
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "orbit_pose_eval.json").write_text(json.dumps({"config": dataclasses.asdict(cfg), "summary": summary,
                                                          "objects": rows}, indent=1))  # fmt: skip
    lines = [
        f"`polysense eval-pose --dataset {cfg.dataset}{' --checkpoint ' + cfg.checkpoint if cfg.checkpoint else ''}` "
        f"(view sets of `polysense eval "
        f"--seed {cfg.seed}`)",
        "",
        "| views | objects | RRA@15 | pair rotation error | RRA@15 from view 0's readings | constant: RRA@15, error "
        "| azimuth ±15° | elevation error | views within 7° | far views (> 90°) within 7° |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n, s in summary.items():
        lines.append(
            f"| {n} | {s['objects']} | {s['rra@15']:.3f} ± {s['rra@15_se']:.3f} | {s['pair_rre_deg_mean']:.1f}° | "
            f"{s['direct_rra@15']:.3f} | {s['constant_rra@15']:.3f}, {s['constant_pair_rre_deg_mean']:.1f}° | "
            f"{s['azimuth_within15']:.3f} | {s['elevation_error_deg']:.1f}° | {s['views_within7']:.3f} | "
            + ("–" if s["far_views_within7"] is None else f"{s['far_views_within7']:.3f}")
            + " |"
        )
    (out / "orbit_pose_eval.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return summary


def cli_main(argv: list[str] | None = None) -> int:
    import tyro

    evaluate(
        tyro.cli(OrbitPoseEvalConfig, args=argv, description="Relative-pose accuracy of an orbit-pose checkpoint.")
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(cli_main())
