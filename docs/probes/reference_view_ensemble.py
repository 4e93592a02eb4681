"""Probe: do extra views pay off through view 0's own prediction, with no relative pose at all?

For N views, run the network on the N-1 pairs (view 0, view i) in one batch and average view 0's per-pixel
outputs over the pairs (confidence-weighted points) and the query Gaussians (slot by slot, or their union);
the merged set of that one view replaces the reconstruction's. Everything stays in view 0's frame, so no
registration is involved. Scored by ``polysense eval``'s protocol.

    python docs/probes/reference_view_ensemble.py data/eval out/ens_eval [--queries mean|union] [--joint]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from polysense.model.evaluation.evaluate import EvalConfig, run_eval
from polysense.model.network import ReconOutput, pixel_gaussian_set
from polysense.model.reconstruction.config import ReconstructConfig
from polysense.model.reconstruction.reconstruct import Reconstructor

PER_VIEW = (
    "points_own",
    "normals_own",
    "pixel_quats_own_wxyz",
    "points_cam0",
    "confidence",
    "normals_cam0",
    "fg_logit",
    "pixel_scales",
    "pixel_quats_wxyz",
    "pixel_opacity",
    "pixel_rgb",
    "focal_frac",
)
QUERY = ("query_means", "query_scales", "query_quats_wxyz", "query_opacity", "query_rgb")


def ensemble_view0(outs: list[ReconOutput], queries: str) -> ReconOutput:
    """One single-view output from several passes' view 0 (batch 1 each)."""
    w = torch.cat([o.confidence[:, :1] for o in outs])  # [P, 1, H, W]
    f = {}
    for name in PER_VIEW:
        x = torch.cat([getattr(o, name)[:, :1] for o in outs])  # [P, 1, ...]
        if name in ("points_own", "points_cam0"):
            f[name] = ((x * w[..., None]).sum(0) / w.sum(0)[..., None])[None]
        else:
            f[name] = x.mean(0, keepdim=True)
    for name in ("normals_own", "normals_cam0"):
        f[name] = torch.nn.functional.normalize(f[name], dim=-1)
    for name in ("pixel_quats_own_wxyz", "pixel_quats_wxyz"):  # sign-align to pass 0 before the mean
        x = torch.cat([getattr(o, name)[:, :1] for o in outs])
        s = torch.sign((x * x[:1]).sum(-1, keepdim=True)).clamp_min(0) * 2 - 1
        f[name] = torch.nn.functional.normalize((x * s).mean(0, keepdim=True), dim=-1)
    for name in QUERY:
        x = torch.cat([getattr(o, name) for o in outs])  # [P, Q, ...]
        f[name] = x.reshape(1, -1, *x.shape[2:]) if queries == "union" else x.mean(0, keepdim=True)
    if queries == "mean":
        f["query_quats_wxyz"] = torch.nn.functional.normalize(f["query_quats_wxyz"], dim=-1)
    f["cam0_from_cam"] = outs[0].cam0_from_cam[:, :1]
    return ReconOutput(**f)


class EnsembleReconstructor(Reconstructor):
    def __init__(self, *a, queries: str = "mean", joint: bool = False, **k):
        super().__init__(*a, **k)
        self.queries, self.joint = queries, joint

    def reconstruct(self, images, progress=None, cam0_from_cam=None, pose_scale=1.0):
        res = super().reconstruct(images, progress, cam0_from_cam, pose_scale)
        v = len(self.views)
        if v == 1:
            return res
        x = self._network_input(self.views)[0]  # [V, C, S, S]
        pairs = torch.stack([torch.stack([x[0], x[i]]) for i in range(1, v)])
        with torch.inference_mode():
            out = self.model(pairs)
        outs = [
            ReconOutput(**{fl.name: getattr(out, fl.name)[b : b + 1] for fl in dataclasses.fields(out)})
            for b in range(v - 1)
        ]
        if self.joint:
            outs.append(res.output)
        ens = ensemble_view0(outs, self.queries)
        g, _ = self._merge(pixel_gaussian_set(ens, 0).detach(), lambda s, f: None, 0.0, {})
        points = res.output.points_cam0.clone()
        points[:, 0] = ens.points_cam0[:, 0]
        res.output = dataclasses.replace(res.output, points_cam0=points)
        res.gaussians = g
        return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("out")
    ap.add_argument("--queries", default="mean", choices=["mean", "union"])
    ap.add_argument("--joint", action="store_true", help="the joint all-view pass joins the ensemble")
    ap.add_argument("--max-objects", type=int, default=0)
    args = ap.parse_args()
    cfg = EvalConfig(
        dataset=Path(args.dataset),
        out=Path(args.out),
        split="all",
        max_objects=args.max_objects,
        reconstruct=ReconstructConfig(reference="first"),
    )
    rec = EnsembleReconstructor(
        ReconstructConfig(checkpoint=None, reference="first"), queries=args.queries, joint=args.joint
    )
    s = run_eval(cfg, rec)
    for k, row in s["by_views"].items():
        print(
            k,
            " ".join(
                f"{m}={row[m]:.3f}"
                for m in ("merged_fscore@0.01", "merged_fscore@0.02", "merged_fscore@0.05", "count_merged")
            ),
        )


if __name__ == "__main__":
    main()
