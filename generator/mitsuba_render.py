"""Polarization sensor: Mitsuba 3 polarized variants + the ``stokes`` integrator.

Pure parts (tested without Mitsuba): variant choice policy, material -> BSDF mapping (:func:`bsdf_spec`),
crease-aware shading normals (:func:`crease_split_normals`), light conversion (:func:`emitter_specs`) and the
sensor parameters from ``K`` (:func:`perspective_params`). The Mitsuba adapter (``mitsuba`` is imported only
inside functions) builds one scene per object, renders each view and writes, under ``ctx.out_dir``:

``polarization/{i:04d}_stokes.exr``
    float32 channels ``S0.R S0.G S0.B S1.R S1.G S1.B S2.R S2.G S2.B`` (+ ``S3.R S3.G S3.B`` when
    ``write_s3``): linear Stokes vector per colour channel (radiance units of the scene).
``polarization/{i:04d}_dolp.exr`` / ``_aolp.exr``
    one channel ``Y``: DoLP in [0, 1] and AoLP in radians [0, pi) of the luminance Stokes vector
    (Rec. 709 weights; what a monochrome IMX250MZR-style sensor measures).
``polarization/{i:04d}_pol000.exr`` ... ``_pol135.exr``
    channels ``R G B``: radiance behind ideal linear polarizers at 0, 45, 90, 135 degrees.
``polarization/{i:04d}_mask.png`` (``write_mask``)
    uint8 0/255 object mask from one ray through each pixel centre (for the silhouette checks).

Conventions (also written to ``meta["conventions"]``), measured by the tests: image origin top-left, rows
go down. Stokes reference axis = image +x (Mitsuba rotates the Stokes frame to the sensor's horizontal
axis); S1 > 0 = polarized along image +x; AoLP and polarizer angles grow from image +x towards image
**up** (counter-clockwise in the displayed image, the optics convention for light travelling towards the
viewer), so AoLP = 45 deg runs from bottom-left to top-right. In OpenCV terms (y down) the angle from +x
towards +y is ``pi - AoLP``.

Mitsuba's variant is **process-global**: :func:`render` sets it on every call (cheap when unchanged), so
do not interleave other Mitsuba code with another variant in the same process. The llvm variant compiles
kernels on its first render in a process (seconds).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path
from typing import Literal

import numpy as np

from polysense.core import frames, image_io
from polysense.core.atomic_write import atomic_path
from polysense.core.cameras import Camera
from polysense.core.exr_io import write_exr
from polysense.generator import polarization as pol
from polysense.generator.asset import Material, ObjectAsset
from polysense.generator.lights import LightRig
from polysense.generator.sensor_api import SensorContext, SensorOutput

LLVM_LIB_PATH = "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"
#: Where Debian/Ubuntu put libLLVM 19 (Dr.Jit's JIT crashes with LLVM 14/15); the first that exists is used
#: unless DRJIT_LIBLLVM_PATH is already set.
LLVM_LIB_CANDIDATES = (
    LLVM_LIB_PATH,
    "/usr/lib/aarch64-linux-gnu/libLLVM.so.19.1",
    "/usr/lib/llvm-19/lib/libLLVM.so.1",
    "/usr/lib/llvm-19/lib/libLLVM-19.so",
)
SCALAR_SPECTRAL = "scalar_spectral_polarized"
LLVM_SPECTRAL = "llvm_ad_spectral_polarized"
LLVM_MONO = "llvm_ad_mono_polarized"

CONVENTIONS: dict[str, str] = {
    "image_origin": "top-left pixel corner; column index = +x (right), row index = +y (down); pixel centres at +0.5",
    "stokes_reference_axis": "image +x (Mitsuba stokes integrator rotates the frame to the sensor's horizontal axis)",
    "S1": "S1 > 0: polarized along image +x (horizontal); S1 < 0: along image vertical",
    "S2": "S2 > 0: polarized along the image diagonal from bottom-left to top-right (+45 deg)",
    "angles": "AoLP and polarizer angles measured from image +x towards image UP (counter-clockwise as displayed); "
    "OpenCV (+x towards +y down) angle = pi - AoLP",
    "aolp_range": "radians in [0, pi); 1/2 atan2(S2, S1) mod pi; meaningless where DoLP ~ 0",
    "dolp": "sqrt(S1^2 + S2^2) / S0 of the Rec.709 luminance Stokes vector, 0 where S0 = 0",
    "polarizer": "I(theta) = 1/2 (S0 + S1 cos 2theta + S2 sin 2theta) per RGB channel; S0 = 1/2 sum, "
    "S1 = I0 - I90, S2 = I45 - I135",
    "S3": "Mitsuba's sign convention for circular polarization (not verified by polysense)",
    "units": "linear radiance of the scene (Blender watts converted: point I = P/(4 pi), area L = P/(pi A))",
}


@dataclasses.dataclass(frozen=True)
class PolarizationConfig:
    """Settings of the Mitsuba polarization sensor."""

    samples: int = 32
    """Samples per pixel of the Stokes render."""
    variant: str = "auto"
    """"auto" (llvm if its LLVM library works, else scalar) or an explicit ``*_polarized`` variant name."""
    spectral: bool = True
    """auto: spectral variants (RGB Stokes); False picks ``llvm_ad_mono_polarized`` (Stokes replicated to
    R=G=B), falling back to the scalar spectral variant when llvm is unavailable."""
    max_depth: int = 8
    """Path length limit of the inner ``path`` integrator."""
    write_s3: bool = True
    """Also store circular polarization S3 in the Stokes EXR."""
    write_mask: bool = False
    """Also write ``{i:04d}_mask.png`` from one ray through each pixel centre (silhouette checks)."""
    depolarizing_diffuse: bool = False
    """Map textured_diffuse / textureless to Mitsuba's Lambertian ``diffuse`` (fully depolarizing) instead of
    ``pplastic``; a physics-check switch, not for datasets."""
    diffuse_min_alpha: float = 0.3
    """Lower bound of the GGX alpha (= roughness^2) of the diffuse categories' ``pplastic``."""
    glossy_max_alpha: float = 0.1
    """Upper bound of the GGX alpha of glossy_plastic."""
    metal_preset: str = "Al"
    """Mitsuba conductor preset giving metals their complex IOR (the base colour scales the reflectance)."""
    glass_rough_alpha: float = 1.0
    """Glass with alpha >= this becomes ``roughdielectric``, which Mitsuba 3.9 evaluates **unpolarized**;
    below it (default: always) the smooth polarization-aware ``dielectric`` is used."""
    normals: Literal["auto", "smooth", "flat"] = "auto"
    """Shading normals: auto = smooth within ``crease_angle_deg``, split at sharper edges (Blender's auto
    smooth); smooth = shared-vertex averages; flat = face normals."""
    crease_angle_deg: float = 30.0

    def __post_init__(self) -> None:
        if self.samples < 1:
            raise ValueError(f"mitsuba_render.py: samples must be >= 1, got {self.samples}")
        if self.variant != "auto" and not self.variant.endswith("_polarized"):
            raise ValueError(f"mitsuba_render.py: variant {self.variant!r} is not a *_polarized variant")
        if self.normals not in ("auto", "smooth", "flat"):
            raise ValueError(f"mitsuba_render.py: normals must be auto|smooth|flat, got {self.normals!r}")


