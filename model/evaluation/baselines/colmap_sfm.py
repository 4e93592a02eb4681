"""``colmap``: real COLMAP structure from motion through pycolmap (``pip install 'polysense[baselines]'``).

Pipeline on the input images written as PNGs (composited over the model's fixed grey background) to a
temporary folder: SIFT feature extraction (CPU), exhaustive matching with geometric verification,
incremental mapping; the output is the largest model's **sparse** points. Dense MVS
(``pycolmap.patch_match_stereo``) needs a CUDA build of COLMAP, which the PyPI wheels are not
(``pycolmap.has_cuda`` is False), so it is not run: the sparse cloud is what this baseline scores.

Settings (:class:`ColmapConfig`) are COLMAP's defaults except where they rule out object captures of 2-8
small images outright: ``min_model_size`` 10 -> 2 (a model of fewer than 10 images would be discarded),
the initial pair's inliers 100 -> 30 and an added image's 30 -> 15 (a 128^2 render has ~100 SIFT features).
With ``known_intrinsics`` (default) COLMAP gets the true pinhole K, fixed in bundle adjustment, as a
camera's EXIF would give it; the pose-free polysense methods predict their own intrinsics.

Failure modes are results (``status``): "unavailable" (pycolmap not installed), "failed" with the reason
(fewer than 2 views; no features; no verified pair; no model), "partial" (k of N registered). Frame:
COLMAP's own ("arbitrary": arbitrary rotation, translation and scale), with the registered images' poses in
it; the strict score maps COLMAP's camera of view 0 onto the true one, so view 0 must be registered.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from polysense.model.evaluation.baselines.interface import BaselineInput, BaselineOutput

BACKGROUND_RGB = (0.5, 0.5, 0.5)  # the fixed grey the model composites over (polysense.model.training.data)


@dataclasses.dataclass(frozen=True)
class ColmapConfig:
    known_intrinsics: bool = True
    """Give COLMAP the true PINHOLE intrinsics (fixed); False: one SIMPLE_RADIAL camera it calibrates itself."""
    min_pair_inliers: int = 15
    """A pair counts as verified with this many inlier matches (COLMAP's ``min_num_inliers`` default)."""
    upsample: int = 1
    """Enlarge the images by this integer factor (bicubic) before SIFT, K scaled alike (1: as given)."""
    peak_threshold: float | None = None
    """SIFT peak threshold (None: COLMAP's default, 0.0067)."""
    min_model_size: int = 2
    init_min_num_inliers: int = 30
    abs_pose_min_num_inliers: int = 15
    num_threads: int = 1
    random_seed: int = 0
    max_points: int = 200_000


def _import_pycolmap():
    try:
        import pycolmap
    except ImportError as exc:
        raise ImportError("colmap baseline needs pycolmap: pip install 'polysense[baselines]'") from exc
    return pycolmap


def composited_uint8(rgb: np.ndarray, alpha: np.ndarray | None) -> np.ndarray:
    """[H,W,3] float sRGB (+ alpha [H,W]) -> uint8 [H,W,3] over :data:`BACKGROUND_RGB`."""
    rgb = np.clip(np.nan_to_num(np.asarray(rgb, np.float64)), 0, 1)
    if alpha is not None:
        a = np.clip(np.asarray(alpha, np.float64), 0, 1)[..., None]
        rgb = rgb * a + np.asarray(BACKGROUND_RGB) * (1 - a)
    return np.round(rgb * 255).astype(np.uint8)


def _world_from_cam(image) -> np.ndarray:
    """OpenCV world_from_cam [4,4] of a registered pycolmap Image (COLMAP cameras use OpenCV axes)."""
    cfw = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    T = np.eye(4)
    T[:3, :] = np.asarray(cfw.matrix(), np.float64)
    return np.linalg.inv(T)


def run(views: BaselineInput, cfg: ColmapConfig = ColmapConfig()) -> BaselineOutput:
    """SfM on the views; see the module docstring."""
    try:
        pycolmap = _import_pycolmap()
    except ImportError as exc:
        return BaselineOutput.failure("unavailable", str(exc), frame="arbitrary")
    n = views.views
    if n < 2:
        return BaselineOutput.failure("failed", "structure from motion needs at least 2 views", frame="arbitrary")
    from PIL import Image

    pycolmap.logging.minloglevel = 2  # errors only: glog's INFO lines would bury the progress bar
    names = [f"view_{i:03d}.png" for i in range(n)]
    with tempfile.TemporaryDirectory(prefix="polysense-colmap-") as tmp:
        tmp = Path(tmp)
        (tmp / "images").mkdir()
        for i, name in enumerate(names):
            a = None if views.alpha is None else views.alpha[i]
            im = Image.fromarray(composited_uint8(views.rgb[i], a))
            if cfg.upsample > 1:
                im = im.resize((im.width * cfg.upsample, im.height * cfg.upsample), Image.BICUBIC)
            im.save(tmp / "images" / name)
        db_path = tmp / "database.db"
        reader = pycolmap.ImageReaderOptions()
        if cfg.known_intrinsics:
            K = np.asarray(views.K_px[0], np.float64) * [[cfg.upsample], [cfg.upsample], [1.0]]
            if not np.allclose(views.K_px, views.K_px[:1]):
                return BaselineOutput.failure("failed", "known_intrinsics needs one K for all views", frame="arbitrary")
            reader.camera_model = "PINHOLE"
            reader.camera_params = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads, extraction.use_gpu = cfg.num_threads, False
        if cfg.peak_threshold is not None:
            extraction.sift.peak_threshold = cfg.peak_threshold
        pycolmap.extract_features(
            db_path,
            tmp / "images",
            image_names=names,
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads, matching.use_gpu = cfg.num_threads, False
        pycolmap.match_exhaustive(db_path, matching_options=matching, device=pycolmap.Device.cpu)
        db = pycolmap.Database.open(db_path)
        try:
            ids = {im.name: im.image_id for im in db.read_all_images()}
            keypoints = [int(db.num_keypoints_for_image(ids[nm])) if nm in ids else 0 for nm in names]
            _, inliers = db.read_two_view_geometry_num_inliers()
            stats = {
                "keypoints": keypoints,
                "matched_pairs": int(db.num_matched_image_pairs()),
                "pairs_with_inliers": int(sum(int(k) >= cfg.min_pair_inliers for k in inliers)),
                "max_pair_inliers": int(max(inliers, default=0)),
            }
        finally:
            db.close()
        if sum(keypoints) == 0:
            return BaselineOutput.failure("failed", "no SIFT features in any view", frame="arbitrary", extra=stats)
        if stats["pairs_with_inliers"] == 0:
            return BaselineOutput.failure(
                "failed",
                f"no image pair with {cfg.min_pair_inliers}+ verified inliers (most: {stats['max_pair_inliers']})",
                frame="arbitrary",
                extra=stats,
            )
        opts = pycolmap.IncrementalPipelineOptions()
        opts.min_model_size, opts.num_threads, opts.random_seed = cfg.min_model_size, cfg.num_threads, cfg.random_seed
        opts.mapper.init_min_num_inliers = cfg.init_min_num_inliers
        opts.mapper.abs_pose_min_num_inliers = cfg.abs_pose_min_num_inliers
        if cfg.known_intrinsics:
            opts.ba_refine_focal_length = opts.ba_refine_principal_point = opts.ba_refine_extra_params = False
            opts.mapper.abs_pose_refine_focal_length = opts.mapper.abs_pose_refine_extra_params = False
        (tmp / "sparse").mkdir()
        models = pycolmap.incremental_mapping(db_path, tmp / "images", tmp / "sparse", opts)
        if not models:
            return BaselineOutput.failure(
                "failed",
                f"no model ({stats['pairs_with_inliers']} pairs with {cfg.min_pair_inliers}+ inliers)",
                frame="arbitrary",
                extra=stats,
            )
        best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
        T = np.repeat(np.eye(4)[None], n, 0)
        registered = np.zeros(n, bool)
        for image in best.images.values():
            if image.has_pose and image.name in names:
                i = names.index(image.name)
                T[i], registered[i] = _world_from_cam(image), True
        pts = np.array([p.xyz for p in best.points3D.values()], np.float64).reshape(-1, 3)
    k = int(registered.sum())
    if len(pts) > cfg.max_points:
        pts = pts[np.random.default_rng(views.seed).choice(len(pts), cfg.max_points, replace=False)]
    extra = {
        **stats,
        "models": len(models),
        "registered": k,
        "views": n,
        "points3D": int(len(pts)),
        "registered_views": [int(i) for i in np.flatnonzero(registered)],
        "dense": "not run (needs CUDA)",
    }
    status = "ok" if k == n else "partial"
    return BaselineOutput(
        pts,
        "arbitrary",
        status=status,
        detail=f"{k} of {n} registered, sparse points only",
        cameras_world_from_cam=T,
        registered=registered,
        extra=extra,
    )
