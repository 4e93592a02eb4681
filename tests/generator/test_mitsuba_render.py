"""Polarization sensor (polysense.generator.mitsuba_render): pure mapping code, then tiny Mitsuba renders."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import require

from polysense.core import frames
from polysense.core.cameras import Camera
from polysense.core.exr_io import read_exr
from polysense.generator import mitsuba_render as mr
from polysense.generator import polarization as pol
from polysense.generator.asset import Material, ObjectAsset, Part
from polysense.generator.lights import Light, LightRig
from polysense.generator.sensor_api import SensorContext

BREWSTER_DEG = math.degrees(math.atan(1.5))  # 56.31 deg for n = 1.5

# --- pure parts (no Mitsuba) -----------------------------------------------------------------------------


def test_bsdf_mapping_by_category() -> None:
    cfg = mr.PolarizationConfig()
    tex = np.zeros((4, 4, 3), np.uint8)
    tex[..., 0] = 255
    want = {
        "textured_diffuse": "pplastic",
        "textureless": "pplastic",
        "glossy_plastic": "pplastic",
        "metal": "roughconductor",
        "glass": "dielectric",
    }
    for cat, plugin in want.items():
        spec = mr.bsdf_spec(Material(cat, roughness=0.6), cfg)
        assert spec["type"] == plugin, cat
    diffuse = mr.bsdf_spec(
        Material("textured_diffuse", roughness=0.1, texture_rgb=tex, base_color_rgb=(0.5, 1, 1)), cfg
    )
    assert diffuse["alpha"] >= cfg.diffuse_min_alpha
    np.testing.assert_allclose(diffuse["diffuse_reflectance"]["data_linear_rgb"][0, 0], [0.5, 0, 0])
    assert mr.bsdf_spec(Material("glossy_plastic", roughness=0.9), cfg)["alpha"] <= cfg.glossy_max_alpha
    assert mr.bsdf_spec(Material("textureless"), mr.PolarizationConfig(depolarizing_diffuse=True))["type"] == "diffuse"
    rough = mr.bsdf_spec(Material("glass", roughness=0.9, ior=1.45), mr.PolarizationConfig(glass_rough_alpha=0.5))
    assert rough == {"type": "roughdielectric", "int_ior": 1.45, "alpha": pytest.approx(0.81)}
    with pytest.raises(ValueError, match="mitsuba_render.py"):
        mr.PolarizationConfig(variant="scalar_rgb")


def test_srgb_decode() -> None:
    np.testing.assert_allclose(mr.srgb_to_linear(np.array([0, 255, 188], np.uint8)), [0.0, 1.0, 0.5029], atol=1e-3)


@pytest.mark.parametrize("angle_deg", [30.0, 180.0])
def test_crease_normals_match_reference(angle_deg: float) -> None:
    box = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    sphere = trimesh.creation.icosphere(subdivisions=1)
    for m in (box, sphere):
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
        normals, new_faces, src = mr.crease_split_normals(v, f, math.radians(angle_deg))
        np.testing.assert_array_equal(src[new_faces], f)  # same triangles, re-indexed
        ref = mr.crease_split_normals_reference(v, f, math.radians(angle_deg))
        np.testing.assert_allclose(normals[new_faces], ref, atol=1e-4)
    # A box with shared corners: 30 deg keeps faces flat (24 split vertices), 180 deg smooths them (8).
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    normals, new_faces, _ = mr.crease_split_normals(v, f, math.radians(angle_deg))
    if angle_deg == 30.0:
        assert len(normals) == 24
        np.testing.assert_allclose(normals[new_faces], np.repeat(box.face_normals[:, None], 3, 1), atol=1e-9)
    else:
        assert len(normals) == 8


def test_emitters_conserve_blender_power() -> None:
    rig = LightRig(
        (Light("point", (0, 0, 3), (1.0, 0.5, 1.0), 100.0), Light("area", (3, 0, 0), (1, 1, 1), 200.0, 0.5)),
        (0.1, 0.1, 0.1),
    )
    em = mr.emitter_specs(rig)
    np.testing.assert_allclose(em["light_0"]["intensity"]["value"], np.array([1, 0.5, 1]) * 100 / (4 * math.pi))
    area = em["light_1"]
    np.testing.assert_allclose(np.array(area["emitter"]["radiance"]["value"]) * math.pi * 0.5**2, 200.0)
    tw = area["to_world_matrix"]
    np.testing.assert_allclose(tw[:3, 2], [-1, 0, 0], atol=1e-12)  # faces the origin
    np.testing.assert_allclose(np.linalg.norm(tw[:3, :2], axis=0), 0.25)  # [-1,1]^2 scaled to 0.5 m
    assert em["ambient"]["type"] == "constant"


def test_perspective_params_need_square_pixels() -> None:
    K = frames.K_from_fov(math.radians(40), 32, 32)
    p = mr.perspective_params(Camera(K, np.eye(4), 32, 32))
    assert p["fov"] == pytest.approx(40.0) and p["principal_point_offset_x"] == 0.0
    K[1, 1] *= 1.1
    with pytest.raises(ValueError, match="square pixels"):
        mr.perspective_params(Camera(K, np.eye(4), 32, 32))


# --- Mitsuba renders -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mi():
    mod = require("mitsuba")
    mr.select_variant("auto")
    return mod


def _two_part_asset() -> ObjectAsset:
    sph = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    tor = trimesh.creation.torus(major_radius=0.35, minor_radius=0.08, major_sections=32, minor_sections=12)
    return ObjectAsset(
        "t_sphere_torus",
        "test",
        (
            Part(
                np.asarray(sph.vertices) + [0, 0, 0.1],
                np.asarray(sph.faces),
                Material("glossy_plastic", (0.8, 0.2, 0.2), 0.2),
            ),
            Part(
                np.asarray(tor.vertices) - [0, 0, 0.2], np.asarray(tor.faces), Material("metal", (0.9, 0.8, 0.6), 0.3)
            ),
        ),
    )


def _rig(ambient: float = 0.2) -> LightRig:
    return LightRig(
        (Light("area", (2, 2, 3), (1, 1, 1), 300.0, 1.0), Light("point", (-2, 1, 2), (1, 1, 1), 80.0)), (ambient,) * 3
    )


def _raycast_mask(asset: ObjectAsset, cam: Camera) -> np.ndarray:
    rays = frames.pixel_rays_cam_cv(cam.K_px, cam.width, cam.height).reshape(-1, 3)
    d = frames.transform_directions(cam.world_from_cam, rays)
    o = np.broadcast_to(cam.world_from_cam[:3, 3], d.shape)
    return asset.to_trimesh().ray.intersects_any(o, d).reshape(cam.height, cam.width)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _decentred_cameras(width: int, height: int) -> tuple[Camera, ...]:
    K = frames.K_from_fov(math.radians(40), width, height)
    K[0, 2] += 4.0
    K[1, 2] -= 3.0
    eyes = [(2.0, 0.5, 0.8), (-1.0, 1.5, -0.5)]
    return tuple(Camera(K, frames.look_at_world_from_cam_cv(e, np.zeros(3)), width, height) for e in eyes)


def _stokes_from_file(path: Path, n: int = 4) -> np.ndarray:
    ch = read_exr(path)
    return np.stack([np.stack([ch[f"S{j}.{c}"] for j in range(n)], -1) for c in "RGB"], -2)  # [H,W,3,n]


@pytest.mark.mitsuba
def test_variant_choice_is_recorded_and_cached(mi) -> None:
    v1, why = mr.select_variant("auto")
    assert v1.endswith("_polarized") and why.startswith("auto")
    assert mr.select_variant("auto") == (v1, why)
    assert mi.variant() == v1
    if Path(mr.LLVM_LIB_PATH).exists():
        assert v1 == mr.LLVM_SPECTRAL


@pytest.mark.mitsuba
def test_render_writes_physical_stokes_and_matching_silhouette(mi, tmp_path: Path) -> None:
    asset = _two_part_asset()
    cams = _decentred_cameras(48, 32)  # non-square + off-centre principal point
    cfg = mr.PolarizationConfig(samples=8, write_mask=True)
    out = mr.render(SensorContext(asset, cams, _rig(), tmp_path, 7), cfg)
    assert out.meta["variant"] == mi.variant() and out.meta["variant_reason"]
    assert "towards image UP" in out.meta["conventions"]["angles"]
    for i, cam in enumerate(cams):
        files = out.view_files[i]
        assert {"stokes", "dolp", "aolp", "pol_000", "pol_045", "pol_090", "pol_135", "pol_mask"} <= set(files)
        s = _stokes_from_file(tmp_path / files["stokes"])
        assert s.shape == (32, 48, 3, 4) and np.isfinite(s).all()
        # Spectral variants convert each wavelength sample to RGB with a matrix that has negative entries, so
        # a single RGB channel may leave the Stokes cone at low spp; luminance (Y >= 0 weights) cannot.
        y = pol.stokes_luminance(s)
        pol.check_physical(y, what=files["stokes"], atol=1e-5, rtol=1e-3)
        assert pol.is_physical(s, atol=1e-5, rtol=1e-3).mean() > 0.99
        d = read_exr(tmp_path / files["dolp"])["Y"]
        a = read_exr(tmp_path / files["aolp"])["Y"]
        assert d.min() >= 0 and d.max() <= 1 and a.min() >= 0 and a.max() < np.pi
        imgs = np.stack(
            [
                np.stack([read_exr(tmp_path / files[f"pol_{g:03d}"])[c] for c in "RGB"], -1)
                for g in pol.POLARIZER_ANGLES_DEG
            ]
        )  # [4,H,W,3]
        np.testing.assert_allclose(pol.stokes_from_polarizer_images(*imgs), s[..., :3], rtol=1e-5, atol=1e-5)
        from PIL import Image

        mask = np.asarray(Image.open(tmp_path / files["pol_mask"])) > 127
        fg = _raycast_mask(asset, cam)
        assert fg.sum() > 100
        assert _iou(mask, fg) >= 0.98
        # Something on the glossy/metal object is clearly polarized, the lit background is not.
        assert pol.dolp(y)[fg].max() > 0.2
        from scipy.ndimage import binary_dilation

        far_bg = ~binary_dilation(fg, iterations=2)  # edge pixels partly cover the object (box filter)
        assert pol.dolp(y)[far_bg].max() < 1e-3


def _sphere_asset(material: Material) -> ObjectAsset:
    sph = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    return ObjectAsset("t_sphere", "test", (Part(np.asarray(sph.vertices), np.asarray(sph.faces), material),))


@pytest.mark.mitsuba
def test_depolarizing_diffuse_has_dolp_near_zero(mi, tmp_path: Path) -> None:
    cam = Camera(
        frames.K_from_fov(math.radians(40), 32, 32),
        frames.look_at_world_from_cam_cv((1.8, -0.6, 0.7), np.zeros(3)),
        32,
        32,
    )
    asset_d = _sphere_asset(Material("textureless", (0.7, 0.7, 0.7), roughness=0.8))
    asset_g = _sphere_asset(Material("glossy_plastic", (0.7, 0.7, 0.7), roughness=0.1))
    fg = _raycast_mask(asset_d, cam)
    dolps = []
    for asset, depol in ((asset_d, True), (asset_g, False)):
        cfg = mr.PolarizationConfig(samples=16, depolarizing_diffuse=depol)
        out = mr.render(SensorContext(asset, (cam,), _rig(0.3), tmp_path / str(depol), 1), cfg)
        dolps.append(read_exr(tmp_path / str(depol) / out.view_files[0]["dolp"])["Y"][fg])
    assert dolps[0].max() < 0.02
    assert dolps[1].mean() > 5 * max(dolps[0].mean(), 1e-3)  # the check can tell them apart


def _plane_view(theta_deg: float, roll_deg: float = 0.0) -> tuple[Camera, LightRig]:
    """Camera at incidence theta in the xz plane looking at the origin; area light in the mirror direction."""
    th = math.radians(theta_deg)
    eye = 3.0 * np.array([-math.sin(th), 0.0, math.cos(th)])
    up = (0.0, 0.0, 1.0) if theta_deg > 1 else (1.0, 0.0, 0.0)  # image up = projection of world +z
    world_from_cam = frames.look_at_world_from_cam_cv(eye, np.zeros(3), up)
    r = math.radians(roll_deg)
    roll = np.eye(4)
    roll[:2, :2] = [[math.cos(r), -math.sin(r)], [math.sin(r), math.cos(r)]]
    cam = Camera(frames.K_from_fov(math.radians(10), 16, 16), world_from_cam @ roll, 16, 16)
    light = Light("area", tuple(6.0 * np.array([math.sin(th), 0.0, math.cos(th)])), (1, 1, 1), 500.0, 3.0)
    return cam, LightRig((light,), (0.0, 0.0, 0.0))


@pytest.mark.mitsuba
def test_brewster_reflection_of_smooth_dielectric(mi, tmp_path: Path) -> None:
    quad_v = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], float)
    quad = ObjectAsset(
        "t_plane", "test", (Part(quad_v, np.array([[0, 1, 2], [0, 2, 3]]), Material("glass", ior=1.5, roughness=0.0)),)
    )
    cfg = mr.PolarizationConfig(samples=64)
    res = {}
    for theta, roll in ((0.0, 0.0), (BREWSTER_DEG, 0.0), (BREWSTER_DEG, -30.0)):
        cam, rig = _plane_view(theta, roll)
        sub = tmp_path / f"{theta:.0f}_{roll:.0f}"
        out = mr.render(SensorContext(quad, (cam,), rig, sub, 3), cfg)
        s = pol.stokes_luminance(_stokes_from_file(sub / out.view_files[0]["stokes"]))
        # A smooth dielectric picks reflection with probability ~R (4-8 %): few samples per pixel reflect, so
        # compare the image-mean Stokes vector (all pixels see the same reflection geometry within 5 deg).
        s_mean = s.reshape(-1, 4).mean(0)
        assert s_mean[0] > 0
        res[(theta, roll)] = (float(pol.dolp(s_mean)), float(pol.aolp(s_mean)))
    d_normal, _ = res[(0.0, 0.0)]
    d_brew, a_brew = res[(BREWSTER_DEG, 0.0)]
    assert d_normal < 0.05
    assert d_brew > 0.9
    # s-polarized: perpendicular to the (image-vertical) plane of incidence -> AoLP ~ 0 (mod pi).
    assert abs(math.sin(a_brew)) < 0.05
    # Camera rolled by -30 deg about its axis: the polarization direction appears 30 deg *below* +x
    # (OpenCV +y), i.e. at 150 deg in the stated counter-clockwise (towards image up) convention.
    _, a_roll = res[(BREWSTER_DEG, -30.0)]
    np.testing.assert_allclose(np.degrees(a_roll), 150.0, atol=2.0)


@pytest.mark.mitsuba
def test_texture_orientation(mi, tmp_path: Path) -> None:
    """Material texture row 0 is v = 1 (top): a red-top / blue-bottom texture renders red at the image top."""
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:4, :, 0] = 255
    tex[4:, :, 2] = 255
    quad_v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    mat = Material("textured_diffuse", (1, 1, 1), texture_rgb=tex)
    asset = ObjectAsset("t_tex", "test", (Part(quad_v, np.array([[0, 1, 2], [0, 2, 3]]), mat, uv=uv),))
    cam = Camera(
        frames.K_from_fov(math.radians(30), 16, 16),
        frames.look_at_world_from_cam_cv((0, 0, 3), np.zeros(3), up_world=(0, 1, 0)),
        16,
        16,
    )
    out = mr.render(
        SensorContext(asset, (cam,), LightRig((), (1.0, 1.0, 1.0)), tmp_path, 0),
        mr.PolarizationConfig(samples=4, depolarizing_diffuse=True),
    )
    ch = read_exr(tmp_path / out.view_files[0]["stokes"])
    r, b = ch["S0.R"], ch["S0.B"]
    assert r[:6].mean() > 5 * b[:6].mean() and b[-6:].mean() > 5 * r[-6:].mean()
    # and +x of the image is +x of the world (u grows to the right): check with a left/right texture
    tex2 = np.zeros((8, 8, 3), np.uint8)
    tex2[:, :4, 1] = 255
    asset2 = ObjectAsset(
        "t_tex2",
        "test",
        (
            Part(
                quad_v,
                np.array([[0, 1, 2], [0, 2, 3]]),
                Material("textured_diffuse", (1, 1, 1), texture_rgb=tex2),
                uv=uv,
            ),
        ),
    )
    out2 = mr.render(
        SensorContext(asset2, (cam,), LightRig((), (1.0, 1.0, 1.0)), tmp_path / "lr", 0),
        mr.PolarizationConfig(samples=4, depolarizing_diffuse=True),
    )
    g = read_exr(tmp_path / "lr" / out2.view_files[0]["stokes"])["S0.G"]
    assert g[:, :6].mean() > 5 * max(g[:, -6:].mean(), 1e-3)


@pytest.mark.mitsuba
@pytest.mark.blender
def test_silhouette_matches_cycles_mask(mi, tmp_path: Path) -> None:
    if importlib.util.find_spec("polysense.generator.cycles_render") is None:
        pytest.skip("polysense.generator.cycles_render not written yet")
    require("bpy")
    from polysense.generator import cycles_render

    asset = _two_part_asset()
    cams = _decentred_cameras(48, 32)
    ctx = SensorContext(asset, cams, _rig(), tmp_path, 7)
    cyc = cycles_render.render(ctx, cycles_render.CyclesConfig(samples=1), frozenset({"mask"}))
    masks = mr.render_mask(asset, cams, mr.PolarizationConfig())
    from PIL import Image

    for i in range(len(cams)):
        m_cycles = np.asarray(Image.open(tmp_path / cyc.view_files[i]["mask"])) > 127
        if m_cycles.ndim == 3:
            m_cycles = m_cycles[..., 0]
        assert _iou(masks[i], m_cycles) >= 0.98