# --- variant selection -----------------------------------------------------------------------------------

_VARIANT_CACHE: dict[tuple[str, bool], tuple[str, str]] = {}


def _llvm_usable(variant: str) -> str:
    """'' when ``variant`` can JIT a kernel in this process, else the reason it cannot."""
    import mitsuba as mi

    if variant not in mi.variants():
        return f"{variant} not compiled into this mitsuba build"
    try:
        mi.set_variant(variant)
        import drjit as dr

        x = dr.arange(mi.Float, 4) * 2.0 + 1.0
        dr.eval(x)
        if float(np.array(x).sum()) != 16.0:
            return "llvm kernel returned a wrong result"
    except Exception as exc:  # drjit raises RuntimeError when libLLVM cannot be loaded
        return f"{variant} unusable: {exc}"
    return ""


def select_variant(requested: str = "auto", spectral: bool = True) -> tuple[str, str]:
    """Pick the Mitsuba variant and say why: (variant, reason). Cached per process; sets the variant."""
    key = (requested, spectral)
    if key not in _VARIANT_CACHE:
        found = next((p for p in LLVM_LIB_CANDIDATES if os.path.exists(p)), None)
        if found:
            os.environ.setdefault("DRJIT_LIBLLVM_PATH", found)
        import mitsuba as mi

        if requested != "auto":
            if requested not in mi.variants():
                raise ValueError(f"mitsuba_render.py: variant {requested!r} not available; have {mi.variants()}")
            if requested.startswith("llvm"):
                why = _llvm_usable(requested)
                if why:
                    raise ValueError(f"mitsuba_render.py: requested variant cannot run: {why}")
            _VARIANT_CACHE[key] = (requested, "requested explicitly")
        else:
            llvm = LLVM_SPECTRAL if spectral else LLVM_MONO
            why = _llvm_usable(llvm)
            if not why:
                _VARIANT_CACHE[key] = (llvm, "auto: llvm JIT available (fastest CPU variant)")
            else:
                if SCALAR_SPECTRAL not in mi.variants():
                    raise ValueError(f"mitsuba_render.py: neither {llvm} nor {SCALAR_SPECTRAL} usable ({why})")
                _VARIANT_CACHE[key] = (SCALAR_SPECTRAL, f"auto: fell back to scalar because {why}")
    variant, reason = _VARIANT_CACHE[key]
    import mitsuba as mi

    mi.set_variant(variant)
    return variant, reason


