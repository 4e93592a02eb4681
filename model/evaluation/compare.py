"""``polysense compare``: polysense against the field on the same objects and views, scored strictly.

    polysense compare --dataset D [--methods ball hull-gt ...] [--views 1 2 4 8] --out DIR
    polysense compare --suite stability [--quick] --out DIR

For every finished object of ``--dataset`` (``--split``, default all) and every view count n, the first n
views of the evaluation's fixed permutation (:func:`polysense.model.evaluation.evaluate.view_order`: the
n-view set contains the n/2-view set) are given to every method (:mod:`polysense.model.evaluation.baselines`,
each reading only the oracle data it declares) and its output is scored twice
(:mod:`polysense.model.evaluation.strict_score`): strictly (only the similarity its reference view fixes, no
ICP) and after ICP, at F@0.05 / F@0.02 x the object size, against 16,384 area-uniform samples of the
ground-truth mesh. Methods run one after another in this process (torch on ``--threads`` threads), so their
seconds are comparable within a run (see ``polysense_model.py`` for the three methods sharing one
reconstruction).

Resumable per object: ``DIR/objects/<uid>.json`` holds that object's records; a rerun skips every (method,
views) already recorded under the same scoring settings and runs only what is missing (e.g. a method added
to ``--methods``). Outputs: ``compare.json`` (config, records, aggregates), ``compare.md`` (the command, the
tables, the failure table), ``accuracy_vs_time.png`` (strict F@0.05 and F@0.02 against seconds per object,
one marker per method x view count, the Pareto front), ``fscore_vs_views.png`` (one line per method). A run
with no result (crash, no model, empty or non-finite output) scores 0 in the means that count failures
("all runs") and is left out of the means over scored runs; both are reported.

``--suite stability`` runs the stability suite instead (:mod:`polysense.model.evaluation.stability`). The
command itself is ``polysense.cli.compare`` (it also generates the suite's datasets, which the model may not).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shlex
import sys
import time
import zlib
from pathlib import Path
from typing import Literal

import numpy as np

from polysense.core import dataset_format
from polysense.model.evaluation.baselines import DEFAULT_METHODS, METHODS, BaselineInput, Baselines
from polysense.model.evaluation.strict_score import GroundTruth, evaluate_output, is_failure

SCORING_VERSION = 2
"""Bumped when the scoring changes, so resumed per-object records from older scoring are recomputed."""


@dataclasses.dataclass(frozen=True)
class CompareConfig:
    """``polysense compare`` options."""

    dataset: Path | None = None
    """Dataset root (generator output; sensors rgb, depth, mask). Not needed with ``--suite stability``."""
    out: Path = Path("compare_out")
    """Folder for compare.json, compare.md, the charts and objects/<uid>.json."""
    methods: tuple[str, ...] = DEFAULT_METHODS
    """Methods to run (polysense.model.evaluation.baselines.METHODS)."""
    views: tuple[int, ...] = (1, 2, 4, 8)
    """Numbers of input views."""
    split: str = "all"
    """Objects to use: "all", or the model's "val" / "train" split rule."""
    max_objects: int = 0
    """Only the first N objects (0 = all)."""
    points: int = 16384
    """Ground-truth mesh samples, and the cap on scored predicted points."""
    seed: int = 0
    """Seed of the view permutations and the point sampling (as polysense eval)."""
    icp_iters: int = 5
    """ICP iterations of the ICP score (polysense eval's alignment)."""
    checkpoint: Path | None = None
    """polysense weights (.safetensors); None = the shipped checkpoint."""
    device: str = "cpu"
    threads: int = 1
    """torch threads (and COLMAP's): one keeps timings steady on a shared machine."""
    hull_resolution: int = 128
    """Visual-hull grid (hull-gt and hull)."""
    tsdf_resolution: int = 128
    """tsdf-gt grid."""
    suite: Literal["none", "stability"] = "none"
    """"stability": the stability suite (generated conditions; --dataset is not used)."""
    quick: bool = False
    """Stability suite: the CI form (2 objects per condition)."""
    suite_data: Path = Path("data/stability")
    """Stability suite: where its generated datasets go (reused when already there)."""
    suite_objects: int = 0
    """Stability suite: objects per condition (0 = 6, or 2 with --quick)."""
    progress: bool = True


