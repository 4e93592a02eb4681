"""Training data: generator dataset folders -> model inputs (images only) and 3D targets in view 0's frame.

Per item the loader draws, with an explicit rng, a random order of the object's views; the training loop
then keeps the first ``n`` (1..max_views, one ``n`` per batch so views stack). Every view is centre-cropped to
a square and resized to ``image_size`` with K updated through ``frames.crop_K`` / ``frames.scale_K``. RGB is
the sRGB PNG composited (straight alpha) over a background colour: random per item for training, fixed grey
for validation and inference. Optional extra input channels: polarization (DoLP, cos 2·AoLP, sin 2·AoLP) and
sparse LiDAR depth (depth / 4 and a hit flag) when an object has them (zeros otherwise).
The model never sees poses, masks or categories: those are targets only.

Held-out split (fixed, see :func:`split_of`): an object is validation when ``meta["split"]`` says so, or its
family is in ``DataConfig.val_families`` (default: the procedural family ``vase``, never trained on), or
``crc32(uid) % 10 == 0`` (10 % of uids; shape seeds derive from the uid, so these seeds are disjoint too).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from polysense.core import dataset_format, exr_io, frames, seeding, shards
from polysense.core.errors import InputError

Split = Literal["train", "val", "all"]

#: Grey used to composite RGBA inputs at validation and inference time (sRGB-encoded).
FIXED_BACKGROUND_RGB = (0.5, 0.5, 0.5)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """How dataset folders become training items."""

    image_size: int = 64
    """Square side (px) every view is resized to."""
    max_views: int = 8
    """Largest number of views in an item."""
    min_views: int = 1
    """Smallest number of views the training loop draws per batch."""
    background: Literal["random", "fixed"] = "random"
    """random: one uniform random colour per item (training); fixed: FIXED_BACKGROUND_RGB."""
    sensors: tuple[str, ...] = ()
    """Extra input channels: any of "polarization" (3 ch) and "lidar" (2 ch)."""
    surface_points: int = 2048
    """Ground-truth surface points per item (subsampled from points/surface.npz)."""
    colour_points: int = 1024
    """Coloured GT pixel points per item (from all views of the object) used to supervise query colours."""
    val_families: tuple[str, ...] = ("vase",)
    """Procedural families held out entirely for validation."""
    val_modulo: int = 10
    """Objects with crc32(uid) % val_modulo == 0 are validation (0 disables)."""
    max_objects: int = 0
    """Use only the first N objects of the split (0 = all)."""


def extra_channels(sensors: tuple[str, ...]) -> int:
    """Number of input channels beyond RGB for a sensor tuple."""
    unknown = set(sensors) - {"polarization", "lidar"}
    if unknown:
        raise ValueError(f"model/training/data.py: unknown sensors {sorted(unknown)}; expected polarization, lidar")
    return 3 * ("polarization" in sensors) + 2 * ("lidar" in sensors)


def split_of(meta: dict, cfg: DataConfig) -> str:
    """'train' or 'val' for one object's meta.json (see module docstring)."""
    if meta.get("split") in ("train", "val"):
        return meta["split"]
    if meta.get("split") == "test":
        return "val"
    if meta.get("family") in cfg.val_families:
        return "val"
    if cfg.val_modulo > 0 and seeding.stable_hash32(str(meta.get("uid", ""))) % cfg.val_modulo == 0:
        return "val"
    return "train"


# --- resizing ------------------------------------------------------------------------------------


def center_square_crop_box(width: int, height: int) -> tuple[int, int, int]:
    """(left, top, side) of the centred square crop."""
    side = min(width, height)
    return (width - side) // 2, (height - side) // 2, side


