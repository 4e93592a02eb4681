"""Procedural object families: seeded, download-free shapes that cover what reconstruction finds hard.

Each family is a function ``(rng) -> list[(vertices, faces)]`` building one object in arbitrary units;
:func:`make_procedural_asset` assigns materials, UVs and textures, then applies the Objaverse normalization.

=============  ==========================================================
family         covers
=============  ==========================================================
blob           smooth, organic, concave
rock           sharp, convex (faceted hull)
box_stack      sharp, multi-part
torus          smooth, genus 1
cup            thin shell, concave, genus 1 (handle), multi-part
table          thin rods, multi-part, sharp
wireframe      wires (thin), genus > 0
vase           smooth surface of revolution, concave profile
gear           sharp, concave teeth, genus 1 (hole)
=============  ==========================================================
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh

from polysense.core.seeding import rng_for
from polysense.generator.asset import ObjectAsset, Part, normalization_transform
from polysense.generator.materials import sample_material

MeshList = list[tuple[np.ndarray, np.ndarray]]


def _mesh(m: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _rot_z(angle: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(angle, [0, 0, 1])


def blob(rng: np.random.Generator) -> MeshList:
    sphere = trimesh.creation.icosphere(subdivisions=4)
    d = sphere.vertices.copy()
    r = np.ones(len(d))
    for _ in range(int(rng.integers(3, 7))):
        freq = rng.normal(size=3) * rng.uniform(1.0, 3.0)
        r += rng.uniform(0.05, 0.22) * np.sin(d @ freq + rng.uniform(0, 2 * np.pi))
    stretch = rng.uniform(0.6, 1.4, size=3)
    return [(d * r[:, None] * stretch, sphere.faces)]


def rock(rng: np.random.Generator) -> MeshList:
    pts = rng.normal(size=(int(rng.integers(12, 40)), 3)) * rng.uniform(0.5, 1.5, size=3)
    return [_mesh(trimesh.convex.convex_hull(pts))]


def box_stack(rng: np.random.Generator) -> MeshList:
    out, z = [], 0.0
    for _ in range(int(rng.integers(2, 5))):
        ext = rng.uniform(0.3, 1.0, size=3)
        tf = _rot_z(rng.uniform(0, np.pi))
        tf[:3, 3] = [rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), z + ext[2] / 2]
        out.append(_mesh(trimesh.creation.box(extents=ext, transform=tf)))
        z += ext[2]
    return out


def torus(rng: np.random.Generator) -> MeshList:
    major = 1.0
    minor = rng.uniform(0.12, 0.45)
    m = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=64, minor_sections=24)
    tilt = trimesh.transformations.rotation_matrix(rng.uniform(0, np.pi / 2), [1, 0, 0])
    return [_mesh(m.apply_transform(tilt))]


def cup(rng: np.random.Generator) -> MeshList:
    radius, height = rng.uniform(0.3, 0.5), rng.uniform(0.6, 1.1)
    wall = rng.uniform(0.015, 0.04)  # thin shell
    profile = np.array(
        [
            [0, 0],
            [radius, 0],
            [radius * rng.uniform(1.0, 1.25), height],
            [radius - wall, height],
            [radius - wall, wall],
            [0, wall],
        ]
    )
    body = trimesh.creation.revolve(profile, sections=48)
    handle = trimesh.creation.torus(
        major_radius=height * 0.28, minor_radius=wall * 1.6, major_sections=32, minor_sections=10
    )
    tf = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
    tf[:3, 3] = [radius + height * 0.2, 0.0, height * 0.5]
    return [_mesh(body), _mesh(handle.apply_transform(tf))]


def table(rng: np.random.Generator) -> MeshList:
    w, d, h = rng.uniform(0.8, 1.2), rng.uniform(0.5, 1.0), rng.uniform(0.5, 0.9)
    top_t = rng.uniform(0.03, 0.08)
    leg_r = rng.uniform(0.012, 0.035)  # thin rods
    out = [
        _mesh(
            trimesh.creation.box(extents=[w, d, top_t], transform=trimesh.transformations.translation_matrix([0, 0, h]))
        )
    ]
    inset = rng.uniform(0.05, 0.15)
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = [sx * (w / 2 - inset), sy * (d / 2 - inset)]
            out.append(_mesh(trimesh.creation.cylinder(radius=leg_r, segment=[[*p, 0.0], [*p, h]], sections=10)))
    return out


def wireframe(rng: np.random.Generator) -> MeshList:
    hull = trimesh.convex.convex_hull(rng.normal(size=(int(rng.integers(6, 12)), 3)))
    r = rng.uniform(0.015, 0.04) * float(hull.scale)
    parts = []
    for a, b in hull.edges_unique:
        parts.append(trimesh.creation.cylinder(radius=r, segment=hull.vertices[[a, b]], sections=8))
    for v in hull.vertices:
        parts.append(trimesh.creation.icosphere(subdivisions=1, radius=r * 1.6).apply_translation(v))
    return [_mesh(trimesh.util.concatenate(parts))]


def vase(rng: np.random.Generator) -> MeshList:
    z = np.linspace(0, 1, 24) * rng.uniform(1.0, 2.0)
    r = 0.35 + sum(rng.uniform(0.03, 0.15) * np.sin(z * rng.uniform(1.5, 5) + rng.uniform(0, 6)) for _ in range(3))
    r = np.clip(r, 0.06, None)
    profile = np.concatenate([[[0.0, 0.0]], np.stack([r, z], 1), [[0.0, z[-1]]]])
    return [_mesh(trimesh.creation.revolve(profile, sections=48))]


def gear(rng: np.random.Generator) -> MeshList:
    """A toothed ring extruded along Z: polar strips between an inner circle and a toothed outline."""
    teeth = int(rng.integers(6, 16))
    r_in, r_root = rng.uniform(0.15, 0.35), rng.uniform(0.6, 0.75)
    r_tip = r_root + rng.uniform(0.1, 0.25)
    thick = rng.uniform(0.15, 0.4)
    n = teeth * 8
    theta = np.arange(n) * 2 * np.pi / n
    phase = (np.arange(n) % 8) / 8.0
    r_out = np.where((phase >= 0.125) & (phase < 0.5), r_tip, r_root)
    rings = [(r_in, 0.0), (r_out, 0.0), (r_out, thick), (r_in, thick)]  # bottom-in, bottom-out, top-out, top-in
    verts = np.concatenate(
        [
            np.stack([np.broadcast_to(rr, n) * np.cos(theta), np.broadcast_to(rr, n) * np.sin(theta), np.full(n, z)], 1)
            for rr, z in rings
        ]
    )
    faces = []
    k = np.arange(n)
    k1 = (k + 1) % n
    for a, b in [(0, 1), (1, 2), (2, 3), (3, 0)]:  # bottom, outer wall, top, inner wall
        ia, ib = a * n, b * n
        faces += [np.stack([ia + k, ib + k, ib + k1], 1), np.stack([ia + k, ib + k1, ia + k1], 1)]
    m = trimesh.Trimesh(verts, np.concatenate(faces), process=True)
    trimesh.repair.fix_normals(m)
    return [_mesh(m)]


FAMILIES: dict[str, Callable[[np.random.Generator], MeshList]] = {
    "blob": blob,
    "rock": rock,
    "box_stack": box_stack,
    "torus": torus,
    "cup": cup,
    "table": table,
    "wireframe": wireframe,
    "vase": vase,
    "gear": gear,
}

SHAPE_TAGS: dict[str, tuple[str, ...]] = {
    "blob": ("smooth", "organic", "concave"),
    "rock": ("sharp", "convex"),
    "box_stack": ("sharp", "multi_part"),
    "torus": ("smooth", "genus_1"),
    "cup": ("thin_shell", "concave", "genus_1", "multi_part"),
    "table": ("thin_rods", "multi_part", "sharp"),
    "wireframe": ("wires", "thin_rods", "genus_n"),
    "vase": ("smooth", "concave"),
    "gear": ("sharp", "concave", "genus_1"),
}


def spherical_uv(vertices: np.ndarray) -> np.ndarray:
    """Per-vertex UVs [V,2] from a spherical projection about the part's bbox centre."""
    c = 0.5 * (vertices.min(0) + vertices.max(0))
    d = vertices - c
    u = np.arctan2(d[:, 1], d[:, 0]) / (2 * np.pi) + 0.5
    span = max(float(np.ptp(d[:, 2])), 1e-9)
    v = (d[:, 2] - d[:, 2].min()) / span
    return np.stack([u, v], 1)


