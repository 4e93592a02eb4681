"""Files of a reconstruction: :func:`reconstruct_files` writes what ``polysense reconstruct`` writes.

    polysense reconstruct a.png b.jpg -o out/ [--checkpoint PATH] [--max-gaussians N] [--no-merge] [--progress-jsonl]
    polysense reconstruct a.png b.png --dolp a_dolp.exr b_dolp.exr --aolp a_aolp.exr b_aolp.exr \
        --checkpoint model/checkpoints/polysense_small_pol.safetensors -o out/

A sensor checkpoint reads each view's sensor images too (:func:`view_sensors`: ``--dolp`` / ``--aolp`` /
``--lidar-depth``, one file per image, same order; model/reconstruction/views.py prepares them as training does).

Outputs: ``gaussians.ply`` (standard 3DGS layout), ``cameras.json`` (dataset convention; the world is the
reference camera's OpenCV frame, ``report.json``'s ``reference_view``), ``mesh.glb`` / ``mesh.ply`` (vertex
colours; :func:`result_mesh`: with registered poses the TSDF takes only the reference view's depth, with given
poses every view's), ``report.json`` (timings per stage, counts, peak memory, device, whether merging ran, each
view's registration (method, score, silhouette cost, trusted), the views left out, the checkpoint's sensors
and their input files, and the resolved :class:`ReconstructConfig`). With merging disabled or unavailable the
written PLY is the pixel-aligned + query set without Gaussians below opacity 0.02 (mostly background pixels).

This module is also the reconstruction's public face: :class:`ReconstructConfig` (config.py),
:func:`prepare_view` (views.py), :class:`Result` and :func:`result_mesh` (result.py) and the
:class:`Reconstructor` (reconstructor.py) are importable from here.
"""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from polysense.core import dataset_format
from polysense.core.image_io import image_size
from polysense.model import checkpoint as ckpt
from polysense.model.gaussians import GaussianSet
from polysense.model.reconstruction import known_poses
from polysense.model.reconstruction.config import OUTPUT_KINDS, ReconstructConfig
from polysense.model.reconstruction.mesh_extract import write_mesh
from polysense.model.reconstruction.reconstructor import Progress, Reconstructor, model_intrinsics
from polysense.model.reconstruction.result import Result, result_mesh
from polysense.model.reconstruction.views import ImageInput, PreparedView, ViewSensors, prepare_view

__all__ = [
    "OUTPUT_KINDS",
    "ImageInput",
    "PreparedView",
    "ReconstructConfig",
    "Reconstructor",
    "Result",
    "ViewSensors",
    "model_intrinsics",
    "prepare_view",
    "reconstruct_files",
    "result_mesh",
    "view_sensors",
    "write_ply",
]


def write_ply(path: Path, g: GaussianSet) -> Path:
    """3DGS PLY through polysense.core.gaussian_ply."""
    from polysense.core.gaussian_ply import write_gaussian_ply

    n = lambda t: t.detach().cpu().double().numpy()  # noqa: E731
    quats = n(g.quats_wxyz)
    quats = quats / np.linalg.norm(quats, axis=1, keepdims=True).clip(1e-12)
    return write_gaussian_ply(
        path,
        n(g.means),
        np.clip(n(g.scales), 1e-7, None),
        quats,
        np.clip(n(g.opacities), 1e-6, 1 - 1e-6),
        np.clip(n(g.colors_rgb), 0, 1),
    )


