"""Materials of mesh files as :class:`~polysense.generator.asset.Material`: glTF 2.0 metallic-roughness and
OBJ/MTL maps, checked, with what a file gets wrong recorded as a warning instead of failing deep in Blender.

glTF: trimesh's ``PBRMaterial`` gives base colour (texture x factor, with its alpha), the metallic-roughness
texture (G roughness, B metallic, x factors), the normal and emissive textures, emissive factor, alpha mode
and cut-off, and double-sidedness. What trimesh drops is read from the file's JSON (:func:`gltf_material_extras`):
the normal map's ``scale``, ``KHR_materials_transmission``, ``KHR_materials_emissive_strength`` and
``KHR_materials_ior``. The occlusion texture is not used: Cycles traces occlusion itself.

OBJ/MTL: ``map_Kd`` (trimesh), ``d`` / ``Tr`` (dissolve, 1 - transparency; a value that would hide the whole
part, ``d 0`` or ``Tr 1``, is read as opaque with a warning, since ``Tr 1`` is how MeshLab and other exporters
write an opaque material), ``map_d`` (alpha map), ``norm``
(tangent-space normal map) and ``map_Bump`` / ``bump`` (a height map, or a normal map when the image looks
like one: blue-dominant around (0.5, 0.5, 1)), with the ``-bm`` multiplier.
"""

from __future__ import annotations

import io
import json
import struct
from pathlib import Path

import numpy as np

from polysense.core import image_io
from polysense.generator.asset import Material


def to_linear(c_srgb: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1 EOTF), clipped to [0, 1] first."""
    return image_io.srgb_to_linear(c_srgb, np.float64)


def checked_factor(
    value, default: float, what: str, warnings: list[str], lo: float = -np.inf, hi: float = np.inf
) -> float:
    """A material scalar from a file: a finite number in [lo, hi] (clamped, with a warning), else ``default``."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = float("nan")
    if not np.isfinite(x):
        warnings.append(f"{what} {value!r} is not a finite number: {default} used")
        return default
    if x < lo or x > hi:
        clamped = float(np.clip(x, lo, hi))
        warnings.append(f"{what} {x:g} is outside [{lo:g}, {hi:g}]: {clamped:g} used")
        return clamped
    return x


# --- glTF JSON: what trimesh drops ------------------------------------------------------------------------


def read_gltf_json(path: Path) -> dict | None:
    """The JSON document of a ``.gltf`` or ``.glb`` file, or None when it cannot be read (trimesh, which
    parses the file too, reports that)."""
    try:
        data = Path(path).read_bytes()
        if data[:4] == b"glTF":
            if len(data) < 20:
                return None
            length, kind = struct.unpack_from("<I4s", data, 12)
            if kind != b"JSON" or 20 + length > len(data):
                return None
            doc = json.loads(data[20 : 20 + length].decode("utf-8"))
        else:
            doc = json.loads(data.decode("utf-8"))
    except (OSError, ValueError, UnicodeDecodeError, struct.error):
        return None
    return doc if isinstance(doc, dict) else None


def _texture_name(doc: dict, ref: dict) -> str:
    """The image a glTF texture reference points at: its URI, its name, or "image <i>"."""
    try:
        source = doc["textures"][ref["index"]].get("source")
        image = doc["images"][source]
        return str(image.get("uri") or image.get("name") or f"image {source}")[:200]
    except (KeyError, IndexError, TypeError, AttributeError):
        return f"texture {ref.get('index')!r}"


