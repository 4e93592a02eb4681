"""3D ground truth for primitive 3D supervision: surface samples with normals, near-surface SDF / occupancy.

Everything is in the world frame (Z up, normalized object). Signed distance is negative inside.

Inside test (meshes may be non-watertight). Two methods, chosen by ``PointsConfig.inside_test``:

* ``"winding"``: the generalized winding number (Jacobson et al. 2013), the sum of the solid angles of
  all triangles seen from the point divided by 4 pi, inside where it exceeds 0.5. Exact on watertight
  meshes, degrades gracefully on holes and self-intersections; O(points x faces) in chunked numpy.
* ``"ray_vote"``: ray parity with Embree in ``ray_votes`` fixed, well-spread directions, inside by majority.
  Fast on large meshes; a ray escaping through a hole is outvoted by the others.
* ``"auto"`` (default): ``"winding"`` while points x faces <= ``winding_budget``, else ``"ray_vote"``.

The unsigned distance is the exact point-triangle distance from ``trimesh.proximity.closest_point``.
The winding number and ray parity are twins: the tests compare them with each other and with
``trimesh``'s containment on watertight meshes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import numpy as np

from polysense.generator.sensor_api import SensorContext, SensorOutput


@dataclasses.dataclass(frozen=True)
class PointsConfig:
    """How many 3D ground-truth points to sample, and where."""

    surface_count: int = 16384
    """Area-uniform surface samples."""
    near_surface_count: int = 16384
    """Surface samples displaced by isotropic Gaussian noise, split evenly over ``near_surface_sigmas``."""
    near_surface_sigmas: tuple[float, ...] = (0.005, 0.02, 0.05)
    """Standard deviations (world units) of the near-surface displacements."""
    uniform_count: int = 4096
    """Points uniform in the object's bounding box grown by ``box_padding`` on every side."""
    box_padding: float = 0.05
    """World units added to each side of the bounding box for the uniform points."""
    inside_test: Literal["auto", "winding", "ray_vote"] = "auto"
    """How inside/outside is decided (see the module docstring)."""
    winding_budget: int = 30_000_000
    """"auto" uses the winding number while points x faces stays below this (~1e7 pairs/s here, so ~3 s)."""
    ray_votes: int = 5
    """Rays per point for "ray_vote" (odd)."""

    def __post_init__(self) -> None:
        if min(self.surface_count, self.near_surface_count, self.uniform_count) < 0:
            raise ValueError("surface_points: point counts must be >= 0")
        if self.near_surface_count and (not self.near_surface_sigmas or min(self.near_surface_sigmas) <= 0):
            raise ValueError(f"surface_points: near_surface_sigmas must be positive, got {self.near_surface_sigmas}")
        if self.inside_test not in ("auto", "winding", "ray_vote"):
            raise ValueError(f"surface_points: unknown inside_test {self.inside_test!r}")
        if self.ray_votes < 1 or self.ray_votes % 2 == 0:
            raise ValueError(f"surface_points: ray_votes must be a positive odd number, got {self.ray_votes}")


def face_areas_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Areas [F] and unit normals [F,3] (zero for degenerate faces) of triangles."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # [F, 3, 3]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.sqrt(cross[:, 0] ** 2 + cross[:, 1] ** 2 + cross[:, 2] ** 2)  # element-wise: bit-reproducible
    normals = np.divide(cross, norm[:, None], out=np.zeros_like(cross), where=norm[:, None] > 0)
    return 0.5 * norm, normals


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform samples: points [N,3], face normals [N,3], face index [N]."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    areas, normals = face_areas_normals(vertices, faces)
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("surface_points: mesh has zero surface area")
    cdf = np.cumsum(areas) / total
    face = np.minimum(np.searchsorted(cdf, rng.random(count), side="right"), len(faces) - 1)
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)  # uniform barycentrics: (1 - sqrt r1, sqrt r1 (1 - r2), sqrt r1 r2)
    bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    tri = vertices[faces[face]]  # [N, 3, 3]
    # element-wise (not einsum, whose summation order may vary with alignment): same seed -> same bits
    points = bary[:, 0:1] * tri[:, 0] + bary[:, 1:2] * tri[:, 1] + bary[:, 2:3] * tri[:, 2]
    return points, normals[face], face


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, chunk: int = 1_000_000) -> np.ndarray:
    """Generalized winding number [P] of points [P,3] w.r.t. triangles (Van Oosterom-Strackee solid angles)."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # [F, 3, 3]
    points = np.asarray(points, dtype=np.float64)
    out = np.empty(len(points))
    step = max(1, chunk // max(len(tri), 1))
    for s in range(0, len(points), step):
        p = points[s : s + step, None, :]  # [p, 1, 3]
        a, b, c = tri[None, :, 0] - p, tri[None, :, 1] - p, tri[None, :, 2] - p  # [p, F, 3]
        la, lb, lc = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1), np.linalg.norm(c, axis=-1)
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("pfi,pfi->pf", a, b) * lc
            + np.einsum("pfi,pfi->pf", a, c) * lb
            + np.einsum("pfi,pfi->pf", b, c) * la
        )
        out[s : s + step] = np.arctan2(det, den).sum(axis=1) / (2.0 * np.pi)  # solid angle = 2 atan2
    return out


#: Fixed, well-spread, non-axis-aligned directions for ray voting (no randomness needed).
_VOTE_DIRS = np.array(
    [[0.5773, 0.5774, 0.5773], [-0.6123, 0.3536, 0.7071], [0.2588, -0.9107, 0.3220], [-0.4472, -0.3873, -0.8062],
     [0.8090, -0.1545, -0.5670], [-0.9063, 0.4226, -0.0191], [0.1087, 0.8660, -0.4880]]
)  # fmt: skip


def inside_ray_vote(mesh, points: np.ndarray, votes: int = 5) -> np.ndarray:
    """Inside [P] bool by majority of ray parities (Embree, all hits counted) in ``votes`` directions."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    if votes > len(_VOTE_DIRS):
        raise ValueError(f"surface_points: at most {len(_VOTE_DIRS)} ray votes, got {votes}")
    points = np.asarray(points, dtype=np.float64)
    dirs = _VOTE_DIRS[:votes] / np.linalg.norm(_VOTE_DIRS[:votes], axis=1, keepdims=True)
    caster = RayMeshIntersector(mesh)
    odd = np.zeros(len(points), dtype=np.int64)
    for d in dirs:
        _, index_ray = caster.intersects_id(points, np.broadcast_to(d, points.shape), multiple_hits=True)
        odd += np.bincount(index_ray, minlength=len(points)) % 2
    return odd * 2 > votes


