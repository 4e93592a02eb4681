"""``polysense eval``: score a checkpoint on held-out dataset objects per number of input views.

    polysense eval --dataset DATA --checkpoint CKPT --out OUT [--view-counts 1 2 4 8] [--split val]

Every reconstruction setting is a flag of the nested :class:`ReconstructConfig` (``--checkpoint``,
``--reference``, ``--hull-fusion.mode``, ``--mesh.resolution``, ...),
the same flags as ``polysense reconstruct``.

For every held-out object (``polysense.model.training.data.split_of`` == split) and every view count n, the first n
views of a fixed permutation of its views (``rng = default_rng([seed, crc32(uid)])``, so the n-view set
contains the (n/2)-view set) are reconstructed by :class:`polysense.model.reconstruction.reconstruct.Reconstructor` from
the RGB files, and scored with the protocol of :mod:`polysense.model.evaluation.metrics`:

* alignment ``gt_from_pred``: Umeyama on the reference view's per-pixel predicted points
  (``result.output.points_cam0[0, 0]``; the reference is the output frame, ``result.reference_view``) vs the GT
  depth of the same pixels back-projected to the world (GT foreground pixels), refined by ICP between the
  merged Gaussians' samples and the GT mesh samples;
* Chamfer / precision / recall / F@{0.01, 0.02, 0.05} x object size for three outputs: merged Gaussians
  (``result.gaussians``), pixel-aligned Gaussians (``result.pixel_gaussians``: every pixel + query Gaussian,
  pruned at opacity 0.02 as the unmerged PLY is) and the TSDF mesh of the predicted depth completed by virtual
  views of the merged Gaussians (:func:`polysense.model.reconstruction.reconstruct.result_mesh`, as ``reconstruct`` writes it:
  pose-free only the reference view's depth, see ``Result.mesh_views``);
* the strict score of the same three outputs (``<output>_strict``): the same correspondences' Umeyama similarity
  alone, no ICP (:mod:`polysense.model.evaluation.strict_score`'s rule), so a wrong pose or shape is not aligned
  away; ``polysense compare`` reports it for every method. With ``--oracle-poses`` the output is in view 0's
  given camera frame and the poses' units, so the strict similarity is that camera's ``world_from_cam``
  (nothing fitted, as for the other methods given ground-truth poses);
* normal error: merged Gaussians' normals vs nearest GT normals (unoriented) and per-pixel predicted
  normals vs GT normal maps (oriented, GT foreground pixels);
* depth AbsRel / delta<1.25 per view after median scaling; camera rotation / translation errors;
* runtime (the reconstructor's stage timings, mesh time, wall time) and Gaussian counts.

Outputs in ``--out``: ``eval.json`` (config, per-run records, aggregates per view count and per
category / family / shape tag), ``eval.md`` (Markdown tables), ``fscore_vs_views.png``,
``count_vs_views.png``, ``accuracy_vs_runtime.png``.

Result attributes relied on: ``gaussians``, ``pixel_gaussians``, ``cam0_from_cam``, ``K_model_px``,
``depth_z``, ``fg_prob``, ``normals_cam0``, ``colors_rgb``, ``timings_s``, ``output.points_cam0``.
"""

from __future__ import annotations

import dataclasses
import json
import time
import zlib
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import tyro

from polysense.core import dataset_format, frames
from polysense.model.evaluation import metrics as M
from polysense.model.reconstruction.config import ReconstructConfig

OUTPUTS = ("merged", "pixel", "mesh")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """``polysense eval`` options."""

    dataset: Path
    """Dataset root (generator output) holding the held-out objects."""
    out: Path = Path("eval_out")
    """Folder for eval.json, eval.md and the charts."""
    split: str = "val"
    """Which split to score: "val" (held-out), "train" or "all"."""
    view_counts: tuple[int, ...] = (1, 2, 4, 8)
    """Numbers of input views to evaluate."""
    max_objects: int = 0
    """Score only the first N objects of the split (0 = all)."""
    points: int = 16384
    """Points sampled from each prediction and from the GT mesh."""
    seed: int = 0
    """Seed of the view permutations and point sampling."""
    oracle_poses: bool = False
    """Give the reconstructor the ground-truth cameras, relative poses and intrinsics (known-pose mode, hull
    fusion): an upper bound that separates what the per-view geometry and the fusion can do from pose
    estimation."""
    reconstruct: Annotated[ReconstructConfig, tyro.conf.arg(name="", prefix_name=False)] = ReconstructConfig()
    """The reconstruction's settings (its flags unprefixed: ``--checkpoint``, ``--reference``, ...); its
    ``outputs``, ``poses`` and ``pose_scale`` are not used here (``--oracle-poses`` gives the poses)."""


