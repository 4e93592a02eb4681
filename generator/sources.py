"""Object sources: procedural families, mesh files (GLB/glTF, OBJ+MTL, PLY, STL, FBX), folders, lists, and
local Objaverse-style caches. Every source yields :class:`SourceItem` (uid + how to build it); building
returns a normalized :class:`ObjectAsset` or raises :class:`~polysense.core.errors.InputError` naming the file
and the problem.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
from pathlib import Path

import numpy as np

from polysense.core import frames
from polysense.core.errors import InputError
from polysense.generator.asset import Material, ObjectAsset, Part, normalization_transform
from polysense.generator.file_materials import gltf_material_extras, material_from_visual, read_gltf_json
from polysense.generator.procedural import make_procedural_asset, procedural_uids

MESH_EXTENSIONS = (".glb", ".gltf", ".obj", ".ply", ".stl", ".fbx")


@dataclasses.dataclass(frozen=True)
class SourceItem:
    uid: str
    kind: str  # "procedural" | "file"
    path: str = ""  # for files


def file_uid(path: Path) -> str:
    """Stable id from the file's bytes (first 16 hex digits of SHA-256), prefixed by its stem.

    A file in an Objaverse cache (``.../glbs/<group>/<uid>.glb``) keeps its Objaverse uid."""
    path = Path(path)
    if path.parent.parent.name == "glbs" and path.suffix == ".glb":
        return path.stem
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        digest = h.hexdigest()[:16]
    except OSError:
        digest = hashlib.sha256(str(path).encode()).hexdigest()[:16]  # unreadable: errors.jsonl will say why
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", path.stem)[:40]
    return f"{stem}-{digest}"


def resolve_source(source: str, count: int, procedural_families: tuple[str, ...] = ()) -> list[SourceItem]:
    """Turn the CLI ``--source`` into items.

    ``procedural`` -> ``count`` procedural objects; a mesh file; a folder (searched recursively); a ``.txt``
    list of paths (one per line, ``#`` comments); ``objaverse:<cache dir>`` (``<dir>/glbs/*/*.glb``).
    ``count`` > 0 caps the number of file items. Paths that do not exist are kept as items, so the run
    records them in errors.jsonl instead of dying."""
    if source == "procedural":
        return [SourceItem(uid, "procedural") for uid in procedural_uids(count, procedural_families or None)]
    paths: list[Path]
    if source.startswith("objaverse:"):
        root = Path(source.split(":", 1)[1]).expanduser()
        paths = sorted(root.glob("glbs/*/*.glb")) if (root / "glbs").is_dir() else sorted(root.rglob("*.glb"))
    else:
        p = Path(source).expanduser()
        if p.is_dir():
            paths = sorted(q for q in p.rglob("*") if q.suffix.lower() in MESH_EXTENSIONS and q.is_file())
        elif p.suffix.lower() == ".txt" and p.is_file():
            lines = [ln.strip() for ln in p.read_text().splitlines()]
            paths = [
                Path(ln).expanduser() if Path(ln).is_absolute() else p.parent / ln
                for ln in lines
                if ln and not ln.startswith("#")
            ]
        else:
            paths = [p]
    if count > 0:
        paths = paths[:count]
    return [SourceItem(file_uid(q), "file", str(q)) for q in paths]


def build_asset(item: SourceItem, dataset_seed: int, up_axis: str = "auto") -> ObjectAsset:
    if item.kind == "procedural":
        return make_procedural_asset(item.uid, dataset_seed)
    return load_file_asset(Path(item.path), uid=item.uid, up_axis=up_axis)


# --- mesh files -------------------------------------------------------------------------------


def _missing_obj_textures(path: Path) -> list[str]:
    """Texture files an OBJ's MTL libraries reference that do not exist (names may contain spaces)."""
    missing = []
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return missing
    for line in text.splitlines():
        if line.startswith("mtllib "):
            mtl = path.parent / line[len("mtllib ") :].strip()
            if not mtl.is_file():
                missing.append(f"material library {mtl.name}")
                continue
            for mline in mtl.read_text(errors="replace").splitlines():
                mline = mline.strip()
                if mline.lower().startswith(("map_kd ", "map_ka ")):
                    tex = mline.split(None, 1)[1].strip()
                    if not (mtl.parent / tex).is_file():
                        missing.append(tex)
    return missing


_TEXTURE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tga", ".tif", ".tiff", ".webp")


def _load_trimesh_scene(path: Path, ext: str, warnings: list[str]):
    """``trimesh.load`` of ``path`` as a scene, companion files (MTL, textures, .bin) from its folder.

    trimesh names the geometry after the file and hashes that name as UTF-8, which fails for a file name
    that is not valid UTF-8 (a surrogate-escaped ``str``); the resolver is given a UTF-8-safe spelling. A
    companion texture that does not decode is handed to trimesh as missing (a flat colour, as for a texture
    that is not there) with a warning, instead of failing the whole mesh when trimesh decodes it."""
    import io

    import trimesh
    from PIL import Image

    resolver = trimesh.resolvers.FilePathResolver(str(path))
    resolver.file_path = os.fsencode(path).decode("utf-8", "replace")
    resolver.file_name = os.path.basename(resolver.file_path)
    get = resolver.get

    def get_checked(name: str) -> bytes:
        data = get(name)
        if str(name).lower().endswith(_TEXTURE_EXTENSIONS):
            try:
                with Image.open(io.BytesIO(data)) as im:
                    if im.width * im.height > Image.MAX_IMAGE_PIXELS:
                        raise ValueError(f"{im.width}x{im.height} pixels")
                    im.load()
            except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
                warnings.append(f"texture {name!r} does not decode ({exc}): flat colour used")
                raise FileNotFoundError(name) from None
        return data

    resolver.get = get_checked
    return trimesh.load(
        io.BytesIO(path.read_bytes()), file_type=ext[1:], resolver=resolver, force="scene", process=False
    )


def load_file_asset(path: Path, uid: str | None = None, up_axis: str = "auto") -> ObjectAsset:
    """Load a mesh file, apply node transforms, move it into the Z-up world and normalize it.

    ``up_axis``: "auto" uses the format's convention (``frames.SOURCE_UP_AXIS``: glTF/OBJ Y up, PLY/STL/FBX
    Z up); "Y" or "Z" overrides it (e.g. the Stanford bunny PLY is Y up).

    Raises InputError (naming the file) for a missing, empty, truncated or unsupported file, a mesh with no
    faces, or non-finite vertices."""
    path = Path(path)
    uid = uid or file_uid(path)
    ext = path.suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise InputError(f"{path}: unsupported extension {ext!r} (supported: {', '.join(MESH_EXTENSIONS)})")
    if not path.exists():
        raise InputError(f"{path}: file does not exist")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: file is empty")
    warnings: list[str] = []
    raw_parts: list[tuple[np.ndarray, np.ndarray, Material, np.ndarray | None, np.ndarray | None, str]] = []
    if ext == ".fbx":
        from polysense.generator.fbx_source import load_fbx_parts

        for i, (v, f, info) in enumerate(load_fbx_parts(path)):
            base = tuple(float(c) for c in info.get("base_color", (0.8, 0.8, 0.8)))[:3]
            texture, uv = info.get("texture_rgb"), info.get("uv")
            if info.get("warning"):
                warnings.append(f"part_{i}: {info['warning']}")
            metal = info.get("metallic", 0) > 0.5
            mat = Material(
                "metal" if metal else ("textured_diffuse" if texture is not None else "textureless"),
                (1.0, 1.0, 1.0) if texture is not None else base,  # Blender's FBX import: the texture alone
                roughness=float(info.get("roughness", 0.6)),
                metallic=float(info.get("metallic", 0.0)),
                texture_rgb=texture,
                name=f"fbx_{i}",
            )
            raw_parts.append((np.asarray(v, float), np.asarray(f, np.int64), mat, uv, None, f"part_{i}"))
    else:
        if ext == ".obj":
            warnings += [f"missing {m!r}: flat colour used" for m in _missing_obj_textures(path)]
        try:
            scene = _load_trimesh_scene(path, ext, warnings)
        except Exception as exc:
            raise InputError(f"{path}: could not parse {ext} file ({type(exc).__name__}: {exc})") from exc
        extras = gltf_material_extras(read_gltf_json(path)) if ext in (".glb", ".gltf") else {}
        try:
            geoms = scene.dump()  # applies every node's world transform (multi-node glTF scenes)
        except Exception as exc:
            raise InputError(f"{path}: could not flatten the scene graph ({exc})") from exc
        for i, g in enumerate(geoms):
            if not hasattr(g, "faces") or len(g.faces) == 0:
                continue
            try:
                v, f = np.asarray(g.vertices, float), np.asarray(g.faces, np.int64)
            except (TypeError, ValueError, OverflowError) as exc:
                raise InputError(f"{path}: part {i} has unreadable vertices or faces ({exc})") from exc
            if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
                raise InputError(f"{path}: part {i} has vertices {v.shape} and faces {f.shape}, not [V,3] and [F,3]")
            mat, uv, vcol = material_from_visual(
                g.visual, f"part_{i}", len(v), warnings, extras, path.parent, ext not in (".glb", ".gltf")
            )
            raw_parts.append((v, f, mat, uv, vcol, f"part_{i}"))
    if not raw_parts:
        raise InputError(f"{path}: contains no triangle faces")
    all_v = np.concatenate([p[0] for p in raw_parts])
    if not np.all(np.isfinite(all_v)):
        raise InputError(f"{path}: vertices contain NaN or infinite values")
    for v, f, *_ in raw_parts:
        if f.min() < 0 or f.max() >= len(v):
            raise InputError(f"{path}: face indices out of range")
    axes = frames.world_from_source_axes(frames.SOURCE_UP_AXIS[ext] if up_axis == "auto" else up_axis)
    v_axes = all_v @ axes[:3, :3].T
    try:
        norm = normalization_transform(v_axes.min(0), v_axes.max(0))
    except ValueError as exc:  # every vertex at one point, or a bounding box beyond float range
        raise InputError(f"{path}: {exc}") from exc
    world_from_source = norm @ axes
    parts = tuple(
        Part(frames.transform_points(world_from_source, v), f, mat, uv=uv, vertex_colors_rgb=vcol, name=name)
        for v, f, mat, uv, vcol, name in raw_parts
    )
    return ObjectAsset(
        uid=uid,
        source=str(path),
        parts=parts,
        world_from_source=world_from_source,
        family=f"file{ext}",
        warnings=tuple(warnings),
    )