# --- materials -------------------------------------------------------------------------------------------


def srgb_to_linear(srgb_u8: np.ndarray) -> np.ndarray:
    """sRGB uint8 image [H,W,3] -> linear float32 [H,W,3] in [0, 1] (IEC 61966-2-1)."""
    return image_io.srgb_to_linear(np.asarray(srgb_u8, dtype=np.float32) / 255.0)


def _reflectance(material: Material) -> dict:
    """Texture spec: a linear float bitmap (texture x base colour) or a constant RGB."""
    base = np.clip(np.asarray(material.base_color_rgb, dtype=np.float32), 0.0, 1.0)
    if material.texture_rgb is not None:
        tex = srgb_to_linear(material.texture_rgb)[..., :3] * base
        return {"type": "bitmap", "data_linear_rgb": np.clip(tex, 0.0, 1.0), "filter_type": "bilinear"}
    return {"type": "rgb", "value": base.tolist()}


def bsdf_spec(material: Material, cfg: PolarizationConfig) -> dict:
    """Mitsuba BSDF dict for a material (textures as ``data_linear_rgb`` numpy arrays, converted later).

    textured_diffuse / textureless -> pplastic (alpha >= diffuse_min_alpha; or Lambertian ``diffuse`` with
    ``depolarizing_diffuse``); glossy_plastic -> pplastic (alpha <= glossy_max_alpha); metal ->
    roughconductor (preset IOR, base colour as specular reflectance); glass -> dielectric / roughdielectric
    with ``int_ior = ior``. GGX alpha = roughness^2, as in Blender's Principled BSDF."""
    alpha = float(np.clip(material.roughness, 0.0, 1.0)) ** 2
    cat = material.category
    if cat in ("textured_diffuse", "textureless"):
        if cfg.depolarizing_diffuse:
            return {"type": "diffuse", "reflectance": _reflectance(material)}
        return {
            "type": "pplastic",
            "diffuse_reflectance": _reflectance(material),
            "alpha": max(alpha, cfg.diffuse_min_alpha),
            "int_ior": float(material.ior),
        }
    if cat == "glossy_plastic":
        return {
            "type": "pplastic",
            "diffuse_reflectance": _reflectance(material),
            "alpha": float(np.clip(alpha, 1e-3, cfg.glossy_max_alpha)),
            "int_ior": float(material.ior),
        }
    if cat == "metal":
        out = {"type": "roughconductor", "material": cfg.metal_preset, "alpha": max(alpha, 1e-3)}
        out["specular_reflectance"] = _reflectance(material)
        return out
    if cat == "glass":
        if alpha >= cfg.glass_rough_alpha:
            return {"type": "roughdielectric", "int_ior": float(material.ior), "alpha": alpha}
        return {"type": "dielectric", "int_ior": float(material.ior)}
    raise ValueError(f"mitsuba_render.py: no BSDF mapping for material category {cat!r}")