def procedural_uid(family: str, index: int) -> str:
    return f"proc-{family}-{index:05d}"


def family_of_uid(uid: str) -> str:
    parts = uid.split("-")
    if len(parts) != 3 or parts[0] != "proc" or parts[1] not in FAMILIES:
        raise ValueError(f"{uid!r} is not a procedural uid (expected proc-<family>-<index>)")
    return parts[1]


def make_procedural_asset(uid: str, dataset_seed: int, category: str | None = None) -> ObjectAsset:
    """Build the procedural object ``uid`` (``proc-<family>-<index>``) for ``dataset_seed``, normalized.

    ``category`` forces every part's material category (otherwise drawn per part)."""
    family = family_of_uid(uid)
    shape_rng = rng_for(dataset_seed, uid, "shape")
    material_rng = rng_for(dataset_seed, uid, "materials")
    meshes = FAMILIES[family](shape_rng)
    all_v = np.concatenate([v for v, _ in meshes])
    norm = normalization_transform(all_v.min(0), all_v.max(0))
    parts = []
    for i, (v, f) in enumerate(meshes):
        v_world = v @ norm[:3, :3].T + norm[:3, 3]
        mat = sample_material(material_rng, category)
        parts.append(Part(v_world, np.asarray(f, np.int64), mat, uv=spherical_uv(v_world), name=f"{family}_{i}"))
    return ObjectAsset(
        uid=uid,
        source=f"procedural:{family}",
        parts=tuple(parts),
        world_from_source=norm,
        family=family,
        shape_tags=SHAPE_TAGS[family],
    )


def procedural_uids(count: int, families: tuple[str, ...] | None = None, start: int = 0) -> list[str]:
    """``count`` uids cycling through ``families`` (all by default): proc-blob-00000, proc-rock-00001, ..."""
    fams = tuple(families or FAMILIES)
    for f in fams:
        if f not in FAMILIES:
            raise ValueError(f"unknown procedural family {f!r}; known: {sorted(FAMILIES)}")
    return [procedural_uid(fams[i % len(fams)], i) for i in range(start, start + count)]