def _material_extras(mat: dict, doc: dict) -> dict:
    """Fields of one glTF material JSON object that trimesh's PBRMaterial does not keep, and the image each
    texture slot names (``textures``: trimesh drops a texture it cannot read without saying so)."""
    out: dict = {"textures": {}}
    normal = mat.get("normalTexture")
    if isinstance(normal, dict) and "scale" in normal:
        out["normal_scale"] = normal["scale"]
    ext = mat.get("extensions")
    ext = ext if isinstance(ext, dict) else {}
    trans = ext.get("KHR_materials_transmission")
    if isinstance(trans, dict):
        out["transmission"] = trans.get("transmissionFactor", 0.0)
        if "transmissionTexture" in trans:
            out.setdefault("ignored", []).append("transmissionTexture")
    strength = ext.get("KHR_materials_emissive_strength")
    if isinstance(strength, dict) and "emissiveStrength" in strength:
        out["emissive_strength"] = strength["emissiveStrength"]
    ior = ext.get("KHR_materials_ior")
    if isinstance(ior, dict) and "ior" in ior:
        out["ior"] = ior["ior"]
    pbr = mat.get("pbrMetallicRoughness")
    pbr = pbr if isinstance(pbr, dict) else {}
    factor = pbr.get("baseColorFactor")
    if isinstance(factor, list) and len(factor) == 4 and all(isinstance(x, (int, float)) for x in factor):
        out["base_color_factor"] = [float(x) for x in factor]
    for key, ref in (
        ("baseColorTexture", pbr.get("baseColorTexture")),
        ("metallicRoughnessTexture", pbr.get("metallicRoughnessTexture")),
        ("normalTexture", normal),
        ("emissiveTexture", mat.get("emissiveTexture")),
    ):
        if not isinstance(ref, dict):
            continue
        out["textures"][key] = _texture_name(doc, ref)
        if ref.get("texCoord", 0) not in (0, None):
            out.setdefault("ignored", []).append(f"{key} on TEXCOORD_{ref.get('texCoord')} (TEXCOORD_0 used)")
        ref_ext = ref.get("extensions")
        if isinstance(ref_ext, dict) and "KHR_texture_transform" in ref_ext:
            out.setdefault("ignored", []).append(f"{key} KHR_texture_transform")
    return out


def gltf_material_extras(doc: dict | None) -> dict[str, dict]:
    """Per material name, what trimesh drops (see :func:`_material_extras`); a file with one material also
    lists it under ``""`` (trimesh may rename an unnamed material). Names used twice are left out."""
    if not isinstance(doc, dict) or not isinstance(doc.get("materials"), list):
        return {}
    mats = [m for m in doc["materials"] if isinstance(m, dict)]
    names = [m.get("name") for m in mats]
    out = {}
    for m, name in zip(mats, names):
        if isinstance(name, str) and names.count(name) == 1:
            out[name] = _material_extras(m, doc)
    if len(mats) == 1:
        out[""] = _material_extras(mats[0], doc)
    return out


# --- images ------------------------------------------------------------------------------------------------


def _decode(img, label: str, what: str, warnings: list[str]) -> tuple[np.ndarray, np.ndarray | None] | None:
    """A PIL image -> (uint8 RGB [H,W,3], uint8 alpha [H,W] or None), or None with a warning."""
    from PIL import Image

    if img is None:
        return None
    if not callable(getattr(img, "convert", None)):  # a glTF 'texture' that is no image
        warnings.append(f"{label}: {what} texture is a {type(img).__name__}, not an image: ignored")
        return None
    try:
        has_alpha = img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info)
        rgba = np.asarray(img.convert("RGBA"), dtype=np.uint8)
    except (OSError, ValueError, TypeError, SyntaxError, Image.DecompressionBombError) as exc:
        name = getattr(img, "info", {}).get("file_path", "")
        warnings.append(f"{label}: {what} texture {name!r} does not decode ({exc}): ignored")
        return None
    if rgba.ndim != 3 or rgba.shape[0] == 0 or rgba.shape[1] == 0:
        warnings.append(f"{label}: {what} texture of shape {rgba.shape}: ignored")
        return None
    alpha = np.ascontiguousarray(rgba[..., 3]) if has_alpha and (rgba[..., 3] < 255).any() else None
    return np.ascontiguousarray(rgba[..., :3]), alpha


