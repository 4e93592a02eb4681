"""LiDAR-like point samples: a spinning sensor ray-cast on the exact normalized mesh with a seeded noise model.

Sensor frame (``world_from_sensor`` 4x4, as Velodyne): +X forward, +Y left, +Z up. Sensors stand upright
(sensor +Z = world +Z) with +X pointing horizontally at the object's centre, so ``world_from_sensor`` is a
rotation about world Z plus a translation (no axis flip involved). A beam of elevation ``e`` fired at
azimuth ``a`` travels along ``(cos e cos a, cos e sin a, sin e)`` in the sensor frame; azimuth is
counter-clockwise about +Z from +X, in radians in ``[-pi, pi)``. Column ``c`` of ``C`` fires at azimuth
``-pi + 2 pi c / C`` and time ``c / (C * rotation_hz)`` seconds (all rings of a column fire together;
a scan starts behind the sensor so the object sits mid-sweep).

Per point: xyz (world), range (world units, along the ray), intensity = reflectivity x |cos incidence| x
exp(-attenuation_per_m x range_m), ring, azimuth, time, surface normal (the hit face's geometric normal,
not flipped towards the sensor), face index. Lengths are world units; see
:mod:`polysense.generator.lidar_presets` for how real-scale sigmas and ranges are converted.

Ground truth vs. measurement: the *clean* scan holds every first hit within the max range, noise-free.
The *measured* scan (when ``noise`` is on) drops returns at random (``dropout_prob``), at grazing
incidence (angle to the normal above ``grazing_dropout_deg``), below ``min_intensity`` and beyond the max
range (on the noisy range), and perturbs the range of the rest by a per-ring bias (drawn once per scan)
plus Gaussian noise, moving the point along its ray. Intensity is the clean one. ``ray_index`` (column *
rings + ring) links a measured point to its clean twin.

Files per scan k (under ``lidar/``): ``scan_kk.ply`` (binary little-endian, :data:`PLY_FIELDS`: float32
xyz/range/intensity/azimuth/normal, uint16 ring, float64 time, int32 face), ``scan_kk.npz`` (the same
arrays with float64 ``xyz_world``/``range``, plus ``ray_index``, ``world_from_sensor`` [4,4] and the
resolved ``elevations_deg`` [R]) and ``scan_kk_clean.npz`` (same keys, the noise-free ground truth).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from polysense.generator.lidar_presets import (
    LidarPreset,
    LidarScaling,
    RayPattern,
    custom_preset,
    get_preset,
    ray_pattern,
    resolve_elevations_deg,
)
from polysense.generator.sensor_api import SensorContext, SensorOutput

#: LiDAR (905 nm) reflectivity per material category: metal high, glass low (most light passes through).
DEFAULT_REFLECTIVITY: tuple[tuple[str, float], ...] = (
    ("textured_diffuse", 0.5),
    ("textureless", 0.6),
    ("glossy_plastic", 0.7),
    ("metal", 0.9),
    ("glass", 0.05),
)

#: PLY vertex properties, in order, with their dtypes.
PLY_FIELDS: tuple[tuple[str, str], ...] = (
    ("x", "f4"), ("y", "f4"), ("z", "f4"), ("range", "f4"), ("intensity", "f4"), ("ring", "u2"),
    ("azimuth", "f4"), ("time", "f8"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4"), ("face", "i4"),
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class LidarConfig:
    """A spinning LiDAR scanning the object from several sampled poses."""

    preset: str = "vlp16"
    """"vlp16", "hdl64e", "os1_64" or "custom" (then ``custom_elevations_deg`` is used)."""
    custom_elevations_deg: tuple[float, ...] = (-10.0, -5.0, 0.0, 5.0, 10.0)
    """Ring elevations of the "custom" preset (degrees, any order)."""
    columns: int = 0
    """Columns per revolution; 0 keeps the preset's (custom: 1024)."""
    scans: int = 2
    """Sensor poses (scans) per object."""
    distance_range: tuple[float, float] = (1.5, 3.0)
    """Horizontal distance of the sensor from the world Z axis (world units)."""
    height_range: tuple[float, float] = (0.0, 0.6)
    """Sensor height (world Z, units)."""
    scaling: LidarScaling = LidarScaling()
    """Real metres <-> object units and the vertical-FoV policy."""
    noise: bool = True
    """False: the measured scan equals the clean one."""
    range_sigma_m: float | None = None
    """Gaussian range noise (metres at real scale); None takes the preset's."""
    per_beam_bias_sigma_m: float = 0.005
    """Sigma of the per-ring range bias drawn once per scan (metres), as BlenSor's per-laser bias."""
    dropout_prob: float = 0.05
    """Probability that a return is lost at random."""
    grazing_dropout_deg: float = 85.0
    """Returns whose incidence angle (to the surface normal) exceeds this are lost."""
    min_intensity: float = 0.01
    """Returns with a lower intensity are lost."""
    max_range_m: float | None = None
    """Maximum range (metres at real scale); None takes the preset's."""
    attenuation_per_m: float = 0.004
    """Intensity attenuation exp(-a * range_m) (CARLA's default 0.004 / m)."""
    reflectivity: tuple[tuple[str, float], ...] = DEFAULT_REFLECTIVITY
    """Reflectivity per material category (pairs of category, value in [0, 1])."""

    def __post_init__(self) -> None:
        if self.scans < 1:
            raise ValueError(f"lidar: scans must be >= 1, got {self.scans}")
        for name, (lo, hi) in (("distance_range", self.distance_range), ("height_range", self.height_range)):
            if not lo <= hi:
                raise ValueError(f"lidar: {name} must be (min, max) with min <= max, got {(lo, hi)}")
        if self.distance_range[0] <= 0.0:
            raise ValueError(f"lidar: distance_range must be positive, got {self.distance_range}")
        if not 0.0 <= self.dropout_prob < 1.0:
            raise ValueError(f"lidar: dropout_prob must lie in [0, 1), got {self.dropout_prob}")
        if not 0.0 < self.grazing_dropout_deg <= 90.0:
            raise ValueError(f"lidar: grazing_dropout_deg must lie in (0, 90], got {self.grazing_dropout_deg}")

    def resolved_preset(self) -> LidarPreset:
        if self.preset == "custom":
            return custom_preset(self.custom_elevations_deg, self.columns or 1024)
        return get_preset(self.preset, self.columns)


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Noise parameters resolved to world units."""

    range_sigma: float
    bias_sigma: float
    dropout_prob: float
    grazing_dropout_deg: float
    min_intensity: float
    max_range: float

    @classmethod
    def from_config(cls, cfg: LidarConfig, preset: LidarPreset) -> NoiseModel:
        s = cfg.scaling
        sigma_m = preset.range_sigma_m if cfg.range_sigma_m is None else cfg.range_sigma_m
        max_m = preset.max_range_m if cfg.max_range_m is None else cfg.max_range_m
        return cls(
            range_sigma=s.metres_to_units(sigma_m),
            bias_sigma=s.metres_to_units(cfg.per_beam_bias_sigma_m),
            dropout_prob=float(cfg.dropout_prob),
            grazing_dropout_deg=float(cfg.grazing_dropout_deg),
            min_intensity=float(cfg.min_intensity),
            max_range=s.metres_to_units(max_m),
        )


# --- bit-reproducible small linear algebra -------------------------------------------------------
# einsum/matmul may change summation order (SIMD, FMA, BLAS kernels) with memory alignment, which
# breaks "same seed -> same bits"; plain element-wise ufuncs are exactly reproducible (and faster here).


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of [N,3] arrays (b may be [3])."""
    b = np.asarray(b)
    if b.ndim == 1:
        return a[:, 0] * b[0] + a[:, 1] * b[1] + a[:, 2] * b[2]
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _rotate(rot: np.ndarray, v: np.ndarray) -> np.ndarray:
    """rot [3,3] applied to row vectors v [N,3]."""
    return np.stack([_dot3(v, rot[0]), _dot3(v, rot[1]), _dot3(v, rot[2])], axis=1)


