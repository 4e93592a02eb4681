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


ALPHA_MODES: tuple[str, ...] = ("OPAQUE", "MASK", "BLEND")


def _check_map(value: np.ndarray | None, what: str, channels: int | None) -> None:
    """A texture map is uint8 [H, W, channels] (or [H, W] when ``channels`` is None)."""
    if value is None:
        return
    a = np.asarray(value)
    shape_ok = a.ndim == 2 if channels is None else (a.ndim == 3 and a.shape[2] == channels)
    if a.dtype != np.uint8 or not shape_ok or a.shape[0] == 0 or a.shape[1] == 0:
        want = "[H,W]" if channels is None else f"[H,W,{channels}]"
        raise ValueError(f"Material {what} must be uint8 {want}, got {a.dtype} {a.shape}")


@dataclasses.dataclass(frozen=True)
class Material:
    """A physically based material description shared by all renderers (glTF 2.0 metallic-roughness).

    ``base_color_rgb`` is linear RGB in [0, 1]. ``texture_rgb`` (optional) is an sRGB-encoded uint8 image
    [H, W, 3] multiplying the base colour, looked up with the part's ``uv`` (origin bottom-left, glTF-style
    v flipped: row 0 of the array is v = 1). Every other map uses the same ``uv`` and row order:

    * ``texture_alpha`` [H, W] uint8, straight (not premultiplied) coverage multiplying ``alpha``; both are
      used only when ``alpha_mode`` is "MASK" (opaque where alpha >= ``alpha_cutoff``, else cut out) or
      "BLEND" (partial coverage); "OPAQUE" ignores alpha, as glTF does.
    * ``metallic_roughness_texture`` [H, W, 3] uint8, linear: G multiplies ``roughness``, B ``metallic``.
    * ``normal_texture`` [H, W, 3] uint8, tangent space (+Y up, glTF/OpenGL), ``normal_scale`` its strength.
    * ``bump_texture`` [H, W] uint8 height (OBJ ``bump``), ``bump_strength`` its strength.
    * ``emission_rgb`` linear radiance (W/(sr m^2) in Cycles units; 1.0 renders as white), multiplied by
      ``emission_texture`` [H, W, 3] uint8 sRGB when given.

    ``double_sided`` False makes back faces (seen against the winding) invisible, as glTF's single-sided
    materials are in a rasterizer. The defaults describe a plain opaque two-sided surface, so procedural
    materials, which set none of these fields, build exactly the shader they always did.
    """

    category: str
    base_color_rgb: tuple[float, float, float] = (0.8, 0.8, 0.8)
    roughness: float = 0.5
    metallic: float = 0.0
    ior: float = 1.5
    transmission: float = 0.0
    texture_rgb: np.ndarray | None = dataclasses.field(default=None, compare=False, repr=False)
    name: str = ""
    alpha: float = 1.0
    alpha_mode: str = "OPAQUE"
    alpha_cutoff: float = 0.5
    texture_alpha: np.ndarray | None = dataclasses.field(default=None, compare=False, repr=False)
    metallic_roughness_texture: np.ndarray | None = dataclasses.field(default=None, compare=False, repr=False)
    normal_texture: np.ndarray | None = dataclasses.field(default=None, compare=False, repr=False)
    normal_scale: float = 1.0
    bump_texture: np.ndarray | None = dataclasses.field(default=None, compare=False, repr=False)
    bump_strength: float = 1.0
    emission_rgb: tuple[float, float, float] = (0.0, 0.0, 0.0)
    emission_texture: np.ndarray | None = dataclasses.field(default=None, compare=False, repr=False)
    double_sided: bool = True

    def __post_init__(self) -> None:
        if self.category not in MATERIAL_CATEGORIES:
            raise ValueError(f"unknown material category {self.category!r}; expected one of {MATERIAL_CATEGORIES}")
        if self.alpha_mode not in ALPHA_MODES:
            raise ValueError(f"unknown alpha mode {self.alpha_mode!r}; expected one of {ALPHA_MODES}")
        if self.texture_rgb is not None:  # an RGBA texture_rgb is accepted; its alpha is not used
            a = np.asarray(self.texture_rgb)
            if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] not in (3, 4):
                raise ValueError(f"Material texture_rgb must be uint8 [H,W,3], got {a.dtype} {a.shape}")
        _check_map(self.texture_alpha, "texture_alpha", None)
        _check_map(self.metallic_roughness_texture, "metallic_roughness_texture", 3)
        _check_map(self.normal_texture, "normal_texture", 3)
        _check_map(self.bump_texture, "bump_texture", None)
        _check_map(self.emission_texture, "emission_texture", 3)

    @property
    def uses_alpha(self) -> bool:
        """Whether coverage below 1 can show: a MASK or BLEND material with an alpha below 1 somewhere."""
        return self.alpha_mode != "OPAQUE" and (self.alpha < 1.0 or self.texture_alpha is not None)

    @property
    def emits(self) -> bool:
        return any(float(c) > 0.0 for c in self.emission_rgb)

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
            "alpha": float(self.alpha),
            "alpha_mode": self.alpha_mode,
            "alpha_cutoff": float(self.alpha_cutoff),
            "emission_rgb": [float(c) for c in self.emission_rgb],
            "normal_scale": float(self.normal_scale),
            "bump_strength": float(self.bump_strength),
            "double_sided": bool(self.double_sided),
            "maps": [
                k
                for k, v in (
                    ("base_color", self.texture_rgb),
                    ("alpha", self.texture_alpha),
                    ("metallic_roughness", self.metallic_roughness_texture),
                    ("normal", self.normal_texture),
                    ("bump", self.bump_texture),
                    ("emission", self.emission_texture),
                )
                if v is not None
            ],
        }


def material_from_json(d: dict) -> Material:
    """The scalar fields of :meth:`Material.to_json` back as a Material (texture maps are not stored there)."""
    fields = {f.name for f in dataclasses.fields(Material)}
    kwargs = {k: v for k, v in d.items() if k in fields}
    for k in ("base_color_rgb", "emission_rgb"):
        if k in kwargs:
            kwargs[k] = tuple(float(c) for c in kwargs[k])
    return Material(**kwargs)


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