def resize_area(image: np.ndarray, size: int) -> np.ndarray:
    """Area-average (box filter) resize of a square float image [S,S,C] -> [size,size,C]."""
    s = image.shape[0]
    if s == size:
        return image.astype(np.float32)
    if s % size == 0:
        f = s // size
        return image.reshape(size, f, size, f, -1).mean(axis=(1, 3)).astype(np.float32)
    from PIL import Image

    chans = [
        np.asarray(Image.fromarray(image[..., c].astype(np.float32), "F").resize((size, size), Image.BOX))
        for c in range(image.shape[2])
    ]
    return np.stack(chans, -1).astype(np.float32)


def nearest_indices(s: int, size: int) -> np.ndarray:
    """Source pixel index whose area contains each target pixel centre [size]."""
    return np.minimum(((np.arange(size) + 0.5) * s / size).astype(np.int64), s - 1)


def resize_nearest(image: np.ndarray, size: int) -> np.ndarray:
    """Nearest-centre resize of a square [S,S,...] array (depth, normals: never blended)."""
    idx = nearest_indices(image.shape[0], size)
    return image[idx][:, idx]


def _read_single_channel_exr(path: Path) -> np.ndarray:
    chans = exr_io.read_exr(path)
    for name in ("Y", "R", "Z", "A"):
        if name in chans:
            return chans[name]
    return next(iter(chans.values()))


# --- per-object cache ------------------------------------------------------------------------------


@dataclasses.dataclass
class ObjectViews:
    """One object's views, already cropped/resized to ``image_size`` (what the loader keeps in memory)."""

    uid: str
    family: str
    categories: list[str]
    rgb_premul: np.ndarray  # [V,S,S,3] float16, sRGB values premultiplied by alpha
    alpha: np.ndarray  # [V,S,S] float16 coverage
    depth_z: np.ndarray  # [V,S,S] float32, +inf background
    normal_world: np.ndarray  # [V,S,S,3] float16
    K_px: np.ndarray  # [V,3,3] for the resized image
    world_from_cam: np.ndarray  # [V,4,4] OpenCV
    extras: np.ndarray  # [V,S,S,E] float16 extra sensor channels
    surface_world: np.ndarray  # [P,3] float32


def read_meta(obj_dir: Path) -> dict:
    """An object folder's meta.json ({} when absent); InputError naming it when it is not a JSON object."""
    path = Path(obj_dir) / "meta.json"
    if not path.is_file():
        return {}
    try:
        meta = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise InputError(f"{path}: not a JSON meta.json ({str(exc)[:200]})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: meta.json is a {type(meta).__name__}, not an object")
    files = meta.get("files", {})
    if not isinstance(files, dict) or not all(isinstance(v, str) and "\x00" not in v for v in files.values()):
        raise InputError(f"{path}: 'files' must map names to relative paths, got {str(files)[:60]!r}")
    if not isinstance(meta.get("categories", []), list):
        raise InputError(f"{path}: 'categories' must be a list, got {str(meta['categories'])[:60]!r}")
    return meta


def _view_file(obj_dir: Path, files: dict[str, str], key: str) -> Path:
    path = obj_dir / files[key]
    if not path.is_file():
        raise InputError(f"{path}: missing per-view file ({key!r} in {obj_dir / 'cameras.json'})")
    return path


def _view_array(path: Path, arr: np.ndarray, cam, what: str, allow_inf: bool = False) -> np.ndarray:
    """``arr`` when it is [cam.height, cam.width, ...] and finite (``allow_inf``: NaN-free), else InputError."""
    if arr.shape[:2] != (cam.height, cam.width):
        raise InputError(
            f"{path}: {what} is {arr.shape[1]}x{arr.shape[0]} px, cameras.json says {cam.width}x{cam.height}"
        )
    bad = np.isnan(arr) if allow_inf else ~np.isfinite(arr)
    if bad.any():
        raise InputError(f"{path}: {what} holds {int(bad.sum())} {'NaN' if allow_inf else 'non-finite'} values")
    return arr


