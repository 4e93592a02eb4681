"""Numpy 3DGS PLY reader/writer, checked against plyfile as the independent implementation."""

from __future__ import annotations

import math

import numpy as np
import plyfile
import pytest

from polysense.core import gaussian_ply as gp


def _plyfile_gaussians(path, rng, n, degree, byte_order="<", extra=True, drop=(), text=False):
    """Write a 3DGS PLY with plyfile (the independent writer); returns the structured array."""
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(gp.F_REST_COUNT_FOR_DEGREE[degree])]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    fields = [(nm, "f4") for nm in names if nm not in drop]
    if extra:
        fields += [("red", "u1"), ("filter_3D", "f8")]
    arr = np.empty(n, dtype=fields)
    for nm, code in fields:
        if code == "u1":
            arr[nm] = rng.integers(0, 256, n)
        else:
            arr[nm] = rng.normal(size=n) * (3.0 if nm.startswith("scale") else 1.0)
    el = plyfile.PlyElement.describe(arr, "vertex")
    plyfile.PlyData([el], text=text, byte_order=byte_order, comments=["made by plyfile"]).write(str(path))
    return arr


def _bits(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    return a.view(np.dtype(f"u{a.dtype.itemsize}"))


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_read_matches_plyfile_all_degrees(tmp_path, rng, degree):
    path = tmp_path / "g.ply"
    ref = _plyfile_gaussians(path, rng, 257, degree)
    g = gp.read_gaussian_ply(path)
    assert len(g) == 257 and g.sh_degree == degree
    np.testing.assert_array_equal(g.positions, np.stack([ref["x"], ref["y"], ref["z"]], 1))
    np.testing.assert_array_equal(g.f_dc, np.stack([ref[f"f_dc_{i}"] for i in range(3)], 1))
    np.testing.assert_array_equal(g.opacity_logit, ref["opacity"])
    np.testing.assert_array_equal(g.log_scales[:, 2], ref["scale_2"])
    np.testing.assert_array_equal(g.rot_raw[:, 0], ref["rot_0"])
    k = g.f_rest.shape[2]
    assert 3 * k == gp.F_REST_COUNT_FOR_DEGREE[degree]
    for c in range(3):  # channel-major: f_rest_{c*K + j} is channel c, coefficient j
        for j in range(k):
            np.testing.assert_array_equal(g.f_rest[:, c, j], ref[f"f_rest_{c * k + j}"])
    assert set(g.extra) == {"red", "filter_3D"}
    assert g.extra["red"].dtype == np.uint8 and g.extra["filter_3D"].dtype == np.float64
    np.testing.assert_array_equal(g.extra["filter_3D"], ref["filter_3D"])
    assert g.comments == ("made by plyfile",)


@pytest.mark.parametrize("degree", [0, 3])
def test_write_back_is_bit_exact(tmp_path, rng, degree):
    src, dst = tmp_path / "src.ply", tmp_path / "dst.ply"
    ref = _plyfile_gaussians(src, rng, 100, degree)
    ref["opacity"][:3] = [-np.inf, np.inf, -0.0]  # odd values must survive too (NaN is refused: test_regressions)
    plyfile.PlyData([plyfile.PlyElement.describe(ref, "vertex")]).write(str(src))
    gp.write_gaussian_ply_data(dst, gp.read_gaussian_ply(src))
    back = plyfile.PlyData.read(str(dst))["vertex"].data
    assert back.dtype.names == ref.dtype.names
    for nm in ref.dtype.names:
        assert back.dtype[nm].kind == ref.dtype[nm].kind and back.dtype[nm].itemsize == ref.dtype[nm].itemsize
        np.testing.assert_array_equal(_bits(back[nm]), _bits(ref[nm]), err_msg=nm)
    # and re-reading our own output then writing again reproduces the bytes
    dst2 = tmp_path / "dst2.ply"
    gp.write_gaussian_ply_data(dst2, gp.read_gaussian_ply(dst))
    assert dst.read_bytes() == dst2.read_bytes()


def test_big_endian_reads_same_values(tmp_path):
    little, big = tmp_path / "le.ply", tmp_path / "be.ply"
    _plyfile_gaussians(little, np.random.default_rng(5), 50, 1)
    _plyfile_gaussians(big, np.random.default_rng(5), 50, 1, byte_order=">")
    a, b = gp.read_gaussian_ply(little), gp.read_gaussian_ply(big)
    for field in ("positions", "f_dc", "f_rest", "opacity_logit", "log_scales", "rot_raw", "normals"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    np.testing.assert_array_equal(a.extra["filter_3D"], b.extra["filter_3D"])


def test_activated_helpers_match_scalar_reference(tmp_path, rng):
    path = tmp_path / "g.ply"
    _plyfile_gaussians(path, rng, 20, 2)
    g = gp.read_gaussian_ply(path)
    op, sc, q, rgb = g.opacities(), g.scales(), g.quats_wxyz(), g.colors_rgb()
    for i in range(len(g)):  # slow twin: plain Python math per row
        assert op[i] == pytest.approx(1.0 / (1.0 + math.exp(-float(g.opacity_logit[i]))), rel=1e-6)
        for a in range(3):
            assert sc[i, a] == pytest.approx(math.exp(float(g.log_scales[i, a])), rel=1e-6)
            assert rgb[i, a] == pytest.approx(0.5 + 0.28209479177387814 * float(g.f_dc[i, a]), rel=1e-6, abs=1e-6)
        norm = math.sqrt(sum(float(v) ** 2 for v in g.rot_raw[i]))
        for a in range(4):
            assert q[i, a] == pytest.approx(float(g.rot_raw[i, a]) / norm, rel=1e-5, abs=1e-7)


def test_write_activated_round_trip(tmp_path, rng):
    n = 300
    means = rng.normal(size=(n, 3))
    scales = np.exp(rng.normal(size=(n, 3)) - 3)
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    opac = rng.uniform(0.01, 0.99, n)
    rgb = rng.uniform(0, 1, (n, 3))
    sh = rng.normal(size=(n, 3, 15)) * 0.1
    path = gp.write_gaussian_ply(tmp_path / "sub" / "out.ply", means, scales, quats, opac, rgb, sh_rest=sh)
    assert not list(path.parent.glob(".*tmp*")), "temporary file left behind"
    g = gp.read_gaussian_ply(path)
    assert g.sh_degree == 3 and g.normals is not None and not g.normals.any()
    np.testing.assert_allclose(g.positions, means, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(g.scales(), scales, rtol=1e-5)
    np.testing.assert_allclose(g.quats_wxyz(), quats, atol=1e-6)
    np.testing.assert_allclose(g.opacities(), opac, rtol=1e-4)
    np.testing.assert_allclose(g.colors_rgb(), rgb, atol=1e-6)
    np.testing.assert_allclose(g.f_rest, sh, atol=1e-7)
    # plyfile sees the standard graphdeco layout
    v = plyfile.PlyData.read(str(path))["vertex"]
    names = [p.name for p in v.properties]
    assert names[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert names[-8:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert len(names) == 62


def test_write_rejects_bad_shapes(tmp_path):
    ok = dict(means=np.zeros((4, 3)), scales=np.ones((4, 3)), quats_wxyz=np.tile([1.0, 0, 0, 0], (4, 1)),
              opacities=np.full(4, 0.5), colors_rgb=np.full((4, 3), 0.5))  # fmt: skip
    with pytest.raises(ValueError, match="scales"):
        gp.write_gaussian_ply(tmp_path / "a.ply", **{**ok, "scales": np.ones((3, 3))})
    with pytest.raises(ValueError, match="sh_rest"):
        gp.write_gaussian_ply(tmp_path / "a.ply", **ok, sh_rest=np.zeros((4, 15, 3)))
    with pytest.raises(ValueError, match="> 0"):
        gp.write_gaussian_ply(tmp_path / "a.ply", **{**ok, "scales": np.zeros((4, 3))})
    assert not (tmp_path / "a.ply").exists()


def test_rejects_mesh_ply(tmp_path):
    path = tmp_path / "mesh.ply"
    verts = np.array([(0, 0, 0), (1, 0, 0), (0, 1, 0)], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    faces = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    plyfile.PlyData([plyfile.PlyElement.describe(verts, "vertex"), plyfile.PlyElement.describe(faces, "face")]).write(
        str(path)
    )
    with pytest.raises(ValueError, match=r"mesh\.ply.*not a 3DGS PLY.*missing"):
        gp.read_gaussian_ply(path)


def test_rejects_missing_field(tmp_path, rng):
    path = tmp_path / "norot.ply"
    _plyfile_gaussians(path, rng, 10, 0, drop=("rot_3",))
    with pytest.raises(ValueError, match=r"norot\.ply.*rot_3"):
        gp.read_gaussian_ply(path)


def test_rejects_truncated(tmp_path, rng):
    path = tmp_path / "cut.ply"
    _plyfile_gaussians(path, rng, 100, 3)
    data = path.read_bytes()
    path.write_bytes(data[:-10])
    with pytest.raises(ValueError, match=r"cut\.ply.*truncated"):
        gp.read_gaussian_ply(path)
    path.write_bytes(data[:40])  # cut inside the header
    with pytest.raises(ValueError, match=r"cut\.ply.*end_header"):
        gp.read_gaussian_ply(path)


def test_rejects_ascii_bad_rest_count_and_garbage(tmp_path, rng):
    path = tmp_path / "text.ply"
    _plyfile_gaussians(path, rng, 5, 0, text=True)
    with pytest.raises(ValueError, match=r"text\.ply.*ASCII"):
        gp.read_gaussian_ply(path)
    path = tmp_path / "rest.ply"
    _plyfile_gaussians(path, rng, 5, 1, drop=("f_rest_8",))
    with pytest.raises(ValueError, match=r"rest\.ply.*8 f_rest"):
        gp.read_gaussian_ply(path)
    path = tmp_path / "junk.ply"
    path.write_bytes(b"\x00\x01 not a ply at all")
    with pytest.raises(ValueError, match=r"junk\.ply.*not a PLY"):
        gp.read_gaussian_ply(path)


def test_failed_write_keeps_existing_file(tmp_path, rng):
    path = tmp_path / "keep.ply"
    _plyfile_gaussians(path, rng, 10, 0, extra=False)
    before = path.read_bytes()
    g = gp.read_gaussian_ply(path)
    g.property_layout = g.layout() + (("nonexistent", "<f4"),)
    with pytest.raises(ValueError, match="nonexistent"):
        gp.write_gaussian_ply_data(path, g)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.ply"]


@pytest.mark.parametrize("degree", [0, 3])
def test_fast_reader_matches_reference_twin(tmp_path, rng, degree):
    path = tmp_path / "g.ply"
    _plyfile_gaussians(path, rng, 70_000, degree, byte_order=">" if degree else "<")  # > one 1 MiB chunk
    fast, slow = gp.read_gaussian_ply(path), gp.read_gaussian_ply_reference(path)
    for field in ("positions", "f_dc", "f_rest", "opacity_logit", "log_scales", "rot_raw", "normals"):
        a, b = getattr(fast, field), getattr(slow, field)
        assert a.shape == b.shape and a.dtype == b.dtype, field
        np.testing.assert_array_equal(_bits(a), _bits(b), err_msg=field)
    assert fast.extra.keys() == slow.extra.keys()
    for nm in fast.extra:
        np.testing.assert_array_equal(fast.extra[nm], slow.extra[nm])
    assert all(c.flags.c_contiguous for c in fast.columns().values()), "fast reader columns must be contiguous"


def test_empty_file_reads(tmp_path, rng):
    path = tmp_path / "empty.ply"
    _plyfile_gaussians(path, rng, 0, 1)
    g = gp.read_gaussian_ply(path)
    assert len(g) == 0 and g.sh_degree == 1