def view_sensors(
    n_images: int,
    dolp: Sequence[str | os.PathLike] = (),
    aolp: Sequence[str | os.PathLike] = (),
    lidar_depth: Sequence[str | os.PathLike] = (),
) -> list[ViewSensors] | None:
    """Per-image :class:`ViewSensors` from the CLI's file lists (each empty or one file per image, in the images'
    order); None when all are empty. A list of another length raises ValueError naming its flag and the counts."""
    lists = {"--dolp": list(dolp), "--aolp": list(aolp), "--lidar-depth": list(lidar_depth)}
    for flag, files in lists.items():
        if files and len(files) != n_images:
            raise ValueError(f"{flag}: {len(files)} files for {n_images} images (one per image, in the same order)")
    if not any(lists.values()):
        return None
    pick = lambda files, i: Path(files[i]) if files else None  # noqa: E731
    return [
        ViewSensors(
            dolp=pick(lists["--dolp"], i),
            aolp_rad=pick(lists["--aolp"], i),
            lidar_depth_z=pick(lists["--lidar-depth"], i),
        )
        for i in range(n_images)
    ]


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def reconstruct_files(
    image_paths: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    config: ReconstructConfig | None = None,
    progress: Progress | None = None,
    reconstructor: Reconstructor | None = None,
    sensors: Sequence[ViewSensors] | None = None,
) -> dict[str, str]:
    """Reconstruct ``image_paths`` into ``out_dir``; returns ``{output name: written path}`` (report included).

    ``sensors``: one :class:`ViewSensors` per image for a sensor checkpoint (:func:`view_sensors` makes them
    from file lists; see :meth:`Reconstructor.reconstruct`); their files are listed in cameras.json and the report.

    ``config``: every setting (None: ``reconstructor``'s, or the defaults); ``config.outputs`` says which files,
    ``config.poses`` / ``config.pose_scale`` give known poses (model/reconstruction/known_poses.py; with the
    file's intrinsics where it gives them for every image) instead of the registration. ``reconstructor``: an already loaded network to use (with ``config``'s settings when both are
    given: :meth:`Reconstructor.with_config`). ``report.json`` records the config."""
    if config is None:
        config = reconstructor.config if reconstructor is not None else ReconstructConfig()
    outputs, poses = config.outputs, config.poses
    progress = progress or (lambda stage, frac: None)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    progress("load_model", 0.0)
    rec = Reconstructor(config) if reconstructor is None else reconstructor.with_config(config)
    timings["load_model"] = time.perf_counter() - t0
    progress("load_model", 1.0)
    world_from_cam = None if poses is None else known_poses.read_world_from_cam(poses, image_paths)
    K_px = None
    if poses is not None:  # the file's intrinsics too, where it gives them for every image
        sizes = [image_size(p) for p in image_paths]  # headers only (the images are decoded once, later)
        K_px = known_poses.read_intrinsics(poses, image_paths, sizes)
    result = rec.reconstruct(
        [Path(p) for p in image_paths],
        progress,
        None if world_from_cam is None else known_poses.relative_poses(world_from_cam),
        config.fitted_pose_scale,
        sensors,
        K_px,
    )
    sensor_files = [_sensor_files(s) for s in (sensors or [None] * len(image_paths))]
    timings.update(result.timings_s)
    written: dict[str, str] = {}
    report_extra: dict = {}
    if world_from_cam is not None:
        report_extra["poses"] = {
            "file": str(poses),
            "pose_scale": rec.alignment_info[0]["pose_scale"],
            "world_from_cam0": world_from_cam[0].tolist(),
            "note": "outputs are in camera 0's OpenCV frame and the model's units: a point p "
            "is world_from_cam0 @ (p / pose_scale) in the file's world",
        }
    if "gaussians" in outputs:
        t0 = time.perf_counter()
        progress("write_gaussians", 0.0)
        written["gaussians"] = str(write_ply(out_dir / "gaussians.ply", result.gaussians))
        timings["write_gaussians"] = time.perf_counter() - t0
        progress("write_gaussians", 1.0)
    if "cameras" in outputs:
        t0 = time.perf_counter()
        files = {i: {"rgb": str(Path(p).resolve()), **sensor_files[i]} for i, p in enumerate(image_paths)}
        data = dataset_format.cameras_json(
            result.cameras,
            files,
            extra={
                "reference_view": result.reference_view,
                "placed_views": [int(i) for i in np.flatnonzero(result.view_trusted)],
                "world": f"input camera {result.reference_view}'s OpenCV frame ("
                + (
                    "given poses, translations x pose_scale"
                    if world_from_cam is not None
                    else "pose-free: only the views in placed_views are placed; the others carry the network's "
                    "own pose estimate, which is not reliable"
                )
                + ")",
            },
        )
        dataset_format.write_json_atomic(out_dir / "cameras.json", data)
        written["cameras"] = str(out_dir / "cameras.json")
        timings["write_cameras"] = time.perf_counter() - t0
    if "mesh" in outputs:
        t0 = time.perf_counter()
        progress("mesh", 0.0)
        try:
            mesh = result_mesh(result, config.mesh)
        except ValueError as exc:  # e.g. no foreground predicted: the Gaussians are still written
            report_extra["mesh_error"] = f"mesh extraction failed: {exc}"
        else:
            paths = write_mesh(mesh, out_dir)  # PLY in the reference camera's OpenCV frame, GLB in glTF axes
            written["mesh_glb"], written["mesh_ply"] = str(paths["glb"]), str(paths["ply"])
            report_extra["mesh_vertices"], report_extra["mesh_faces"] = len(mesh.vertices), len(mesh.faces)
        timings["mesh"] = time.perf_counter() - t0
        progress("mesh", 1.0)
    timings["total"] = time.perf_counter() - t_all
    n_pix = int((result.pixel_gaussians.view_index >= 0).sum())
    # named even with a ``reconstructor`` when given (the model worker passes both: it loaded that file)
    checkpoint_name = str(config.checkpoint or (ckpt.DEFAULT_CHECKPOINT if reconstructor is None else "<in memory>"))
    report = {
        "inputs": [str(p) for p in image_paths],
        "views": len(image_paths),
        **({"sensor_inputs": sensor_files} if sensors is not None else {}),
        "checkpoint": checkpoint_name,
        "sensors": list(rec.sensors),
        "model_image_size": rec.cfg.image_size,
        "device": str(rec.device),
        "torch_threads": torch.get_num_threads(),
        "merged": result.merged,
        "timings_s": timings,
        "reference_view": result.reference_view,
        **({"reference": rec.reference_info} if rec.reference_info else {}),
        "views_left_out": [int(i) for i in np.flatnonzero(~result.view_trusted)],
        "alignment": [
            {k: (round(v, 5) if isinstance(v, float) else v) for k, v in r.items()} for r in rec.alignment_info
        ],
        "counts": {
            "pixel_gaussians": n_pix,
            "query_gaussians": len(result.pixel_gaussians) - n_pix,
            "written_gaussians": len(result.gaussians),
        },
        "peak_memory_mb": _peak_rss_mb(),
        **report_extra,
        "config": config.to_dict(),
    }
    dataset_format.write_json_atomic(out_dir / "report.json", report)
    written["report"] = str(out_dir / "report.json")
    progress("done", 1.0)
    return written


def _sensor_files(sensors: ViewSensors | None) -> dict[str, str]:
    """``{key: absolute path}`` of one view's sensor images given as files (``dolp`` / ``aolp`` as the dataset's
    cameras.json names them, ``lidar_depth``)."""
    if sensors is None:
        return {}
    named = {"dolp": sensors.dolp, "aolp": sensors.aolp_rad, "lidar_depth": sensors.lidar_depth_z}
    return {k: str(Path(v).resolve()) for k, v in named.items() if isinstance(v, (str, os.PathLike))}