# --- dataset objects --------------------------------------------------------------------------------


@dataclasses.dataclass
class DatasetObject:
    """One object's views at the dataset's resolution and its ground-truth mesh (world frame)."""

    uid: str
    family: str
    categories: list[str]
    shape_tags: list[str]
    rgb: np.ndarray  # [V,H,W,3] float32 sRGB in [0, 1]
    alpha: np.ndarray | None  # [V,H,W] float32 (None: opaque images, e.g. after JPEG)
    depth_z: np.ndarray  # [V,H,W] float32, +inf on background
    K_px: np.ndarray  # [V,3,3]
    world_from_cam: np.ndarray  # [V,4,4] OpenCV
    mesh: object  # trimesh.Trimesh, world frame

    @property
    def masks(self) -> np.ndarray:
        return np.isfinite(self.depth_z) & (self.depth_z > 0)


def load_object(obj_dir: Path) -> DatasetObject:
    """Read every view (RGBA PNG, depth EXR) of a generator object folder at its own resolution."""
    from PIL import Image

    from polysense.core import exr_io
    from polysense.model.evaluation.evaluate import _gt_mesh

    obj_dir = Path(obj_dir)
    meta = json.loads((obj_dir / "meta.json").read_text()) if (obj_dir / "meta.json").is_file() else {}
    cams, files = dataset_format.read_cameras(obj_dir)
    rgb, alpha, depth = [], [], []
    for f in files:
        if "rgb" not in f or "depth" not in f:
            raise ValueError(f"compare.py: {obj_dir}/cameras.json: every view needs 'rgb' and 'depth' files")
        with Image.open(obj_dir / f["rgb"]) as im:
            rgba = np.asarray(im.convert("RGBA"), np.float32) / 255.0
        rgb.append(rgba[..., :3])
        alpha.append(rgba[..., 3])
        depth.append(exr_io.read_depth_exr(obj_dir / f["depth"]).astype(np.float32))
    return DatasetObject(
        uid=str(meta.get("uid", obj_dir.name)),
        family=str(meta.get("family", "")),
        categories=list(meta.get("categories", [])),
        shape_tags=list(meta.get("shape_tags", [])),
        rgb=np.stack(rgb),
        alpha=np.stack(alpha),
        depth_z=np.stack(depth),
        K_px=np.stack([c.K_px for c in cams]),
        world_from_cam=np.stack([c.world_from_cam for c in cams]),
        mesh=_gt_mesh(obj_dir, meta),
    )


def gt_points(obj: DatasetObject, n: int, seed: int) -> np.ndarray:
    """The protocol's ground-truth samples [n,3] (the same rng as polysense eval)."""
    from polysense.model.evaluation.metrics import sample_mesh_points

    return sample_mesh_points(obj.mesh, n, np.random.default_rng([seed, zlib.crc32(obj.uid.encode()), 1]))[0]


def inputs_for(
    obj: DatasetObject, ids: list[int], points_gt: np.ndarray, seed: int
) -> tuple[BaselineInput, GroundTruth]:
    """The methods' input and the scorer's ground truth for views ``ids`` (in that order) of ``obj``."""
    ids = list(ids)
    centres = np.linalg.norm(obj.world_from_cam[:, :3, 3], axis=1)  # the object sits at the origin
    views = BaselineInput(
        rgb=obj.rgb[ids],
        K_px=obj.K_px[ids],
        alpha=None if obj.alpha is None else obj.alpha[ids],
        masks=obj.masks[ids],
        world_from_cam=obj.world_from_cam[ids],
        depth_z=obj.depth_z[ids],
        camera_distance=float(centres.mean()),
        uid=obj.uid,
        seed=seed,
    )
    size = float((obj.mesh.bounds[1] - obj.mesh.bounds[0]).max())
    return views, GroundTruth(points_gt, obj.world_from_cam[ids], obj.K_px[ids], obj.depth_z[ids], size)


# --- running ----------------------------------------------------------------------------------------