def _surface_points(path: Path) -> np.ndarray:
    """points_world [P,3] float32 (P >= 1, finite) of a points/surface.npz, else InputError naming it."""
    import zipfile

    try:
        with np.load(path) as z:
            surface = np.asarray(z["points_world"], np.float32)
    except KeyError:
        raise InputError(f"{path}: no 'points_world' array") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # not an npz, truncated, pickled objects
        raise InputError(f"{path}: unreadable surface points ({exc})") from exc
    if surface.ndim != 2 or surface.shape[1] != 3 or not len(surface) or not np.isfinite(surface).all():
        raise InputError(f"{path}: surface points must be a finite, non-empty [P,3] array, got {surface.shape}")
    return surface


def load_object(obj_dir: Path, cfg: DataConfig) -> ObjectViews:
    """Read and resize every view of one object folder.

    A missing, unreadable or inconsistent per-view file (size other than cameras.json's, NaN depth, normals that
    are not finite unit-or-shorter vectors, bad surface points) raises InputError naming it."""
    from PIL import Image

    from polysense.core.image_io import check_declared_size

    obj_dir = Path(obj_dir)
    meta = read_meta(obj_dir)
    cams, files = dataset_format.read_cameras(obj_dir)
    if not cams:
        raise InputError(f"{obj_dir / 'cameras.json'}: no views")
    size = cfg.image_size
    rgbp, alphas, depths, normals, Ks, world_from_cams, extras = [], [], [], [], [], [], []
    n_extra = extra_channels(cfg.sensors)
    lidar_world = _lidar_points(obj_dir, meta) if "lidar" in cfg.sensors else None
    for cam, f in zip(cams, files):
        if "rgb" not in f or "depth" not in f:
            raise InputError(f"{obj_dir}/cameras.json: a view lacks 'rgb' or 'depth' files")
        left, top, side = center_square_crop_box(cam.width, cam.height)
        crop = lambda a, t=top, l=left, s=side: a[t : t + s, l : l + s]  # noqa: E731
        rgb_path = _view_file(obj_dir, f, "rgb")
        try:
            with Image.open(rgb_path) as im:
                check_declared_size(rgb_path, *im.size)
                rgba = np.asarray(im.convert("RGBA"), dtype=np.float32) / 255.0
        except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"{rgb_path}: unreadable view image ({exc})") from exc
        rgba = crop(_view_array(rgb_path, rgba, cam, "the image"))
        premul = np.concatenate([rgba[..., :3] * rgba[..., 3:], rgba[..., 3:]], -1)
        small = resize_area(premul, size)
        rgbp.append(small[..., :3].astype(np.float16))
        alphas.append(small[..., 3].astype(np.float16))
        depth_path = _view_file(obj_dir, f, "depth")
        depth = _view_array(depth_path, exr_io.read_depth_exr(depth_path), cam, "depth", allow_inf=True)
        depths.append(resize_nearest(crop(depth), size).astype(np.float32))
        if "normal" in f:
            normal_path = _view_file(obj_dir, f, "normal")
            nrm = _view_array(normal_path, exr_io.read_rgb_exr(normal_path)[..., :3], cam, "normals")
            if np.abs(nrm).max(initial=0.0) > 1.001:
                raise InputError(f"{normal_path}: normals have components beyond [-1, 1]: not unit vectors")
            nrm = resize_nearest(crop(nrm), size)
        else:
            nrm = np.zeros((size, size, 3), np.float32)
        normals.append(nrm.astype(np.float16))
        K = frames.scale_K(frames.crop_K(cam.K_px, left, top), size / side, size / side)
        Ks.append(K)
        world_from_cams.append(cam.world_from_cam)
        ex = np.zeros((size, size, n_extra), np.float32)
        c = 0
        if "polarization" in cfg.sensors:
            if "dolp" in f and "aolp" in f:
                dolp = resize_nearest(crop(_read_single_channel_exr(obj_dir / f["dolp"])), size)
                aolp = resize_nearest(crop(_read_single_channel_exr(obj_dir / f["aolp"])), size)
                ex[..., 0:3] = polarization_channels(dolp, aolp)
            c += 3
        if "lidar" in cfg.sensors:
            if lidar_world is not None:
                ex[..., c : c + 2] = sparse_depth_image(lidar_world, K, cam.world_from_cam, size)
            c += 2
        extras.append(ex.astype(np.float16))
    surf_rel = meta.get("files", {}).get("surface_points", "points/surface.npz")
    surf_path = obj_dir / surf_rel
    if not surf_path.is_file():
        raise InputError(f"{surf_path}: missing surface points ({obj_dir.name}/meta.json)")
    surface = _surface_points(surf_path)
    return ObjectViews(
        uid=str(meta.get("uid", obj_dir.name)),
        family=str(meta.get("family", "")),
        categories=list(meta.get("categories", [])),
        rgb_premul=np.stack(rgbp),
        alpha=np.stack(alphas),
        depth_z=np.stack(depths),
        normal_world=np.stack(normals),
        K_px=np.stack(Ks),
        world_from_cam=np.stack(world_from_cams),
        extras=np.stack(extras),
        surface_world=surface,
    )