# --- poses and ray patterns -------------------------------------------------------------------


def world_from_sensor_at(position_world: np.ndarray, target_world: np.ndarray = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Upright sensor [4,4] at ``position_world`` with +X pointing horizontally towards ``target_world``."""
    pos = np.asarray(position_world, dtype=np.float64)
    fwd = np.asarray(target_world, dtype=np.float64) - pos
    fwd[2] = 0.0
    norm = np.linalg.norm(fwd)
    if norm < 1e-12:
        raise ValueError("lidar: the sensor sits on the target's vertical axis; heading undefined")
    x_axis = fwd / norm
    z_axis = np.array([0.0, 0.0, 1.0])
    y_axis = np.cross(z_axis, x_axis)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x_axis, y_axis, z_axis, pos
    return out


def sample_sensor_pose(cfg: LidarConfig, rng: np.random.Generator) -> np.ndarray:
    """world_from_sensor [4,4]: azimuth U[0, 2pi), horizontal distance and height uniform in their ranges."""
    azim = rng.uniform(0.0, 2.0 * np.pi)
    dist = rng.uniform(*cfg.distance_range)
    height = rng.uniform(*cfg.height_range)
    return world_from_sensor_at(np.array([dist * np.cos(azim), dist * np.sin(azim), height]))


# --- casting --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EmbreeCaster:
    """First-hit caster on a fixed mesh: Embree finds the face, the distance is solved in float64 on its plane."""

    intersector: object
    face_normals: np.ndarray  # [F, 3] unit (zero for degenerate faces)
    plane_offset: np.ndarray  # [F] n . v0 of each face's plane


def make_embree_caster(mesh) -> EmbreeCaster:
    """Build the Embree BVH of a ``trimesh.Trimesh`` once (reused for every scan)."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    normals = np.asarray(mesh.face_normals, dtype=np.float64)
    offset = _dot3(normals, np.asarray(mesh.triangles[:, 0, :], dtype=np.float64))
    return EmbreeCaster(RayMeshIntersector(mesh), normals, offset)


def cast_hits(
    caster: EmbreeCaster, origins: np.ndarray, dirs: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First hits of rays (origins [N,3] or one shared origin [3], unit dirs [N,3]), hits only:
    ray index [H], face [H], distance t [H], normal [H,3].

    Embree (float32) picks the face; t is then solved in float64 on that face's plane, so the point
    ``origin + t dir`` lies on the mesh to double precision (up to Embree's choice at shared edges).
    """
    origins = np.asarray(origins, dtype=np.float64)
    shared = origins.ndim == 1
    face = caster.intersector.intersects_first(np.broadcast_to(origins, dirs.shape) if shared else origins, dirs)
    ray = np.flatnonzero(face >= 0)
    face = face[ray].astype(np.int64)
    normal = np.take(caster.face_normals, face, axis=0)  # np.take: ~4x faster than fancy indexing here
    d = np.take(dirs, ray, axis=0)
    o = origins if shared else np.take(origins, ray, axis=0)
    denom = _dot3(d, normal)
    num = np.take(caster.plane_offset, face) - _dot3(normal, o)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / denom
    ok = np.isfinite(t) & (t >= 0.0) & (np.abs(denom) > 1e-12)
    if not ok.all():
        keep = np.flatnonzero(ok)
        ray, face, t, normal = ray[keep], face[keep], t[keep], np.take(normal, keep, axis=0)
    return ray, face, t, normal


def cast_first_embree(caster: EmbreeCaster, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hits of rays [N,3] (unit dirs): face index [N] (-1 = miss) and distance t [N] (inf = miss)."""
    ray, face_hit, t_hit, _ = cast_hits(caster, origins, dirs)
    face = np.full(len(dirs), -1, dtype=np.int64)
    t = np.full(len(dirs), np.inf)
    face[ray], t[ray] = face_hit, t_hit
    return face, t


def cast_first_reference(mesh, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slow twin of :func:`cast_first_embree` with trimesh's pure-numpy triangle intersector."""
    from trimesh.ray.ray_triangle import RayMeshIntersector

    locations, index_ray, index_tri = RayMeshIntersector(mesh).intersects_location(origins, dirs, multiple_hits=False)
    face = np.full(len(origins), -1, dtype=np.int64)
    t = np.full(len(origins), np.inf)
    face[index_ray] = index_tri
    t[index_ray] = _dot3(locations - origins[index_ray], dirs[index_ray])
    return face, t


# --- attributes and noise -------------------------------------------------------------------


def reflectivity_per_face(asset, reflectivity: tuple[tuple[str, float], ...]) -> np.ndarray:
    """Reflectivity [F] of every merged face, from its part's material category."""
    table = dict(reflectivity)
    missing = {p.material.category for p in asset.parts} - set(table)
    if missing:
        raise ValueError(f"lidar: no reflectivity for material categories {sorted(missing)}")
    _, _, part_index = asset.merged()
    per_part = np.array([table[p.material.category] for p in asset.parts], dtype=np.float64)
    return per_part[part_index]


def intensity_model(
    reflectivity: np.ndarray, cos_incidence: np.ndarray, range_m: np.ndarray, attenuation_per_m: float
) -> np.ndarray:
    """reflectivity x |cos incidence| x exp(-a x range_m), all [N]."""
    return reflectivity * np.abs(cos_incidence) * np.exp(-attenuation_per_m * range_m)


@dataclasses.dataclass(frozen=True)
class NoiseResult:
    keep: np.ndarray  # [N] bool, returns that survive
    range_noisy: np.ndarray  # [N] world units (meaningful where keep)
    bias_per_ring: np.ndarray  # [R] world units
    dropped: dict  # counts per cause (a return may have several causes)


def apply_noise(
    range_clean: np.ndarray,
    ring: np.ndarray,
    cos_incidence: np.ndarray,
    intensity: np.ndarray,
    rings: int,
    model: NoiseModel,
    rng: np.random.Generator,
) -> NoiseResult:
    """The measurement model on clean returns [N]; draws, in order: R biases, N normals, N uniforms."""
    bias = rng.normal(0.0, model.bias_sigma, size=rings) if model.bias_sigma > 0 else np.zeros(rings)
    eps = rng.standard_normal(len(range_clean)) * model.range_sigma
    u = rng.random(len(range_clean))
    range_noisy = range_clean + bias[ring] + eps
    random_drop = u < model.dropout_prob
    grazing = np.abs(cos_incidence) < np.cos(np.radians(model.grazing_dropout_deg))
    dim = intensity < model.min_intensity
    out_of_range = (range_noisy <= 0.0) | (range_noisy > model.max_range)
    keep = ~(random_drop | grazing | dim | out_of_range)
    dropped = {
        "random": int(random_drop.sum()),
        "grazing": int(grazing.sum()),
        "low_intensity": int(dim.sum()),
        "out_of_range": int(out_of_range.sum()),
    }
    return NoiseResult(keep, range_noisy, bias, dropped)


def scan_points(
    caster: EmbreeCaster,
    world_from_sensor: np.ndarray,
    pattern: RayPattern,
    refl_per_face: np.ndarray,
    cfg: LidarConfig,
    model: NoiseModel,
    rng: np.random.Generator | None,
) -> tuple[dict, dict, NoiseResult | None]:
    """Cast one revolution and return (clean, measured, noise) point dicts; rng None = noise off."""
    origin = world_from_sensor[:3, 3]
    dirs = _rotate(world_from_sensor[:3, :3], pattern.dirs_sensor)  # [N, 3] world
    ray, f, r, normal = cast_hits(caster, origin, dirs)
    in_range = r <= model.max_range
    if not in_range.all():
        sel = np.flatnonzero(in_range)
        ray, f, r, normal = ray[sel], f[sel], r[sel], np.take(normal, sel, axis=0)
    d = np.take(dirs, ray, axis=0)
    cos_inc = np.abs(_dot3(d, normal))
    range_m = cfg.scaling.units_to_metres(r)
    intensity = intensity_model(np.take(refl_per_face, f), cos_inc, range_m, cfg.attenuation_per_m)
    clean = {
        "xyz": origin + d * r[:, None],
        "range": r,
        "intensity": intensity,
        "ring": np.take(pattern.ring, ray),
        "azimuth": np.take(pattern.azimuth_rad, ray),
        "time": np.take(pattern.time_s, ray),
        "normal": normal,
        "face": f,
        "ray_index": ray.astype(np.int64),
    }
    if rng is None:
        return clean, dict(clean), None
    rings = int(pattern.ring.max()) + 1 if len(pattern.ring) else 0
    noise = apply_noise(r, clean["ring"], cos_inc, intensity, rings, model, rng)
    keep = np.flatnonzero(noise.keep)
    measured = {k: np.take(v, keep, axis=0) for k, v in clean.items() if k not in ("xyz", "range")}
    measured["range"] = np.take(noise.range_noisy, keep)
    measured["xyz"] = origin + np.take(d, keep, axis=0) * measured["range"][:, None]
    return clean, measured, noise


# --- files ----------------------------------------------------------------------------------


def write_scan_ply(path: Path, points: dict) -> None:
    """Binary little-endian PLY with the :data:`PLY_FIELDS` vertex properties."""
    from plyfile import PlyData, PlyElement

    n = len(points["range"])
    arr = np.empty(n, dtype=list(PLY_FIELDS))
    arr["x"], arr["y"], arr["z"] = points["xyz"].T
    arr["nx"], arr["ny"], arr["nz"] = points["normal"].T
    for key in ("range", "intensity", "ring", "azimuth", "time", "face"):
        arr[key] = points[key]
    PlyData([PlyElement.describe(arr, "vertex")], text=False, byte_order="<").write(str(path))


def write_scan_npz(path: Path, points: dict, world_from_sensor: np.ndarray, elevations_deg: np.ndarray) -> None:
    np.savez(
        path,
        xyz_world=points["xyz"].astype(np.float64),
        range=points["range"].astype(np.float64),
        intensity=points["intensity"].astype(np.float32),
        ring=points["ring"].astype(np.int16),
        azimuth=points["azimuth"].astype(np.float32),
        time=points["time"].astype(np.float64),
        normal_world=points["normal"].astype(np.float32),
        face=points["face"].astype(np.int32),
        ray_index=points["ray_index"].astype(np.int64),
        world_from_sensor=np.asarray(world_from_sensor, dtype=np.float64),
        elevations_deg=np.asarray(elevations_deg, dtype=np.float64),
    )


def render(ctx: SensorContext, cfg: LidarConfig) -> SensorOutput:
    """Scan ``ctx.asset`` from ``cfg.scans`` sampled poses; writes lidar/scan_XX{.ply,.npz,_clean.npz}."""
    preset = cfg.resolved_preset()
    model = NoiseModel.from_config(cfg, preset)
    rng = ctx.rng("lidar")
    mesh = ctx.asset.to_trimesh()
    caster = make_embree_caster(mesh)
    refl = reflectivity_per_face(ctx.asset, cfg.reflectivity)
    out_dir = Path(ctx.out_dir) / "lidar"
    out_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    scans_meta = []
    for k in range(cfg.scans):
        world_from_sensor = sample_sensor_pose(cfg, rng)
        elev = resolve_elevations_deg(preset, cfg.scaling, world_from_sensor, mesh.vertices)
        pattern = ray_pattern(elev, preset.columns, preset.rotation_hz)
        clean, measured, noise = scan_points(
            caster, world_from_sensor, pattern, refl, cfg, model, rng if cfg.noise else None
        )
        stem = f"scan_{k:02d}"
        write_scan_ply(out_dir / f"{stem}.ply", measured)
        write_scan_npz(out_dir / f"{stem}.npz", measured, world_from_sensor, elev)
        write_scan_npz(out_dir / f"{stem}_clean.npz", clean, world_from_sensor, elev)
        files[f"lidar_{stem}"] = f"lidar/{stem}.ply"
        files[f"lidar_{stem}_npz"] = f"lidar/{stem}.npz"
        files[f"lidar_{stem}_clean"] = f"lidar/{stem}_clean.npz"
        scans_meta.append(
            {
                "world_from_sensor": world_from_sensor.tolist(),
                "elevations_deg": elev.tolist(),
                "rays": int(len(pattern.ring)),
                "clean_points": int(len(clean["range"])),
                "points": int(len(measured["range"])),
                "bias_per_ring": [] if noise is None else noise.bias_per_ring.tolist(),
                "dropped": {} if noise is None else noise.dropped,
            }
        )
    meta = {
        "preset": preset.to_json(),
        "scaling": cfg.scaling.to_json(),
        "noise_on": bool(cfg.noise),
        "noise_units": dataclasses.asdict(model),
        "attenuation_per_m": float(cfg.attenuation_per_m),
        "reflectivity": dict(cfg.reflectivity),
        "sensor_frame": "x forward, y left, z up (Velodyne); upright, +x towards the object centre",
        "scans": scans_meta,
    }
    return SensorOutput(object_files=files, meta=meta)