def held_out_objects(root: Path, split: str, max_objects: int = 0) -> list[Path]:
    """Object folders of ``split`` (the model's fixed split rule), in manifest order."""
    from polysense.model.training.data import DataConfig, split_of

    out = []
    for d in dataset_format.list_objects(root):
        meta = json.loads((d / "meta.json").read_text()) if (d / "meta.json").is_file() else {}
        if split == "all" or split_of(meta, DataConfig()) == split:
            out.append(d)
    return out[:max_objects] if max_objects else out


def view_order(uid: str, n_views: int, seed: int) -> np.ndarray:
    """The fixed permutation of an object's views (first n = the n-view input)."""
    return np.random.default_rng([seed, zlib.crc32(uid.encode())]).permutation(n_views)


def _gt_mesh(obj_dir: Path, meta: dict):
    import trimesh

    name = meta.get("files", {}).get("mesh", meta.get("ground_truth_mesh", "mesh.ply"))
    path = obj_dir / name
    if not path.is_file():
        raise ValueError(f"evaluate.py: {obj_dir}: ground-truth mesh {name} not found")
    return trimesh.load(path, force="mesh", process=False)


def evaluate_object(rec, obj_dir: Path, view_counts: tuple[int, ...], cfg: EvalConfig) -> list[dict]:
    """One record per view count for one object folder (see the module docstring)."""
    from polysense.model.reconstruction.reconstruct import result_mesh
    from polysense.model.training.data import DataConfig, load_object

    meta = json.loads((obj_dir / "meta.json").read_text()) if (obj_dir / "meta.json").is_file() else {}
    size = rec.model_config.image_size
    obj = load_object(obj_dir, DataConfig(image_size=size))
    cams, files = dataset_format.read_cameras(obj_dir)
    mesh = _gt_mesh(obj_dir, meta)
    rng = np.random.default_rng([cfg.seed, zlib.crc32(obj.uid.encode()), 1])
    gt_pts, gt_nrm = M.sample_mesh_points(mesh, cfg.points, rng)
    object_size = float((mesh.bounds[1] - mesh.bounds[0]).max())
    order = view_order(obj.uid, len(files), cfg.seed)
    records = []
    for n in view_counts:
        if n > len(order):
            continue
        ids = [int(i) for i in order[:n]]
        t0 = time.perf_counter()
        given = frames.ref_from_cam(obj.world_from_cam[ids[0]], obj.world_from_cam[ids]) if cfg.oracle_poses else None
        given_K = np.stack([cams[i].K_px for i in ids]) if cfg.oracle_poses else None  # the whole camera is known
        result = rec.reconstruct([obj_dir / files[i]["rgb"] for i in ids], cam0_from_cam=given, K_px=given_K)
        t_rec = time.perf_counter() - t0
        # --- alignment from the reference view's per-pixel correspondences, refined by ICP on the merged samples
        ref = result.reference_view  # the output frame's view (consensus choice; 0 with --reference first)
        v0 = ids[ref]
        gt_d0 = obj.depth_z[v0]
        fg0 = np.isfinite(gt_d0)
        gt_corr = frames.depth_z_to_points_world(np.where(fg0, gt_d0, 0.0), obj.K_px[v0], obj.world_from_cam[v0])[fg0]
        pred_corr = result.output.points_cam0[0, 0].double().cpu().numpy()[fg0]
        ok = np.isfinite(pred_corr).all(1)
        empty = len(result.gaussians) == 0  # e.g. masks that disagree carve every Gaussian away: scored as F 0
        if empty:
            merged_pts = merged_nrm = None
            sim = M.umeyama(pred_corr[ok], gt_corr[ok]) if ok.sum() >= 3 else np.eye(4)
        else:
            merged_pts, merged_nrm = M.sample_gaussian_points(result.gaussians, cfg.points, rng)
            sim = (
                M.align_prediction(pred_corr, gt_corr, merged_pts, gt_pts)
                if fg0.sum() >= 3
                else M.align_without_correspondences(merged_pts, gt_pts)
            )
        if cfg.oracle_poses:  # the output frame is view 0's given camera, in the poses' units: nothing to fit
            strict_sim = np.asarray(obj.world_from_cam[ids[0]], np.float64)
        else:  # no ICP: the strict score
            strict_sim = M.umeyama(pred_corr[ok], gt_corr[ok]) if ok.sum() >= 3 else None
        scale = M.similarity_scale(sim)
        rot = sim[:3, :3] / scale
        rec_out: dict = {"uid": obj.uid, "family": meta.get("family", obj.family), "categories": list(meta.get("categories", obj.categories)),
                         "shape_tags": list(meta.get("shape_tags", [])), "views": n, "view_ids": ids, "reference_view": ref,
                         "count_merged": len(result.gaussians), "count_pixel": len(result.pixel_gaussians), "alignment_scale": scale,
                         "strict_alignment": "view 0's given camera" if cfg.oracle_poses else "pixels"}  # fmt: skip
        # --- point-set scores for the three outputs
        # the pixel-aligned output as ``reconstruct --no-merge`` writes it: placed views and queries only
        pg = result.pixel_gaussians
        placed = torch.from_numpy(result.view_trusted)[pg.view_index.clamp_min(0)] | (pg.view_index < 0)
        pixel = pg.index((pg.opacities >= 0.02) & placed)
        t0 = time.perf_counter()
        try:
            pred_mesh = result_mesh(result, cfg.reconstruct.mesh)
        except ValueError as exc:  # e.g. no predicted foreground: score the mesh as missing, keep going
            pred_mesh, rec_out["mesh_error"] = None, str(exc)
        t_mesh = time.perf_counter() - t0
        has_mesh = pred_mesh is not None and len(pred_mesh.faces) > 0
        clouds = {"merged": merged_pts, "pixel": M.sample_gaussian_points(pixel, cfg.points, rng)[0] if len(pixel) else None,
                  "mesh": M.sample_mesh_points(pred_mesh, cfg.points, rng)[0] if has_mesh else None}  # fmt: skip
        rec_out["merged_empty"] = empty
        for name, pts in clouds.items():
            if name == "merged" and empty:  # nothing came out: a failure, counted in every mean as F 0
                rec_out[name], rec_out[f"{name}_strict"] = missing_output_scores(), missing_output_scores()
                continue
            if pts is None:
                rec_out[name] = rec_out[f"{name}_strict"] = None
                continue
            rec_out[name] = M.chamfer_fscore(M.apply_similarity(sim, pts), gt_pts, object_size)
            rec_out[f"{name}_strict"] = (
                None
                if strict_sim is None
                else M.chamfer_fscore(M.apply_similarity(strict_sim, pts), gt_pts, object_size)
            )
        if not empty:
            rec_out["merged"].update(
                M.normal_stats(
                    M.cloud_normal_errors_deg(M.apply_similarity(sim, merged_pts), merged_nrm @ rot.T, gt_pts, gt_nrm)
                )
            )
        # --- per-pixel normals, depth, cameras
        errs, depth_rows = [], []
        for k, vi in enumerate(ids):
            fg = np.isfinite(obj.depth_z[vi])
            n_pred_world = result.normals_cam0[k][fg].astype(np.float64) @ rot.T
            errs.append(M.normal_angle_errors_deg(n_pred_world, obj.normal_world[vi][fg].astype(np.float64)))
            depth_rows.append(M.depth_metrics(result.depth_z[k], obj.depth_z[vi], fg))
        rec_out["pixel_normals"] = M.normal_stats(np.concatenate(errs))
        rec_out["depth"] = {key: float(np.nanmean([d[key] for d in depth_rows])) for key in depth_rows[0]}
        gt_c0c = frames.ref_from_cam(obj.world_from_cam[v0], obj.world_from_cam[ids])
        first = [ref] + [k for k in range(n) if k != ref]  # camera_errors skips its row 0 (the identity)
        rec_out["camera"] = M.camera_errors(result.cam0_from_cam[first], gt_c0c[first], scale=scale)
        # symmetry-blind pose score: view k's *true* surface (GT depth) placed with the predicted pose and the
        # GT-fitted similarity; its median distance to the GT surface / object size (0 for a perfect pose, and
        # for any pose a symmetric object cannot tell apart from it)
        reg = []
        for k, vi in enumerate(ids):
            if k == ref:
                continue
            fgk = np.isfinite(obj.depth_z[vi])
            if fgk.sum() < 3:
                continue
            own = frames.depth_z_to_points_cam_cv(np.where(fgk, obj.depth_z[vi], 0.0), obj.K_px[vi])[fgk] / scale
            placed = M.apply_similarity(sim, frames.transform_points(result.cam0_from_cam[k], own))
            reg.append(float(np.median(M.nearest_distances(placed, gt_pts)[0])) / object_size)
        rec_out["camera"]["registration_error"] = float(np.mean(reg)) if reg else None
        rec_out["views_left_out"] = int((~result.view_trusted).sum())
        rec_out["timings_s"] = {
            **{k: float(v) for k, v in result.timings_s.items()},
            "reconstruct_wall": t_rec,
            "mesh": t_mesh,
        }
        records.append(rec_out)
    return records