def load_shard(shard: str | Path, cfg: DataConfig, uids: set[str] | None = None) -> list[ObjectViews]:
    """:func:`load_object` for every object of a webdataset shard (``core/shards.py``; only ``uids`` when given),
    each extracted into a temporary folder first, so both formats go through the same reader."""
    return [load_object(d, cfg) for _, d in shards.extracted_objects(shard, uids)]


def _lidar_points(obj_dir: Path, meta: dict) -> np.ndarray | None:
    """World points of every LiDAR scan listed in meta['files'] (keys containing 'lidar'), or None."""
    pts = []
    for key, rel in sorted(meta.get("files", {}).items()):
        if "lidar" in key and "clean" not in key and str(rel).endswith(".npz") and (obj_dir / rel).is_file():
            with np.load(obj_dir / rel) as z:
                for name in ("points_world", "xyz_world", "xyz"):
                    if name in z:
                        pts.append(np.asarray(z[name], np.float64).reshape(-1, 3))
                        break
    return np.concatenate(pts) if pts else None


def polarization_channels(dolp: np.ndarray, aolp_rad: np.ndarray) -> np.ndarray:
    """The 3 polarization input channels [...,3] from DoLP [...] and AoLP [...] (radians): DoLP clipped to [0, 1]
    (NaN as 0), cos(2 AoLP) DoLP, sin(2 AoLP) DoLP (the angle doubled: AoLP is defined modulo pi). Inference
    prepares its views with this same function (model/reconstruction/views.py)."""
    d = np.clip(np.nan_to_num(np.asarray(dolp, np.float32)), 0, 1)
    a = np.asarray(aolp_rad, np.float32)
    return np.stack([d, np.cos(2 * a) * d, np.sin(2 * a) * d], -1)


def sparse_depth_image(points_world: np.ndarray, K_px: np.ndarray, world_from_cam: np.ndarray, size: int) -> np.ndarray:
    """Project world points [N,3] into a view: [size,size,2] = (depth_z / 4 of the nearest hit, hit flag)."""
    out = np.zeros((size, size, 2), np.float32)
    p = frames.transform_points(frames.invert_rigid(world_from_cam), points_world)
    p = p[p[:, 2] > 1e-6]
    if not len(p):
        return out
    uv = frames.project_points_cv(p, K_px)
    i, j = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    ok = (i >= 0) & (i < size) & (j >= 0) & (j < size)
    i, j, z = i[ok], j[ok], p[ok, 2]
    order = np.argsort(-z)  # far first so the nearest point is written last
    out[j[order], i[order], 0] = z[order] / 4.0
    out[j[order], i[order], 1] = 1.0
    return out


# --- items -----------------------------------------------------------------------------------------


