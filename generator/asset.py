"""The renderer-agnostic object model: a normalized object made of parts, each with one material.

Every renderer adapter (Cycles, Mitsuba, pyrender, Embree) consumes an :class:`ObjectAsset`; nothing here
imports a renderer. Vertices are in the polysense world frame (Z up, metres of the normalized object,
see :mod:`polysense.core.frames`).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

MaterialCategory = Literal["textured_diffuse", "textureless", "glossy_plastic", "metal", "glass"]
MATERIAL_CATEGORIES: tuple[str, ...] = ("textured_diffuse", "textureless", "glossy_plastic", "metal", "glass")


@dataclasses.dataclass(frozen=True)
class Material:
    """A physically based material description shared by all renderers.

    ``base_color_rgb`` is linear RGB in [0, 1]. ``texture_rgb`` (optional) is an sRGB-encoded uint8 image
    [H, W, 3] multiplying the base colour, looked up with the part's ``uv`` (origin bottom-left, glTF-style
    v flipped: row 0 of the array is v = 1).
    """

    category: str
    base_color_rgb: tuple[float, float, float] = (0.8, 0.8, 0.8)
    roughness: float = 0.5
    metallic: float = 0.0
    ior: float = 1.5
    transmission: float = 0.0
    texture_rgb: np.ndarray | None = dataclasses.field(default=None, compare=False, repr=False)
    name: str = ""

    def __post_init__(self) -> None:
        if self.category not in MATERIAL_CATEGORIES:
            raise ValueError(f"unknown material category {self.category!r}; expected one of {MATERIAL_CATEGORIES}")

    def to_json(self) -> dict:
        return {
            "category": self.category,
            "name": self.name,
            "base_color_rgb": [float(c) for c in self.base_color_rgb],
            "roughness": float(self.roughness),
            "metallic": float(self.metallic),
            "ior": float(self.ior),
            "transmission": float(self.transmission),
            "textured": self.texture_rgb is not None,
        }


@dataclasses.dataclass(frozen=True)
class Part:
    """One triangle mesh with one material.

    vertices_world: [V, 3] float64; faces: [F, 3] int64; uv: [V, 2] float64 or None;
    vertex_colors_rgb: [V, 3] float in [0, 1] (linear) or None.
    """

    vertices_world: np.ndarray
    faces: np.ndarray
    material: Material
    uv: np.ndarray | None = None
    vertex_colors_rgb: np.ndarray | None = None
    name: str = ""


@dataclasses.dataclass(frozen=True)
class ObjectAsset:
    """A normalized object: parts in the world frame plus where it came from.

    ``world_from_source`` is the 4x4 similarity (axis change, uniform scale, translation) applied to the
    source file's coordinates; identity for procedural objects (already built normalized).
    ``warnings`` collects recoverable problems (a missing texture replaced by a flat colour, ...).
    """

    uid: str
    source: str
    parts: tuple[Part, ...]
    world_from_source: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    family: str = ""
    shape_tags: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()

    @property
    def categories(self) -> list[str]:
        return sorted({p.material.category for p in self.parts})

    def merged(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All parts as one mesh: vertices [V,3], faces [F,3], part index per face [F]."""
        verts, faces, part_idx, offset = [], [], [], 0
        for i, p in enumerate(self.parts):
            verts.append(p.vertices_world)
            faces.append(p.faces + offset)
            part_idx.append(np.full(len(p.faces), i, dtype=np.int64))
            offset += len(p.vertices_world)
        return np.concatenate(verts), np.concatenate(faces).astype(np.int64), np.concatenate(part_idx)

    def bounds_world(self) -> np.ndarray:
        """[2, 3] min/max corners of all vertices."""
        v = np.concatenate([p.vertices_world for p in self.parts])
        return np.stack([v.min(0), v.max(0)])

    def to_trimesh(self):
        """Merged geometry as a ``trimesh.Trimesh`` (no visuals), for ray casting and GT export."""
        import trimesh

        v, f, _ = self.merged()
        return trimesh.Trimesh(vertices=v, faces=f, process=False)


def normalization_transform(bounds_min: np.ndarray, bounds_max: np.ndarray) -> np.ndarray:
    """Objaverse normalization [4,4]: scale so the largest bbox side is 1, then centre the box at 0."""
    extent = np.asarray(bounds_max, dtype=np.float64) - np.asarray(bounds_min, dtype=np.float64)
    largest = float(extent.max())
    if not np.isfinite(largest) or largest <= 0.0:
        raise ValueError(f"degenerate bounding box (extent {extent.tolist()})")
    scale = 1.0 / largest
    centre = 0.5 * (np.asarray(bounds_min) + np.asarray(bounds_max))
    out = np.eye(4) * scale
    out[3, 3] = 1.0
    out[:3, 3] = -centre * scale
    return out
