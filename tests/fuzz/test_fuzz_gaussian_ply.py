"""Fuzz the 3DGS PLY reader (core.gaussian_ply.read_gaussian_ply: the model's, the CLI's and the add-on's).

Seeds: PLYs written by core.gaussian_ply.write_gaussian_ply at SH degree 0, 1 and 3. Mutations: header edits
(vertex count to 0 / off by one / 10^7 / 2^32 / 2^64, a property's type, a property dropped, duplicated or
renamed, the format line, an element before ``vertex``, CRLF line ends, non-ASCII comments), NaN / inf /
huge values in the body, then byte-level edits (truncation, bit flips, inserted and deleted spans) favouring
the header. A result must equal the slow reference twin's, hold no NaN or inf, give finite display fields
(what the add-on shows) and round-trip bit-exactly through the writer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fuzz_seeds import gaussian_ply
from fuzz_support import (
    NAME_KINDS,
    assert_finite,
    fuzz_settings,
    mutated_bytes,
    odd_name,
    run_reader,
    scratch_dir,
    write_case,
)
from hypothesis import given
from hypothesis import strategies as st

from polysense.addon.gaussian_object import display_fields
from polysense.core import gaussian_ply as gp

pytestmark = pytest.mark.slow  # the quick form is a few seconds to a minute: make test runs it, test-quick not
WORK = scratch_dir("ply")
PLY_TYPES = ("char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8", "float64", "float16",
             "list uchar int", "list int float")  # fmt: skip
COUNTS = (0, 1, 5, 7, 12, 10**7, 2**31, 2**32 + 6, 2**64, 10**30)
ODD_FLOATS = (np.nan, np.inf, -np.inf, 3.4e38, -3.4e38, 1e-45, 88.8, -104.0)


@st.composite
def ply_files(draw) -> tuple[bytes, bytes]:
    degree = draw(st.sampled_from((0, 0, 1, 3)))
    seed = gaussian_ply(degree)
    head, body = seed.split(b"end_header\n", 1)
    lines = head.decode("ascii").split("\n")[:-1]
    n_props = sum(1 for ln in lines if ln.startswith("property"))
    values = np.frombuffer(body, "<f4").copy().reshape(-1, n_props)
    for _ in range(draw(st.integers(0, 2))):  # odd values in the body
        values[draw(st.integers(0, len(values) - 1)), draw(st.integers(0, n_props - 1))] = draw(
            st.sampled_from(ODD_FLOATS)
        )
    for _ in range(draw(st.integers(0, 3))):  # header edits
        prop_idx = [i for i, ln in enumerate(lines) if ln.startswith("property")]
        edit = draw(st.sampled_from(("count", "type", "drop", "dup", "rename", "format", "element", "comment")))
        if edit == "count":
            k = next(i for i, ln in enumerate(lines) if ln.startswith("element vertex"))
            lines[k] = f"element vertex {draw(st.sampled_from(COUNTS))}"
        elif edit in ("type", "drop", "dup", "rename") and prop_idx:
            k = draw(st.sampled_from(prop_idx))
            name = lines[k].split()[-1]
            if edit == "type":
                lines[k] = f"property {draw(st.sampled_from(PLY_TYPES))} {name}"
            elif edit == "drop":
                del lines[k]
            elif edit == "dup":
                lines.insert(k, lines[k])
            else:
                lines[k] = (
                    f"property float {draw(st.sampled_from(('X', 'f_rest_99', 'f_rest_3', 'opacity', 'gs_color')))}"
                )
        elif edit == "format":
            lines[1] = draw(st.sampled_from(("format ascii 1.0", "format binary_big_endian 1.0", "format binary 1.0",
                                             "format binary_little_endian", "format binary_little_endian 2.0")))  # fmt: skip
        elif edit == "element":
            extra = draw(st.sampled_from((["element face 2", "property list uchar int vertex_indices"],
                                          ["element camera 1", "property float fx"], ["element empty 0"],
                                          ["element big 4000000000", "property double d"])))  # fmt: skip
            lines[2:2] = extra
        else:
            lines.insert(2, draw(st.sampled_from(("comment ü", "comment", "obj_info x", "comment \x00", "bogus line"))))
    newline = draw(st.sampled_from(("\n", "\n", "\r\n")))
    data = (newline.join(lines) + newline + "end_header" + newline).encode("utf-8") + values.tobytes()
    return draw(mutated_bytes(data, hot=len(head) + 11, max_ops=draw(st.sampled_from((0, 1, 3))))), seed


def _fields(d: gp.GaussianPlyData) -> dict[str, np.ndarray]:
    out = {"positions": d.positions, "f_dc": d.f_dc, "f_rest": d.f_rest, "opacity_logit": d.opacity_logit,
           "log_scales": d.log_scales, "rot_raw": d.rot_raw, **{f"extra.{k}": v for k, v in d.extra.items()}}  # fmt: skip
    if d.normals is not None:
        out["normals"] = d.normals
    return out


def _bits(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    return a.view(f"u{a.dtype.itemsize}") if a.dtype.itemsize in (1, 2, 4, 8) else a


def validate(path: Path):
    def check(d: gp.GaussianPlyData) -> None:
        fields = _fields(d)
        for name, arr in fields.items():
            if not name.startswith("extra."):  # extras are kept as stored
                assert_finite(f"{path}: {name}", arr, allow_inf=name == "opacity_logit")
        for name, buf in display_fields(d).items():
            assert_finite(f"{path}: display {name}", buf, allow_inf=True)  # exp(log scale > 88.7) = inf
        ref = gp.read_gaussian_ply_reference(path)
        for name, arr in _fields(ref).items():
            assert arr.dtype == fields[name].dtype and np.array_equal(_bits(arr), _bits(fields[name])), name
        out = gp.write_gaussian_ply_data(WORK / "roundtrip" / "out.ply", d)
        again = _fields(gp.read_gaussian_ply(out))
        for name, arr in fields.items():
            assert np.array_equal(_bits(arr), _bits(again[name])), f"round trip changed {name}"

    return check


@fuzz_settings(quick=450, long=20000)
@given(case=ply_files(), name_kind=NAME_KINDS)
def test_read_gaussian_ply(case: tuple[bytes, bytes], name_kind: str):
    data, seed = case
    path = write_case(WORK / "case", odd_name("gaussians", ".ply", name_kind), data)
    run_reader(lambda: gp.read_gaussian_ply(path), [path], validate(path), valid_input=data == seed)