def _open_companion(folder: Path, tokens: list[str], label: str, what: str, warnings: list[str]):
    """(PIL image, options) for an MTL map line's tokens (``-bm 0.5 name with spaces.png``), or None."""
    from PIL import Image

    n_args = {"-bm": 1, "-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1, "-clamp": 1, "-blendu": 1}
    n_args |= {"-blendv": 1, "-boost": 1, "-imfchan": 1, "-cc": 1, "-type": 1}
    opts: dict[str, list[str]] = {}
    i = 0
    while i < len(tokens) and tokens[i].lower() in n_args:
        k = n_args[tokens[i].lower()]
        opts[tokens[i].lower()] = tokens[i + 1 : i + 1 + k]
        i += 1 + k
    name = " ".join(tokens[i:])
    if not name:
        warnings.append(f"{label}: {what} map names no file: ignored")
        return None
    path = folder / name
    if not path.is_file():
        warnings.append(f"{label}: {what} map {name!r} does not exist: ignored")
        return None
    try:
        data = path.read_bytes()
        img = Image.open(io.BytesIO(data))
        img.load()
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        warnings.append(f"{label}: {what} map {name!r} does not decode ({exc}): ignored")
        return None
    img.info["file_path"] = name
    return img, opts


def looks_like_normal_map(rgb: np.ndarray) -> bool:
    """A tangent-space normal map is blue-dominant around (0.5, 0.5, 1): mean B > 0.7 and R, G near 0.5."""
    m = np.asarray(rgb, dtype=np.float64).reshape(-1, 3).mean(0) / 255.0
    return bool(m[2] > 0.7 and abs(m[0] - 0.5) < 0.15 and abs(m[1] - 0.5) < 0.15)


# --- visual -> Material ----------------------------------------------------------------------------------


def material_from_visual(
    visual,
    label: str,
    n_vertices: int,
    warnings: list[str],
    gltf_extras: dict | None = None,
    folder: Path | None = None,
    srgb_vertex_colors: bool = True,
) -> tuple[Material, np.ndarray | None, np.ndarray | None]:
    """Material, UVs [V,2] and vertex colours [V,3] (linear) from a trimesh visual.

    Colour factors are linear, as glTF specifies (``baseColorFactor``, ``emissiveFactor``) and as Blender's
    OBJ importer reads ``Kd``; textures are sRGB. Vertex colours are sRGB bytes (PLY) unless
    ``srgb_vertex_colors`` is False (glTF ``COLOR_0`` is linear).

    ``gltf_extras``: :func:`gltf_material_extras` of the file (glTF); ``folder``: where an MTL's maps are
    looked up (OBJ). Recoverable problems land in ``warnings``: a texture that does not decode or is missing,
    UVs or vertex colours of the wrong shape or not finite (dropped), non-finite or out-of-range factors
    (defaults or clamped)."""
    uv = None
    vcol = None
    mat = getattr(visual, "material", None)
    if getattr(visual, "kind", None) == "vertex":
        vc = np.asarray(visual.vertex_colors, dtype=np.float64)
        if vc.ndim == 2 and vc.shape[0] == n_vertices and vc.shape[1] >= 3 and np.isfinite(vc).all():
            vcol = to_linear(vc[:, :3] / 255.0) if srgb_vertex_colors else vc[:, :3] / 255.0
        else:
            warnings.append(f"{label}: vertex colours of shape {vc.shape} for {n_vertices} vertices: ignored")
    kw: dict = {"name": label}
    base = np.array([0.8, 0.8, 0.8])
    roughness, metallic, transmission = 0.6, 0.0, 0.0
    maps: dict[str, np.ndarray] = {}
    if mat is not None:
        if hasattr(mat, "alphaMode"):  # glTF: an absent factor is 1 (spec), texture or not
            roughness, metallic, base = 1.0, 1.0, np.ones(3)
        img = getattr(mat, "baseColorTexture", None)
        if img is None:
            img = getattr(mat, "image", None)
        factor = getattr(mat, "baseColorFactor", None)
        extras = (gltf_extras or {}).get(getattr(mat, "name", None) or "", (gltf_extras or {}).get("", {}))
        if factor is not None and "base_color_factor" in extras:  # trimesh keeps it as 8-bit
            factor = np.asarray(extras["base_color_factor"], dtype=np.float64) * 255.0
        if factor is None:
            factor = getattr(mat, "diffuse", None)
        if factor is not None:
            try:
                f = np.asarray(factor, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                f = np.zeros(0)
            if f.shape[0] in (3, 4) and np.isfinite(f).all():
                base = np.clip(f[:3] / 255.0, 0.0, 1.0)
                if f.shape[0] == 4:
                    kw["alpha"] = float(np.clip(f[3] / 255.0, 0, 1))
            else:
                warnings.append(f"{label}: base colour {factor!r} unusable: grey used")
        if getattr(mat, "metallicFactor", None) is not None:
            metallic = checked_factor(mat.metallicFactor, 0.0, f"{label}: metallic factor", warnings, 0.0, 1.0)
        if getattr(mat, "roughnessFactor", None) is not None:
            roughness = checked_factor(mat.roughnessFactor, 0.6, f"{label}: roughness factor", warnings, 0.0, 1.0)
        decoded = _decode(img, label, "base colour", warnings)
        if decoded is not None:
            maps["texture_rgb"] = decoded[0]
            if decoded[1] is not None:
                maps["texture_alpha"] = decoded[1]
        if hasattr(mat, "alphaMode"):  # glTF
            transmission = _gltf_fields(mat, label, warnings, gltf_extras or {}, kw, maps)
            for slot, image in extras.get("textures", {}).items():
                if getattr(mat, slot, None) is None:
                    warnings.append(f"{label}: {slot} {image!r} could not be read (missing or not an image): ignored")
        else:  # OBJ/MTL (trimesh's SimpleMaterial keeps unknown MTL keys in .kwargs)
            _mtl_fields(getattr(mat, "kwargs", {}) or {}, label, warnings, folder, kw, maps)
    if maps and getattr(visual, "uv", None) is None:
        warnings.append(f"{label}: texture maps {sorted(maps)} but no UVs: flat colour used")
        maps = {}
    if maps:
        uv = np.asarray(visual.uv, dtype=np.float64)
        if uv.shape != (n_vertices, 2) or not np.isfinite(uv).all():
            warnings.append(
                f"{label}: UVs of shape {uv.shape} for {n_vertices} vertices or not finite: flat colour used"
            )
            maps, uv = {}, None
    if kw.get("alpha_mode", "OPAQUE") == "OPAQUE":
        maps.pop("texture_alpha", None)
    elif kw.get("alpha", 1.0) <= 0.0 and "texture_alpha" not in maps:
        warnings.append(f"{label}: alpha 0 with alpha mode {kw['alpha_mode']}: the part is invisible")
    if "texture_rgb" in maps:
        category = "metal" if metallic > 0.5 else "textured_diffuse"
    elif transmission > 0.5:
        category = "glass"
    elif metallic > 0.5:
        category = "metal"
    elif roughness < 0.3:
        category = "glossy_plastic"
    else:
        category = "textureless"
    material = Material(
        category,
        tuple(float(c) for c in base),
        roughness=float(roughness),
        metallic=float(metallic),
        transmission=float(transmission),
        **kw,
        **maps,
    )
    return material, uv, vcol


def _gltf_fields(mat, label: str, warnings: list[str], extras_by_name: dict, kw: dict, maps: dict) -> float:
    """glTF fields beyond base colour into ``kw`` / ``maps``; returns the transmission factor."""
    mode = getattr(mat, "alphaMode", None) or "OPAQUE"
    kw["alpha_mode"] = mode
    if mode == "MASK":
        cutoff = getattr(mat, "alphaCutoff", None)
        kw["alpha_cutoff"] = 0.5 if cutoff is None else checked_factor(cutoff, 0.5, f"{label}: alphaCutoff", warnings)
        if kw["alpha_cutoff"] < 0.0:
            warnings.append(f"{label}: alphaCutoff {kw['alpha_cutoff']:g} < 0: 0 used")
            kw["alpha_cutoff"] = 0.0
    kw["double_sided"] = bool(getattr(mat, "doubleSided", False))
    for attr, key, what in (
        ("metallicRoughnessTexture", "metallic_roughness_texture", "metallic-roughness"),
        ("normalTexture", "normal_texture", "normal"),
        ("emissiveTexture", "emission_texture", "emissive"),
    ):
        decoded = _decode(getattr(mat, attr, None), label, what, warnings)
        if decoded is not None:
            maps[key] = decoded[0]
    extras = extras_by_name.get(getattr(mat, "name", None) or "", extras_by_name.get("", {}))
    for item in extras.get("ignored", []):
        warnings.append(f"{label}: {item} is not supported: ignored")
    emissive = getattr(mat, "emissiveFactor", None)
    e = np.zeros(3)
    if emissive is not None:
        e = np.asarray(emissive, dtype=np.float64).reshape(-1)[:3]
        if e.shape != (3,) or not np.isfinite(e).all():
            warnings.append(f"{label}: emissive factor {emissive!r} unusable: no emission")
            e = np.zeros(3)
        elif (e < 0).any() or (e > 1).any():
            warnings.append(f"{label}: emissive factor {e.tolist()} outside [0, 1]: clamped")
            e = np.clip(e, 0, 1)
    if "emissive_strength" in extras:
        e = e * checked_factor(extras["emissive_strength"], 1.0, f"{label}: emissiveStrength", warnings, 0.0, 1e6)
    if "emission_texture" in maps and not (e > 0).any():
        maps.pop("emission_texture")  # glTF: emissive = texture x factor, and the factor defaults to 0
    kw["emission_rgb"] = tuple(float(c) for c in e)
    if "normal_scale" in extras:
        kw["normal_scale"] = checked_factor(extras["normal_scale"], 1.0, f"{label}: normalTexture scale", warnings)
    if "ior" in extras:
        kw["ior"] = checked_factor(extras["ior"], 1.5, f"{label}: ior", warnings, 1.0, 10.0)
    if "transmission" in extras:
        return checked_factor(extras["transmission"], 0.0, f"{label}: transmissionFactor", warnings, 0.0, 1.0)
    return 0.0


def _mtl_fields(mtl: dict, label: str, warnings: list[str], folder: Path | None, kw: dict, maps: dict) -> None:
    """MTL dissolve and maps (keys lower-case, values the line's tokens) into ``kw`` / ``maps``."""
    alpha = None
    if "d" in mtl:
        alpha = checked_factor(" ".join(mtl["d"][-1:]), 1.0, f"{label}: MTL d (dissolve)", warnings, 0.0, 1.0)
    elif "tr" in mtl:
        tr = checked_factor(" ".join(mtl["tr"][-1:]), 0.0, f"{label}: MTL Tr (transparency)", warnings, 0.0, 1.0)
        alpha = 1.0 - tr
    if alpha == 0.0:  # "Tr 1" is how MeshLab and others write opaque; a whole part invisible is never meant
        key = "d 0" if "d" in mtl else "Tr 1"
        warnings.append(f"{label}: MTL {key} would make the part invisible: read as opaque")
    elif alpha is not None and alpha < 1.0:
        kw["alpha"], kw["alpha_mode"] = alpha, "BLEND"
    if folder is None:
        return
    if "map_d" in mtl:
        opened = _open_companion(folder, list(mtl["map_d"]), label, "MTL map_d (alpha)", warnings)
        if opened is not None:
            from PIL import Image

            grey = np.asarray(opened[0].convert("L"), dtype=np.uint8)
            if "texture_rgb" in maps and grey.shape != maps["texture_rgb"].shape[:2]:
                grey = np.asarray(Image.fromarray(grey).resize(maps["texture_rgb"].shape[1::-1]), dtype=np.uint8)
            maps["texture_alpha"] = grey
            kw["alpha_mode"] = "BLEND"
    for key in ("norm", "map_bump", "bump"):
        if key not in mtl:
            continue
        opened = _open_companion(folder, list(mtl[key]), label, f"MTL {key}", warnings)
        if opened is None:
            break
        img, opts = opened
        strength = checked_factor((opts.get("-bm") or ["1"])[0], 1.0, f"{label}: MTL {key} -bm", warnings)
        rgb = np.asarray(img.convert("RGB"), dtype=np.uint8)
        if key == "norm" or looks_like_normal_map(rgb):
            maps["normal_texture"] = rgb
            kw["normal_scale"] = strength
        else:
            maps["bump_texture"] = np.asarray(img.convert("L"), dtype=np.uint8)
            kw["bump_strength"] = float(np.clip(strength, 0.0, 1.0))
        break