def _to_mitsuba_spec(spec: dict) -> dict:
    """Replace numpy textures (``data_linear_rgb``) by ``mi.Bitmap`` objects, recursively."""
    import mitsuba as mi

    out = {}
    for k, v in spec.items():
        if isinstance(v, dict):
            out[k] = _to_mitsuba_spec(v)
        elif k == "data_linear_rgb":
            out["bitmap"] = mi.Bitmap(np.ascontiguousarray(v, dtype=np.float32))
            out["raw"] = False  # reflectance: spectral upsampling in spectral variants
        else:
            out[k] = v
    return out


# --- shading normals -------------------------------------------------------------------------------------


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted (unnormalized) face normals [F, 3]."""
    v = vertices[faces]
    return np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])


def crease_split_normals(
    vertices: np.ndarray, faces: np.ndarray, crease_angle_rad: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-corner shading normals smoothed only across edges flatter than ``crease_angle_rad``.

    vertices [V,3], faces [F,3] -> (corner_normals [F,3,3] unit, new_faces [F,3], source_vertex [V',])
    where the mesh is re-indexed so vertices with different normals are split: new vertex k copies
    ``vertices[source_vertex[k]]`` and has normal ``normals_out[k]``; returned as (normals_out [V',3],
    new_faces [F,3], source_vertex [V']). A corner's normal averages the area-weighted normals of the faces
    around its vertex whose direction is within the crease angle of its own face."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    n_area = _face_normals(vertices, faces)
    n_unit = n_area / np.maximum(np.linalg.norm(n_area, axis=1, keepdims=True), 1e-30)
    corner_face = np.repeat(np.arange(len(faces)), 3)
    corner_vert = faces.ravel()
    order = np.argsort(corner_vert, kind="stable")
    counts = np.bincount(corner_vert, minlength=len(vertices))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    # all (a, b) corner pairs sharing a vertex, a in sorted order
    rep = counts[corner_vert[order]]
    a_sorted = np.repeat(np.arange(len(order)), rep)
    within = np.arange(rep.sum()) - np.repeat(np.cumsum(rep) - rep, rep)
    b_sorted = starts[corner_vert[order]][a_sorted] + within
    fa, fb = corner_face[order[a_sorted]], corner_face[order[b_sorted]]
    keep = np.einsum("ij,ij->i", n_unit[fa], n_unit[fb]) >= math.cos(crease_angle_rad) - 1e-9
    acc = np.zeros((len(order), 3))
    np.add.at(acc, a_sorted[keep], n_area[fb[keep]])
    corner_n = np.zeros((len(order), 3))
    corner_n[order] = acc
    corner_n /= np.maximum(np.linalg.norm(corner_n, axis=1, keepdims=True), 1e-30)
    # weld corners sharing a vertex and (nearly) the same normal
    key = np.concatenate([corner_vert[:, None].astype(np.float64), np.round(corner_n * 1e5)], axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return corner_n[first], inverse.reshape(-1, 3).astype(np.int64), corner_vert[first]


def crease_split_normals_reference(vertices: np.ndarray, faces: np.ndarray, crease_angle_rad: float) -> np.ndarray:
    """Slow twin: per-corner normals [F,3,3] by explicit loops."""
    n_area = _face_normals(np.asarray(vertices, float), np.asarray(faces))
    n_unit = n_area / np.maximum(np.linalg.norm(n_area, axis=1, keepdims=True), 1e-30)
    around: dict[int, list[int]] = {}
    for f, tri in enumerate(faces):
        for v in tri:
            around.setdefault(int(v), []).append(f)
    out = np.zeros((len(faces), 3, 3))
    for f, tri in enumerate(faces):
        for c, v in enumerate(tri):
            acc = np.zeros(3)
            for g in around[int(v)]:
                if n_unit[f] @ n_unit[g] >= math.cos(crease_angle_rad) - 1e-9:
                    acc += n_area[g]
            out[f, c] = acc / max(np.linalg.norm(acc), 1e-30)
    return out


def shading_mesh(
    vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None, mode: str, crease_angle_deg: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(vertices [V',3], faces [F,3], normals [V',3] or None for flat, uv [V',2] or None) for a render."""
    if mode == "flat":
        return vertices, faces, None, uv
    angle = math.pi if mode == "smooth" else math.radians(crease_angle_deg)
    normals, new_faces, src = crease_split_normals(vertices, faces, angle)
    return vertices[src], new_faces, normals, None if uv is None else uv[src]