def make_baselines(cfg: CompareConfig) -> Baselines:
    from polysense.model.evaluation.baselines.colmap_sfm import ColmapConfig
    from polysense.model.evaluation.baselines.polysense_model import PolysenseConfig
    from polysense.model.evaluation.baselines.tsdf_gt import TsdfGtConfig
    from polysense.model.evaluation.baselines.visual_hull import HullConfig

    hull = HullConfig(resolution=cfg.hull_resolution)
    ps = PolysenseConfig(checkpoint=None if cfg.checkpoint is None else str(cfg.checkpoint), device=cfg.device,
                         points=cfg.points, hull=hull)  # fmt: skip
    return Baselines(ps, hull_config=hull, colmap_config=ColmapConfig(num_threads=cfg.threads),
                     tsdf_config=TsdfGtConfig(resolution=cfg.tsdf_resolution, points=cfg.points))  # fmt: skip


def scoring_key(cfg: CompareConfig) -> dict:
    """Settings a resumed record must share to be reused."""
    return {"version": SCORING_VERSION, "points": cfg.points, "seed": cfg.seed, "icp_iters": cfg.icp_iters,
            "hull_resolution": cfg.hull_resolution, "tsdf_resolution": cfg.tsdf_resolution,
            "checkpoint": None if cfg.checkpoint is None else str(cfg.checkpoint)}  # fmt: skip


def run_one(baselines: Baselines, method: str, views: BaselineInput, gt: GroundTruth, cfg: CompareConfig) -> dict:
    """One method on one view set: the output's status, time and both scores (JSON-ready)."""
    out = baselines.run(method, views)
    rng = np.random.default_rng([cfg.seed, zlib.crc32(views.uid.encode()), views.views, zlib.crc32(method.encode())])
    try:
        scores = evaluate_output(out, gt, rng, cfg.points, cfg.icp_iters)
    except Exception as exc:  # a scoring crash (e.g. non-finite points after alignment) is a failed run
        scores = {"points": len(out.points), "strict": None, "icp": None,
                  "alignment": {"method": "error", "detail": f"{type(exc).__name__}: {exc}"}}  # fmt: skip
    return {
        "method": method,
        "views": views.views,
        "status": out.status,
        "detail": out.detail,
        "seconds": float(out.seconds),
        "seconds_note": out.seconds_note,
        "frame": out.frame,
        "reference_view": int(out.reference_view),
        **scores,
        "failure": is_failure(out.status, scores["strict"]),
        "extra": _jsonable(out.extra),
    }


def _jsonable(d):
    return json.loads(json.dumps(d, default=dataset_format._json_default))


def object_records(
    baselines: Baselines,
    obj: DatasetObject,
    jobs: list[tuple[str, int, list[int]]],
    cfg: CompareConfig,
    path: Path,
    meta: dict,
    bar=None,
    condition: str = "",
    counts: dict | None = None,
) -> list[dict]:
    """Records of ``jobs`` = (method, views, view ids) on one object, resuming from / saving to ``path``;
    ``counts["resumed"]`` / ``counts["ran"]`` are incremented when given."""
    key = scoring_key(cfg)
    saved = json.loads(path.read_text()) if path.is_file() else {}
    records = saved.get("records", []) if saved.get("scoring") == key else []
    have = {(r["method"], r["views"], r.get("condition", "")) for r in records}
    todo = [j for j in jobs if (j[0], j[1], condition) not in have]
    if counts is not None:
        counts["resumed"] = counts.get("resumed", 0) + len(jobs) - len(todo)
        counts["ran"] = counts.get("ran", 0) + len(todo)
    if bar is not None:
        bar.update(len(jobs) - len(todo))
    if todo:
        pts = gt_points(obj, cfg.points, cfg.seed)
        for method, n, ids in todo:
            if bar is not None:
                bar.set_postfix_str(f"{obj.uid} {method} {n}v")
            views, gt = inputs_for(obj, ids, pts, cfg.seed)
            rec = run_one(baselines, method, views, gt, cfg)
            rec.update({"uid": obj.uid, "family": obj.family, "categories": obj.categories, "shape_tags": obj.shape_tags,
                        "view_ids": [int(i) for i in ids], "condition": condition, "git_commit": git_commit()})  # fmt: skip
            records.append(rec)
            path.parent.mkdir(parents=True, exist_ok=True)
            dataset_format.write_json_atomic(path, {"uid": obj.uid, **meta, "scoring": key, "records": records})
            if bar is not None:
                bar.update(1)
    wanted = {(j[0], j[1]) for j in jobs}
    return [r for r in records if (r["method"], r["views"]) in wanted and r.get("condition", "") == condition]