def missing_output_scores(taus: tuple[float, ...] = M.DEFAULT_TAUS) -> dict:
    """The scores of an empty output: precision, recall and F 0 at every tau, distances undefined (None: means
    of F count the failure as 0, means of distances leave it out)."""
    out = {"chamfer": None, "accuracy": None, "completeness": None, "normal_mean_deg": None}
    for tau in taus:
        out.update({f"precision@{tau:g}": 0.0, f"recall@{tau:g}": 0.0, f"fscore@{tau:g}": 0.0})
    return out


def _mean(vals) -> float | None:
    vals = [v for v in vals if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def aggregate(records: list[dict], key_fn=lambda r: [r["views"]]) -> dict:
    """Mean scores grouped by ``key_fn(record)`` (a list of group keys per record)."""
    groups: dict = {}
    for r in records:
        for k in key_fn(r):
            groups.setdefault(k, []).append(r)
    out = {}
    for k, rs in sorted(groups.items(), key=lambda kv: str(kv[0])):
        row = {
            "runs": len(rs),
            "count_merged": _mean([r["count_merged"] for r in rs]),
            "count_pixel": _mean([r["count_pixel"] for r in rs]),
        }
        for name in OUTPUTS:
            for m in ("chamfer", "fscore@0.01", "fscore@0.02", "fscore@0.05"):
                row[f"{name}_{m}"] = _mean([r[name][m] if r[name] else None for r in rs])
            for m in ("fscore@0.02", "fscore@0.05"):
                row[f"{name}_strict_{m}"] = _mean(
                    [r[f"{name}_strict"][m] if r.get(f"{name}_strict") else None for r in rs]
                )
        row["normal_mean_deg"] = _mean([r["merged"]["normal_mean_deg"] for r in rs])
        row["pixel_normal_mean_deg"] = _mean([r["pixel_normals"]["normal_mean_deg"] for r in rs])
        row["pixel_normal_pct_11.25"] = _mean([r["pixel_normals"]["normal_pct_11.25"] for r in rs])
        row["abs_rel"] = _mean([r["depth"]["abs_rel"] for r in rs])
        row["delta_1.25"] = _mean([r["depth"]["delta_1.25"] for r in rs])
        row["rot_err_deg"] = _mean([r["camera"].get("rotation_error_deg_mean") for r in rs])
        row["trans_err"] = _mean([r["camera"].get("translation_error_mean") for r in rs])
        row["reg_err"] = _mean([r["camera"].get("registration_error") for r in rs])
        row["views_left_out"] = _mean([r.get("views_left_out", 0) for r in rs])
        row["time_s"] = _mean([r["timings_s"]["reconstruct_wall"] for r in rs])
        row["mesh_time_s"] = _mean([r["timings_s"]["mesh"] for r in rs])
        out[str(k)] = row
    return out


def _fmt(v, digits=3) -> str:
    return "–" if v is None else (f"{v:.{digits}f}" if isinstance(v, float) else str(v))


def markdown_report(summary: dict) -> str:
    cols = [("runs", 0), ("count_pixel", 0), ("count_merged", 0), ("merged_chamfer", 4), ("merged_fscore@0.01", 3), ("merged_fscore@0.02", 3),
            ("merged_fscore@0.05", 3), ("merged_strict_fscore@0.02", 3), ("merged_strict_fscore@0.05", 3), ("pixel_fscore@0.05", 3),
            ("mesh_chamfer", 4), ("mesh_fscore@0.05", 3), ("mesh_strict_fscore@0.05", 3), ("normal_mean_deg", 1),
            ("pixel_normal_mean_deg", 1), ("abs_rel", 3), ("delta_1.25", 3), ("rot_err_deg", 1), ("trans_err", 3), ("reg_err", 3), ("views_left_out", 2), ("time_s", 3)]  # fmt: skip
    lines = ["# polysense eval", "", f"Dataset `{summary['config']['dataset']}`, checkpoint `{summary['config']['reconstruct']['checkpoint']}`, split `{summary['config']['split']}`, "
             f"{summary['objects']} objects. Protocol: `polysense/model/evaluation/metrics.py` and `model/evaluation/evaluate.py` docstrings; `*_strict_*`: the reference-pixel similarity alone, no ICP" + (" (with `--oracle-poses`: view 0's given camera, nothing fitted)." if summary["config"].get("oracle_poses") else "."), ""]  # fmt: skip
    for title, key in (
        ("Per number of input views", "by_views"),
        ("Per material category", "by_category"),
        ("Per family", "by_family"),
        ("Per shape tag", "by_shape_tag"),
    ):
        table = summary[key]
        if not table:
            continue
        lines += [
            f"## {title}",
            "",
            "| group | " + " | ".join(c for c, _ in cols) + " |",
            "|---|" + "---:|" * len(cols),
        ]
        for g, row in table.items():
            lines.append(
                f"| {g} | "
                + " | ".join(
                    _fmt(row[c], d) if not isinstance(row[c], float) or d else _fmt(round(row[c]), 0) for c, d in cols
                )
                + " |"
            )
        lines.append("")
    return "\n".join(lines)


def write_charts(summary: dict, records: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    bv = summary["by_views"]
    views = [int(k) for k in bv]
    fig, ax = plt.subplots(figsize=(5, 4))
    for name in OUTPUTS:
        for tau, style in (("0.02", "--"), ("0.05", "-")):
            ax.plot(
                views,
                [bv[str(v)][f"{name}_fscore@{tau}"] or np.nan for v in views],
                style,
                marker="o",
                label=f"{name} F@{tau}",
            )
    ax.set(xlabel="input views", ylabel="F-score", xscale="log", title="F-score vs views")
    ax.set_xticks(views, [str(v) for v in views])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # only the view counts as tick labels
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fscore_vs_views.png", dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(views, [bv[str(v)]["count_pixel"] for v in views], "o-", label="pixel-aligned")
    ax.plot(views, [bv[str(v)]["count_merged"] for v in views], "s-", label="merged")
    ax.set(xlabel="input views", ylabel="Gaussians", xscale="log", yscale="log", title="Gaussian count vs views")
    ax.set_xticks(views, [str(v) for v in views])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "count_vs_views.png", dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 4))
    for v in views:
        rs = [r for r in records if r["views"] == v]
        ax.scatter(
            [r["timings_s"]["reconstruct_wall"] for r in rs],
            [r["merged"]["fscore@0.05"] for r in rs],
            label=f"{v} views",
            s=14,
        )
    ax.set(xlabel="reconstruction time (s)", ylabel="merged F@0.05", title="accuracy vs runtime")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "accuracy_vs_runtime.png", dpi=100)
    plt.close(fig)