def make_item(
    obj: ObjectViews,
    order: np.ndarray,
    cfg: DataConfig,
    rng: np.random.Generator,
    background_rgb: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Arrays for the views ``order`` of one object, targets in the frame of view ``order[0]``.

    images [V,C,S,S] (model input); rgb [V,S,S,3]; fg [V,S,S]; valid [V,S,S] bool; points_cam0 [V,S,S,3];
    normals_cam0 [V,S,S,3]; cam0_from_cam [V,4,4]; focal_frac [V] (fx / width); surface_cam0 [P,3];
    colour_points_cam0 [Pc,3] and colour_points_rgb [Pc,3] (GT pixels of *all* views, for query colours).
    """
    if background_rgb is None:
        background_rgb = rng.uniform(0.0, 1.0, 3) if cfg.background == "random" else np.asarray(FIXED_BACKGROUND_RGB)
    bg = np.asarray(background_rgb, np.float32)
    cam0_from_world = frames.invert_rigid(obj.world_from_cam[order[0]])
    size = cfg.image_size

    def per_view(v: int) -> tuple:
        a = obj.alpha[v].astype(np.float32)
        rgb = obj.rgb_premul[v].astype(np.float32) + bg * (1.0 - a[..., None])
        depth = obj.depth_z[v]
        valid = np.isfinite(depth) & (depth > 0)
        pts_cam = frames.depth_z_to_points_cam_cv(np.where(valid, depth, 0.0), obj.K_px[v])
        cam0_from_cam = frames.ref_from_cam(obj.world_from_cam[order[0]], obj.world_from_cam[v])
        pts0 = pts_cam.reshape(-1, 3) @ cam0_from_cam[:3, :3].T + cam0_from_cam[:3, 3]
        nrm0 = obj.normal_world[v].astype(np.float64).reshape(-1, 3) @ cam0_from_world[:3, :3].T
        pts0[~valid.reshape(-1)] = 0.0
        return rgb, a, valid, pts0.reshape(size, size, 3), nrm0.reshape(size, size, 3), cam0_from_cam

    views = [per_view(int(v)) for v in order]
    rgb = np.stack([x[0] for x in views]).astype(np.float32)
    images = np.concatenate([rgb, obj.extras[order].astype(np.float32)], -1).transpose(0, 3, 1, 2)
    surf = frames.transform_points(cam0_from_world, obj.surface_world)
    surf = surf[rng.choice(len(surf), cfg.surface_points, replace=len(surf) < cfg.surface_points)]
    # coloured points from every view of the object (not only the input views)
    all_valid = np.isfinite(obj.depth_z) & (obj.depth_z > 0) & (obj.alpha > 0.5)
    vv, jj, ii = np.nonzero(all_valid)
    if len(vv) == 0:
        cp, crgb = np.zeros((cfg.colour_points, 3)), np.full((cfg.colour_points, 3), 0.5)
    else:
        pick = rng.choice(len(vv), cfg.colour_points, replace=len(vv) < cfg.colour_points)
        vv, jj, ii = vv[pick], jj[pick], ii[pick]
        rays = np.stack(
            [
                (ii + 0.5 - obj.K_px[vv, 0, 2]) / obj.K_px[vv, 0, 0],
                (jj + 0.5 - obj.K_px[vv, 1, 2]) / obj.K_px[vv, 1, 1],
                np.ones(len(vv)),
            ],
            -1,
        )
        p_cam = rays * obj.depth_z[vv, jj, ii][:, None]
        c0 = frames.ref_from_cam(obj.world_from_cam[order[0]], obj.world_from_cam[vv])  # [Pc,4,4]
        cp = np.einsum("nij,nj->ni", c0[:, :3, :3], p_cam) + c0[:, :3, 3]
        crgb = obj.rgb_premul[vv, jj, ii].astype(np.float32) / np.maximum(
            obj.alpha[vv, jj, ii, None].astype(np.float32), 1e-3
        )
    return {
        "images": images.astype(np.float32),
        "rgb": rgb,
        "fg": np.stack([x[1] for x in views]).astype(np.float32),
        "valid": np.stack([x[2] for x in views]),
        "points_cam0": np.stack([x[3] for x in views]).astype(np.float32),
        "normals_cam0": np.stack([x[4] for x in views]).astype(np.float32),
        "cam0_from_cam": np.stack([x[5] for x in views]).astype(np.float32),
        "focal_frac": (obj.K_px[order, 0, 0] / size).astype(np.float32),
        "surface_cam0": surf.astype(np.float32),
        "colour_points_cam0": np.asarray(cp, np.float32),
        "colour_points_rgb": np.clip(np.asarray(crgb, np.float32), 0, 1),
    }


class ObjectDataset(torch.utils.data.Dataset):
    """Objects of one split, preloaded at ``image_size``; index with ``(object_index, seed)`` tuples.

    ``seed`` fixes the view order and background of the item (the sampler derives it from the run seed,
    epoch and step), so items are reproducible whatever worker loads them.
    """

    def __init__(
        self, roots: list[str | Path] | str | Path, cfg: DataConfig, split: Split = "train", progress: bool = False
    ) -> None:
        roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
        dirs: list[Path] = []
        shard_objects: list[ObjectViews] = []  # loaded as their shards are read (their folders are temporary)
        for r in roots:
            if not (Path(r) / "manifest.jsonl").is_file():
                raise ValueError(f"{r}: not a polysense dataset (no manifest.jsonl)")
            for d in dataset_format.list_objects(r):
                meta = read_meta(d) or {"uid": d.name}
                meta.setdefault("uid", d.name)
                if split == "all" or split_of(meta, cfg) == split:
                    dirs.append(d)
            for shard, uids in dataset_format.list_shards(r):  # a webdataset-format root
                for _, d in shards.extracted_objects(shard, uids):
                    if split == "all" or split_of(read_meta(d), cfg) == split:
                        shard_objects.append(load_object(d, cfg))
        if cfg.max_objects > 0:
            dirs = dirs[: cfg.max_objects]
            shard_objects = shard_objects[: max(0, cfg.max_objects - len(dirs))]
        self.cfg, self.split, self.dirs = cfg, split, dirs
        it = dirs
        if progress:
            from tqdm import tqdm

            it = tqdm(dirs, desc=f"loading {split}", leave=False)
        self.objects = [load_object(d, cfg) for d in it] + shard_objects

    def __len__(self) -> int:
        return len(self.objects)

    def __getitem__(self, key: tuple[int, int] | tuple[int, int, int]) -> dict[str, np.ndarray]:
        """``(object_index, seed)`` or ``(object_index, seed, n_views)`` -> one item (see :func:`make_item`)."""
        index, seed = int(key[0]), int(key[1])
        obj = self.objects[index]
        rng = np.random.default_rng([seed, index])
        n = min(len(obj.K_px), self.cfg.max_views, int(key[2]) if len(key) > 2 else 1 << 30)
        order = rng.permutation(len(obj.K_px))[:n]
        background = None if self.split == "train" else np.asarray(FIXED_BACKGROUND_RGB)
        return make_item(obj, order, self.cfg, rng, background)


def collate(items: list[dict[str, np.ndarray]], n_views: int | None = None) -> dict[str, torch.Tensor]:
    """Stack items into a batch keeping the first ``n_views`` views (default: the fewest any item has)."""
    if not items:
        raise ValueError("model/training/data.py: collate got an empty batch")
    n = min(len(it["images"]) for it in items)
    if n_views is not None:
        n = min(n, int(n_views))
    per_view = {"images", "rgb", "fg", "valid", "points_cam0", "normals_cam0", "cam0_from_cam", "focal_frac"}
    out = {}
    for k in items[0]:
        arrs = [it[k][:n] if k in per_view else it[k] for it in items]
        out[k] = torch.from_numpy(np.stack(arrs))
    return out