def run_compare(cfg: CompareConfig, baselines: Baselines | None = None) -> dict:
    """``polysense compare`` on ``cfg.dataset``; writes the outputs and returns the summary with its records."""
    from tqdm import tqdm

    from polysense.model.evaluation import compare_report as report
    from polysense.model.evaluation.evaluate import held_out_objects, view_order

    unknown = [m for m in cfg.methods if m not in METHODS]
    if unknown:
        raise ValueError(f"compare.py: unknown methods {unknown}; known: {', '.join(METHODS)}")
    if cfg.dataset is None:
        raise ValueError("compare.py: --dataset is required (or --suite stability)")
    _set_threads(cfg.threads)
    objs = held_out_objects(Path(cfg.dataset), cfg.split, cfg.max_objects)
    if not objs:
        raise ValueError(f"compare.py: {cfg.dataset}: no finished objects in split {cfg.split!r}")
    baselines = baselines or make_baselines(cfg)
    baselines.warm_up(cfg.methods)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    n_jobs = len(objs) * len(cfg.views) * len(cfg.methods)
    bar = tqdm(total=n_jobs, unit="run", desc="compare", disable=not cfg.progress, dynamic_ncols=True)
    records: list[dict] = []
    counts = {"resumed": 0, "ran": 0}
    t0 = time.perf_counter()
    for d in objs:
        obj = load_object(d)
        order = view_order(obj.uid, len(obj.rgb), cfg.seed)
        jobs = [(m, n, [int(i) for i in order[:n]]) for n in cfg.views if n <= len(order) for m in cfg.methods]
        records += object_records(baselines, obj, jobs, cfg, out / "objects" / f"{obj.uid}.json",
                                  {"dataset": str(cfg.dataset)}, bar, counts=counts)  # fmt: skip
    bar.close()
    summary = {
        "command": command_line(),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items()},
        "objects": len(objs),
        "seconds_total": time.perf_counter() - t0,
        "runs": counts,
        "record_commits": record_commits(records),
        "method_seconds_total": float(sum(r["seconds"] for r in records)),
        "environment": environment(),
        "methods": {m: METHODS[m].description for m in cfg.methods},
        "by_method_views": report.aggregate(records, lambda r: (r["method"], r["views"])),
    }
    dataset_format.write_json_atomic(out / "compare.json", {**summary, "records": records})
    (out / "compare.md").write_text(report.compare_markdown(summary, records, cfg.methods, cfg.views))
    report.write_compare_charts(summary, cfg.methods, cfg.views, out)
    return {**summary, "records": records}


def record_commits(records: list[dict]) -> dict:
    """{commit: number of records computed at it} (resumed records keep the commit they were computed at)."""
    out: dict = {}
    for r in records:
        out[str(r.get("git_commit"))] = out.get(str(r.get("git_commit")), 0) + 1
    return out


def _set_threads(n: int) -> None:
    try:
        import torch

        torch.set_num_threads(int(n))
    except ImportError:  # pragma: no cover - torch is in the model extra
        pass


def command_line() -> str:
    """The command as typed (``polysense compare ...``), for the top of compare.md."""
    args = sys.argv[1:]
    if args and args[0] == "compare":
        args = args[1:]
    return "polysense compare " + " ".join(shlex.quote(a) for a in args)


@functools.cache
def git_commit() -> str | None:
    """Short hash of the checkout's HEAD (None outside a git checkout): the code a record came from."""
    import subprocess

    try:
        repo = Path(__file__).resolve().parents[2]
        rev = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    except OSError:
        return None
    return rev.stdout.strip() or None


def environment() -> dict:
    import os
    import platform

    env = {"python": platform.python_version(), "cpus": os.cpu_count(), "machine": platform.machine(),
           "git_commit": git_commit()}  # fmt: skip
    for name in ("numpy", "torch", "pycolmap", "scipy"):
        try:
            mod = __import__(name)
            env[name] = getattr(mod, "__version__", "?")
        except ImportError:
            env[name] = None
    return env