def inside_mask(mesh, points: np.ndarray, cfg: PointsConfig) -> tuple[np.ndarray, str]:
    """Inside [P] bool and the method used ("winding" or "ray_vote")."""
    method = cfg.inside_test
    if method == "auto":
        method = "winding" if len(points) * len(mesh.faces) <= cfg.winding_budget else "ray_vote"
    if method == "winding":
        return winding_number(mesh.vertices, mesh.faces, points) > 0.5, method
    return inside_ray_vote(mesh, points, cfg.ray_votes), method


def signed_distance(mesh, points: np.ndarray, cfg: PointsConfig = PointsConfig()) -> tuple[np.ndarray, np.ndarray, str]:
    """Signed distance [P] (negative inside) of points [P,3] to a ``trimesh.Trimesh``, inside [P], method."""
    import trimesh

    points = np.asarray(points, dtype=np.float64)
    _, dist, _ = trimesh.proximity.closest_point(mesh, points)
    inside, method = inside_mask(mesh, points, cfg)
    return np.where(inside, -dist, dist), inside, method


def near_surface_points(
    vertices: np.ndarray, faces: np.ndarray, bounds_world: np.ndarray, cfg: PointsConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Query points [M,3] and their source [M] (index into ``near_surface_sigmas``, -1 = uniform in box)."""
    sigmas = np.asarray(cfg.near_surface_sigmas, dtype=np.float64)
    n = cfg.near_surface_count
    src = np.arange(n) % len(sigmas) if n else np.zeros(0, dtype=np.int64)
    base, _, _ = sample_surface(vertices, faces, n, rng) if n else (np.zeros((0, 3)), None, None)
    near = base + rng.standard_normal((n, 3)) * sigmas[src][:, None]
    lo = np.asarray(bounds_world[0], dtype=np.float64) - cfg.box_padding
    hi = np.asarray(bounds_world[1], dtype=np.float64) + cfg.box_padding
    uniform = lo + rng.random((cfg.uniform_count, 3)) * (hi - lo)
    points = np.concatenate([near, uniform])
    source = np.concatenate([src, np.full(cfg.uniform_count, -1)]).astype(np.int8)
    return points, source


def render(ctx: SensorContext, cfg: PointsConfig) -> SensorOutput:
    """Write points/surface.npz and points/near_surface.npz for ``ctx.asset``."""
    rng = ctx.rng("points")
    mesh = ctx.asset.to_trimesh()
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    out_dir = Path(ctx.out_dir) / "points"
    out_dir.mkdir(parents=True, exist_ok=True)
    pts, normals, face = sample_surface(vertices, faces, cfg.surface_count, rng)
    np.savez(
        out_dir / "surface.npz",
        points_world=pts.astype(np.float32),
        normals_world=normals.astype(np.float32),
        face_index=face.astype(np.int32),
    )
    query, source = near_surface_points(vertices, faces, ctx.asset.bounds_world(), cfg, rng)
    if len(query):
        sdf, inside, method = signed_distance(mesh, query, cfg)
    else:  # near-surface and uniform counts both 0: only surface samples were asked for
        sdf, inside, method = np.zeros(0), np.zeros(0, dtype=bool), "none"
    np.savez(
        out_dir / "near_surface.npz",
        points_world=query.astype(np.float32),
        sdf=sdf.astype(np.float32),
        occupancy=inside.astype(np.uint8),
        source=source,
    )
    meta = {
        "config": dataclasses.asdict(cfg),
        "inside_method": method,
        "watertight": bool(mesh.is_watertight),
        "surface_points": int(len(pts)),
        "near_surface_points": int(len(query)),
        "occupancy_fraction": float(inside.mean()) if len(inside) else 0.0,
        "frame": "world (Z up), sdf negative inside, world units",
    }
    return SensorOutput(
        object_files={"surface_points": "points/surface.npz", "near_surface_points": "points/near_surface.npz"},
        meta=meta,
    )