# --- cameras and lights ----------------------------------------------------------------------------------


def perspective_params(camera: Camera) -> dict:
    """Mitsuba ``perspective`` sensor parameters reproducing an OpenCV camera (square pixels)."""
    K = np.asarray(camera.K_px, dtype=np.float64)
    if abs(K[0, 0] - K[1, 1]) > 1e-6 * K[0, 0] or abs(K[0, 1]) > 1e-9:
        raise ValueError(f"mitsuba_render.py: needs square pixels and no skew, got K={K.tolist()}")
    return {
        "type": "perspective",
        "fov_axis": "x",
        "fov": math.degrees(frames.fov_x_from_K(K, camera.width)),
        "principal_point_offset_x": (0.5 * camera.width - K[0, 2]) / camera.width,
        "principal_point_offset_y": (0.5 * camera.height - K[1, 2]) / camera.height,
        "near_clip": 1e-3,
        "far_clip": 1e4,
        "to_world_matrix": frames.world_from_cam_cv_to_mitsuba(camera.world_from_cam),
    }


def _look_at_to_world(position: np.ndarray, size_m: float) -> np.ndarray:
    """4x4 to_world of a Mitsuba ``rectangle`` ([-1,1]^2, normal +z) centred at position facing the origin."""
    z = -position / np.linalg.norm(position)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.999 else np.array([0.0, 1.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x * size_m / 2, y * size_m / 2, z, position
    return out


def emitter_specs(lights: LightRig) -> dict[str, dict]:
    """Mitsuba emitters equivalent to a Blender light rig (Blender watts converted, see lights.py)."""
    out: dict[str, dict] = {}
    for i, light in enumerate(lights.lights):
        color = np.asarray(light.color_rgb, dtype=np.float64)
        pos = np.asarray(light.position_world, dtype=np.float64)
        if light.kind == "point":
            value = (color * light.power_w / (4.0 * math.pi)).tolist()
            out[f"light_{i}"] = {
                "type": "point",
                "position": pos.tolist(),
                "intensity": {"type": "rgb", "value": value},
            }
        elif light.kind == "area":
            if light.size_m <= 0:
                raise ValueError(f"mitsuba_render.py: area light {i} has size_m={light.size_m}")
            value = (color * light.power_w / (math.pi * light.size_m**2)).tolist()
            out[f"light_{i}"] = {
                "type": "rectangle",
                "to_world_matrix": _look_at_to_world(pos, light.size_m),
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": value}},
            }
        else:
            raise ValueError(f"mitsuba_render.py: unknown light kind {light.kind!r}")
    if max(lights.ambient_rgb) > 0:
        out["ambient"] = {
            "type": "constant",
            "radiance": {"type": "rgb", "value": list(map(float, lights.ambient_rgb))},
        }
    return out


# --- the Mitsuba adapter ---------------------------------------------------------------------------------


def _with_transforms(spec: dict) -> dict:
    import mitsuba as mi

    out = {}
    for k, v in spec.items():
        if k == "to_world_matrix":
            out["to_world"] = mi.ScalarTransform4f(np.asarray(v, dtype=np.float64).tolist())
        elif isinstance(v, dict):
            out[k] = _with_transforms(v)
        else:
            out[k] = v
    return out


def _mesh(name: str, vertices: np.ndarray, faces: np.ndarray, normals, uv, bsdf: dict):
    """A ``mi.Mesh`` filled from numpy arrays (uv flipped to Mitsuba's row-0-is-v=0 bitmap lookup)."""
    import mitsuba as mi

    props = mi.Properties()
    props["bsdf"] = mi.load_dict(_to_mitsuba_spec(bsdf))
    mesh = mi.Mesh(
        name,
        len(vertices),
        len(faces),
        has_vertex_normals=normals is not None,
        has_vertex_texcoords=uv is not None,
        props=props,
    )
    params = mi.traverse(mesh)
    f_type, u_type = type(params["vertex_positions"]), type(params["faces"])
    params["vertex_positions"] = f_type(np.ascontiguousarray(vertices, dtype=np.float32).ravel())
    params["faces"] = u_type(np.ascontiguousarray(faces, dtype=np.uint32).ravel())
    if normals is not None:
        params["vertex_normals"] = f_type(np.ascontiguousarray(normals, dtype=np.float32).ravel())
    if uv is not None:
        uv_mi = frames.uv_top_origin_from_uv(uv)  # Mitsuba's bitmap puts v = 0 on the texture's row 0
        params["vertex_texcoords"] = f_type(np.ascontiguousarray(uv_mi, dtype=np.float32).ravel())
    params.update()
    return mesh


def _sensor(camera: Camera, samples: int, pixel_centre: bool) -> dict:
    import mitsuba as mi

    p = perspective_params(camera)
    p["to_world"] = mi.ScalarTransform4f(p.pop("to_world_matrix").tolist())
    p["film"] = {
        "type": "hdrfilm",
        "width": int(camera.width),
        "height": int(camera.height),
        "rfilter": {"type": "box"},
    }
    if pixel_centre:
        p["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    else:
        p["sampler"] = {"type": "independent", "sample_count": int(samples)}
    return p


def _shape_dicts(asset: ObjectAsset, cfg: PolarizationConfig) -> tuple[dict, list[dict]]:
    shapes, mapping = {}, []
    for i, part in enumerate(asset.parts):
        bsdf = bsdf_spec(part.material, cfg)
        uv = part.uv if (part.uv is not None and part.material.texture_rgb is not None) else None
        v, f, n, uv = shading_mesh(part.vertices_world, part.faces, uv, cfg.normals, cfg.crease_angle_deg)
        shapes[f"part_{i}"] = _mesh(f"part_{i}", v, f, n, uv, bsdf)
        mapping.append(
            {
                "part": i,
                "name": part.name,
                "category": part.material.category,
                "bsdf": bsdf["type"],
                "alpha": bsdf.get("alpha"),
                "textured": uv is not None,
            }
        )
    return shapes, mapping


def _render_channels(scene, sensor_index: int, seed: int) -> dict[str, np.ndarray]:
    import mitsuba as mi

    mi.render(scene, sensor=sensor_index, seed=seed)
    bitmap = scene.sensors()[sensor_index].film().bitmap()
    return {name: np.array(b, dtype=np.float32) for name, b in bitmap.split()}


def render_mask(
    asset: ObjectAsset, cameras: tuple[Camera, ...] | list[Camera], cfg: PolarizationConfig
) -> list[np.ndarray]:
    """Object masks [H,W] bool, one ray through each pixel centre, through the same Mitsuba cameras."""
    select_variant(cfg.variant, cfg.spectral)
    import mitsuba as mi

    shapes, _ = _shape_dicts(asset, dataclasses.replace(cfg, normals="flat"))
    scene_d = {"type": "scene", "integrator": {"type": "aov", "aovs": "dd:depth"}, **shapes}
    for k, cam in enumerate(cameras):
        scene_d[f"sensor_{k}"] = _sensor(cam, 1, pixel_centre=True)
    scene = mi.load_dict(scene_d)
    out = []
    for k in range(len(cameras)):
        ch = _render_channels(scene, k, seed=0)
        out.append(ch["dd"].reshape(cameras[k].height, cameras[k].width) > 0)
    return out


def _write_png_mask(path: Path, mask: np.ndarray) -> None:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray((mask * 255).astype(np.uint8)).save(tmp, format="PNG")


def build_scene(
    asset: ObjectAsset, cameras: tuple[Camera, ...] | list[Camera], lights: LightRig, cfg: PolarizationConfig
):
    """(mi.Scene with one sensor per camera, material mapping list); the variant must already be set."""
    import mitsuba as mi

    shapes, mapping = _shape_dicts(asset, cfg)
    scene_d = {
        "type": "scene",
        "integrator": {"type": "stokes", "integrator": {"type": "path", "max_depth": int(cfg.max_depth)}},
        **shapes,
        **_with_transforms(emitter_specs(lights)),
    }
    for k, cam in enumerate(cameras):
        scene_d[f"sensor_{k}"] = _sensor(cam, cfg.samples, pixel_centre=False)
    return mi.load_dict(scene_d), mapping


def render_stokes_view(scene, view: int, seed: int) -> np.ndarray:
    """Stokes image of sensor ``view``: [H, W, 3(rgb), 4(S0..S3)] float32 (mono variants: R = G = B)."""
    ch = _render_channels(scene, view, seed)
    return np.stack([ch[f"S{j}"] for j in range(4)], axis=-1)


def render(ctx: SensorContext, cfg: PolarizationConfig) -> SensorOutput:
    """Render Stokes images of every camera in ``ctx`` and write them under ``ctx.out_dir/polarization``."""
    if not ctx.cameras:
        raise ValueError("mitsuba_render.py: SensorContext has no cameras")
    variant, reason = select_variant(cfg.variant, cfg.spectral)
    import mitsuba as mi

    out_dir = Path(ctx.out_dir) / "polarization"
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene, mapping = build_scene(ctx.asset, ctx.cameras, ctx.lights, cfg)
    build_s = time.perf_counter() - t0
    masks = render_mask(ctx.asset, ctx.cameras, cfg) if cfg.write_mask else None
    mi.set_variant(variant)
    rng = ctx.rng("polarization")
    seeds = rng.integers(0, 2**31 - 1, size=len(ctx.cameras))
    n_comp = 4 if cfg.write_s3 else 3
    view_files: dict[int, dict[str, str]] = {}
    view_seconds = []
    for k in range(len(ctx.cameras)):
        t = time.perf_counter()
        stokes_rgb = render_stokes_view(scene, k, int(seeds[k]))  # [H, W, 3(rgb), 4]
        view_seconds.append(time.perf_counter() - t)
        files = {}
        name = f"polarization/{k:04d}"
        write_exr(
            ctx.out_dir / f"{name}_stokes.exr",
            {f"S{j}.{c}": stokes_rgb[..., ci, j] for j in range(n_comp) for ci, c in enumerate("RGB")},
        )
        files["stokes"] = f"{name}_stokes.exr"
        lum = pol.stokes_luminance(stokes_rgb)  # [H, W, 4]
        write_exr(ctx.out_dir / f"{name}_dolp.exr", {"Y": pol.dolp(lum)})
        write_exr(ctx.out_dir / f"{name}_aolp.exr", {"Y": pol.aolp(lum)})
        files["dolp"], files["aolp"] = f"{name}_dolp.exr", f"{name}_aolp.exr"
        imgs = pol.polarizer_images(np.moveaxis(stokes_rgb, -2, 0))  # [4, 3(rgb), H, W]
        for a, deg in enumerate(pol.POLARIZER_ANGLES_DEG):
            write_exr(ctx.out_dir / f"{name}_pol{deg:03d}.exr", {c: imgs[a, ci] for ci, c in enumerate("RGB")})
            files[f"pol_{deg:03d}"] = f"{name}_pol{deg:03d}.exr"
        if masks is not None:
            _write_png_mask(ctx.out_dir / f"{name}_mask.png", masks[k])
            files["pol_mask"] = f"{name}_mask.png"
        view_files[k] = files
    meta = {
        "renderer": f"mitsuba {mi.__version__}",
        "variant": variant,
        "variant_reason": reason,
        "spectral": "spectral" in variant,
        "samples": int(cfg.samples),
        "max_depth": int(cfg.max_depth),
        "integrator": "stokes(path)",
        "config": {k: v for k, v in dataclasses.asdict(cfg).items()},
        "material_mapping": mapping,
        "conventions": dict(CONVENTIONS),
        "channels": {
            "stokes": [f"S{j}.{c}" for j in range(n_comp) for c in "RGB"],
            "dolp": ["Y"],
            "aolp": ["Y"],
            "pol_XXX": ["R", "G", "B"],
        },
        "seconds_scene_build": round(build_s, 3),
        "seconds_per_view": [round(s, 3) for s in view_seconds],
    }
    return SensorOutput(view_files=view_files, meta=meta)