def run_eval(cfg: EvalConfig, reconstructor=None) -> dict:
    """Evaluate and write the outputs; ``reconstructor`` overrides loading ``cfg.reconstruct.checkpoint``."""
    from polysense.model.reconstruction.reconstruct import Reconstructor

    objs = held_out_objects(Path(cfg.dataset), cfg.split, cfg.max_objects)
    if not objs:
        raise ValueError(f"evaluate.py: {cfg.dataset}: no finished objects in split {cfg.split!r}")
    if reconstructor is None:
        reconstructor = Reconstructor(cfg.reconstruct)
    rec = reconstructor
    records = []
    for d in objs:
        records.extend(evaluate_object(rec, d, tuple(cfg.view_counts), cfg))
    summary = {
        "config": {
            **{
                k: (str(v) if isinstance(v, Path) else v)
                for k, v in dataclasses.asdict(cfg).items()
                if k != "reconstruct"
            },
            "reconstruct": cfg.reconstruct.to_dict(),
        },
        "objects": len(objs),
        "by_views": aggregate(records),
        "by_category": aggregate(records, lambda r: r["categories"]),
        "by_family": aggregate(records, lambda r: [r["family"]] if r["family"] else []),
        "by_shape_tag": aggregate(records, lambda r: r["shape_tags"]),
    }
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    dataset_format.write_json_atomic(out / "eval.json", {**summary, "records": records})
    (out / "eval.md").write_text(markdown_report(summary))
    write_charts(summary, records, out)
    return {**summary, "records": records}


def cli_main(argv: list[str] | None = None) -> int:
    import tyro

    cfg = tyro.cli(EvalConfig, args=argv, description=__doc__.splitlines()[0])
    summary = run_eval(cfg)
    print(markdown_report(summary))
    return 0
