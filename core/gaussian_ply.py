"""3D Gaussian Splatting PLY files (graphdeco layout): numpy-only reader and writer.

Layout (FACTS.md "3D Gaussian Splatting PLY"): one ``vertex`` element with float properties
``x y z [nx ny nz] f_dc_0..2 [f_rest_0..K-1] opacity scale_0..2 rot_0..3`` (plus any extra properties),
stored pre-activation:

* ``opacity`` is a logit (activated: sigmoid),
* ``scale_i`` is log sigma (activated: exp),
* ``rot_0..3`` is a quaternion (w, x, y, z), real part first, normalized on load,
* colour RGB = 0.5 + C0 * f_dc with C0 = 0.28209479177387814,
* ``f_rest`` is channel-major: all R coefficients, then G, then B; K = 0, 9, 24, 45 for SH degree 0..3.

Frame: whatever frame the writer used; polysense model output is the first input camera's OpenCV frame.

This module depends on numpy only (no torch, no plyfile) because it is bundled into the Blender add-on.
:class:`GaussianPlyData` keeps the raw fields with their file dtypes and the file's property order, so
``write_gaussian_ply_data(read_gaussian_ply(p))`` reproduces every value bit-exactly.
"""

from __future__ import annotations

import dataclasses
import mmap
import os
import re
from pathlib import Path

import numpy as np

from polysense.core.atomic_write import atomic_path
from polysense.core.errors import InputError

#: Degree-0 real spherical harmonic constant.
SH_C0 = 0.28209479177387814
#: Number of ``f_rest_*`` properties for SH degrees 0..3 (3 channels x ((d+1)^2 - 1) coefficients).
F_REST_COUNT_FOR_DEGREE = {0: 0, 1: 9, 2: 24, 3: 45}
SH_DEGREE_FOR_F_REST_COUNT = {v: k for k, v in F_REST_COUNT_FOR_DEGREE.items()}

#: PLY scalar type names -> numpy kind+size (endianness added from the header's format line).
PLY_TO_NUMPY = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
NUMPY_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
                "f4": "float", "f8": "double"}  # fmt: skip

_POSITION = ("x", "y", "z")
_NORMAL = ("nx", "ny", "nz")
_F_DC = ("f_dc_0", "f_dc_1", "f_dc_2")
_SCALE = ("scale_0", "scale_1", "scale_2")
_ROT = ("rot_0", "rot_1", "rot_2", "rot_3")
_REQUIRED = _POSITION + _F_DC + ("opacity",) + _SCALE + _ROT
_MAX_HEADER_BYTES = 1 << 20


# --- header -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PlyElement:
    name: str
    """Element name, e.g. ``vertex``."""
    count: int
    """Number of rows."""
    properties: tuple[tuple[str, str], ...]
    """(property name, numpy dtype code like ``<f4``) in file order; list properties have code ``list``."""


@dataclasses.dataclass(frozen=True)
class PlyHeader:
    format: str
    """``binary_little_endian``, ``binary_big_endian`` or ``ascii``."""
    elements: tuple[PlyElement, ...]
    """Elements in file order."""
    comments: tuple[str, ...]
    """``comment`` lines (without the keyword)."""
    body_offset: int
    """Byte offset of the first data byte (just after ``end_header`` and its newline)."""


def _fail(path: str | os.PathLike, problem: str) -> InputError:
    return InputError(f"{os.fspath(path)}: {problem}")


def parse_ply_header(head: bytes, path: str | os.PathLike = "<bytes>") -> PlyHeader:
    """Parse a PLY header from the first bytes of a file (must include ``end_header``)."""
    end = head.find(b"end_header")
    if not head.startswith(b"ply"):
        raise _fail(path, "not a PLY file (does not start with 'ply')")
    if end < 0:
        raise _fail(path, "PLY header has no 'end_header' line (truncated or not a PLY file)")
    body_offset = end + len(b"end_header")
    if head[body_offset : body_offset + 2] == b"\r\n":
        body_offset += 2
    elif head[body_offset : body_offset + 1] in (b"\n", b"\r"):
        body_offset += 1
    else:
        raise _fail(path, "PLY header: 'end_header' is not followed by a newline (truncated?)")
    try:
        text = head[:end].decode("ascii")
    except UnicodeDecodeError as exc:
        raise _fail(path, f"PLY header is not ASCII text: {exc}") from None
    fmt = ""
    comments: list[str] = []
    elements: list[PlyElement] = []
    cur: tuple[str, int, list[tuple[str, str]]] | None = None
    for lineno, raw_line in enumerate(text.replace("\r", "").split("\n")[1:], start=2):
        words = raw_line.split()
        if not words:
            continue
        key = words[0]
        if key == "format":
            formats = ("ascii", "binary_little_endian", "binary_big_endian")
            if len(words) != 3 or words[1] not in formats or not re.fullmatch(r"\d+(\.\d+)?", words[2]):
                raise _fail(path, f"PLY header line {lineno}: bad format line {raw_line!r}")
            fmt = words[1]
        elif key in ("comment", "obj_info"):
            comments.append(raw_line.split(maxsplit=1)[1] if len(words) > 1 else "")
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise _fail(path, f"PLY header line {lineno}: bad element line {raw_line!r}")
            if cur is not None:
                elements.append(PlyElement(cur[0], cur[1], tuple(cur[2])))
            cur = (words[1], int(words[2]), [])
        elif key == "property":
            if cur is None:
                raise _fail(path, f"PLY header line {lineno}: property before any element")
            if len(words) == 5 and words[1] == "list":
                cur[2].append((words[4], "list"))
            elif len(words) == 3 and words[1] in PLY_TO_NUMPY:
                cur[2].append((words[2], PLY_TO_NUMPY[words[1]]))
            else:
                raise _fail(path, f"PLY header line {lineno}: bad property line {raw_line!r}")
        else:
            raise _fail(path, f"PLY header line {lineno}: unknown keyword {key!r}")
    if cur is not None:
        elements.append(PlyElement(cur[0], cur[1], tuple(cur[2])))
    if not fmt:
        raise _fail(path, "PLY header has no format line")
    endian = ">" if fmt == "binary_big_endian" else "<"
    elements = [
        PlyElement(e.name, e.count, tuple((n, c if c == "list" else endian + c) for n, c in e.properties))
        for e in elements
    ]
    return PlyHeader(fmt, tuple(elements), tuple(comments), body_offset)


def min_body_bytes(header: PlyHeader) -> int:
    """The fewest body bytes the header's element counts need: binary rows of their fixed-size properties plus
    one byte per list (its count), ASCII rows of two characters per property ("0 "). A file shorter than its
    header's body start plus this is truncated or lies about its counts."""
    total = 0
    for el in header.elements:
        if header.format == "ascii":
            row = 2 * len(el.properties)
        else:
            row = sum(1 if code == "list" else np.dtype(code).itemsize for _, code in el.properties)
        total += el.count * row
    return total


def read_ply_header(path: str | os.PathLike) -> PlyHeader:
    """Read and parse the header of the PLY at ``path``."""
    with open(path, "rb") as f:
        head = b""
        while True:  # read until 'end_header' plus its (up to 2-byte) newline is in hand, or EOF
            idx = head.find(b"end_header")
            if idx >= 0 and len(head) >= idx + len(b"end_header") + 2:
                break
            chunk = f.read(65536)
            if not chunk:
                break
            head += chunk
            if len(head) > _MAX_HEADER_BYTES:
                raise _fail(path, f"no 'end_header' in the first {_MAX_HEADER_BYTES} bytes: not a PLY header")
    return parse_ply_header(head, path)


# --- data ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class GaussianPlyData:
    """The raw (pre-activation) fields of a 3DGS PLY, in the file's dtypes (float32 normally)."""

    positions: np.ndarray  # [N, 3] x y z
    f_dc: np.ndarray  # [N, 3] degree-0 SH coefficients (RGB)
    f_rest: np.ndarray  # [N, 3, K] higher SH coefficients, channel-major as in the file; K in {0, 3, 8, 15}
    opacity_logit: np.ndarray  # [N]
    log_scales: np.ndarray  # [N, 3] log sigma
    rot_raw: np.ndarray  # [N, 4] quaternion (w, x, y, z), not normalized
    normals: np.ndarray | None = None  # [N, 3] nx ny nz when the file has them (zeros in practice)
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # name -> [N], other properties
    property_layout: tuple[tuple[str, str], ...] | None = None
    """(name, numpy dtype code) in file order; None writes the canonical float32 layout."""
    comments: tuple[str, ...] = ()
    """Header comment lines, written back."""

    def __post_init__(self) -> None:
        n = self.positions.shape[0]
        shapes = {
            "positions": (self.positions, (n, 3)),
            "f_dc": (self.f_dc, (n, 3)),
            "opacity_logit": (self.opacity_logit, (n,)),
            "log_scales": (self.log_scales, (n, 3)),
            "rot_raw": (self.rot_raw, (n, 4)),
        }
        if self.normals is not None:
            shapes["normals"] = (self.normals, (n, 3))
        for name, (arr, shape) in shapes.items():
            if arr.shape != shape:
                raise ValueError(f"GaussianPlyData.{name} has shape {arr.shape}, expected {shape}")
        if (
            self.f_rest.ndim != 3
            or self.f_rest.shape[:2] != (n, 3)
            or 3 * self.f_rest.shape[2] not in SH_DEGREE_FOR_F_REST_COUNT
        ):
            raise ValueError(f"GaussianPlyData.f_rest has shape {self.f_rest.shape}, expected ({n}, 3, 0|3|8|15)")
        for name, arr in self.extra.items():
            if arr.shape != (n,):
                raise ValueError(f"GaussianPlyData.extra[{name!r}] has shape {arr.shape}, expected ({n},)")

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    @property
    def sh_degree(self) -> int:
        return SH_DEGREE_FOR_F_REST_COUNT[3 * self.f_rest.shape[2]]

    # activated values (float32) ----------------------------------------------------------------

    def opacities(self) -> np.ndarray:
        """[N] sigmoid(opacity logit) in (0, 1)."""
        x = self.opacity_logit.astype(np.float32, copy=False)
        with np.errstate(over="ignore"):  # exp(-x) = inf for logits below -88: opacity 0, as it should be
            out = np.exp(-x)
        out += 1.0
        return np.reciprocal(out, out=out)

    def scales(self) -> np.ndarray:
        """[N, 3] standard deviations exp(log scale) (inf above float32's range, log scale > 88.7)."""
        with np.errstate(over="ignore"):
            return np.exp(self.log_scales.astype(np.float32, copy=False))

    def quats_wxyz(self) -> np.ndarray:
        """[N, 4] unit quaternions (w, x, y, z); a zero quaternion becomes the identity."""
        q = np.ascontiguousarray(self.rot_raw, dtype=np.float32)
        norm = np.sqrt(np.einsum("ij,ij->i", q, q))
        zero = norm == 0
        norm[zero] = 1.0
        out = q / norm[:, None]
        out[zero] = (1.0, 0.0, 0.0, 0.0)
        return out

    def colors_rgb(self) -> np.ndarray:
        """[N, 3] RGB = 0.5 + C0 * f_dc (not clipped)."""
        out = self.f_dc.astype(np.float32) * np.float32(SH_C0)
        out += np.float32(0.5)
        return out

    # layout --------------------------------------------------------------------------------------

    def columns(self) -> dict[str, np.ndarray]:
        """Every PLY property name -> its [N] column (views where possible)."""
        cols: dict[str, np.ndarray] = {}
        for names, arr in ((_POSITION, self.positions), (_NORMAL, self.normals), (_F_DC, self.f_dc)):
            if arr is not None:
                cols.update({nm: arr[:, i] for i, nm in enumerate(names)})
        k = self.f_rest.shape[2]
        for c in range(3):
            for j in range(k):
                cols[f"f_rest_{c * k + j}"] = self.f_rest[:, c, j]
        cols["opacity"] = self.opacity_logit
        cols.update({nm: self.log_scales[:, i] for i, nm in enumerate(_SCALE)})
        cols.update({nm: self.rot_raw[:, i] for i, nm in enumerate(_ROT)})
        cols.update(self.extra)
        return cols

    def layout(self) -> tuple[tuple[str, str], ...]:
        """The property layout written: the file's own, or the canonical float32 graphdeco order."""
        if self.property_layout is not None:
            return self.property_layout
        names = list(_POSITION) + list(_NORMAL) + list(_F_DC)
        names += [f"f_rest_{i}" for i in range(3 * self.f_rest.shape[2])]
        names += ["opacity", *_SCALE, *_ROT]
        out = [(nm, "<f4") for nm in names]
        out += [(nm, np.asarray(a).dtype.newbyteorder("<").str) for nm, a in self.extra.items()]
        return tuple(out)


def _vertex_element(header: PlyHeader, path: str | os.PathLike) -> tuple[PlyElement, int]:
    """The vertex element and its byte offset from the start of the body."""
    offset = 0
    for el in header.elements:
        if el.name == "vertex":
            return el, offset
        if any(code == "list" for _, code in el.properties):
            raise _fail(path, f"element {el.name!r} with list properties precedes 'vertex': unsupported layout")
        offset += el.count * sum(np.dtype(code).itemsize for _, code in el.properties)
    raise _fail(path, "no 'vertex' element: not a 3DGS PLY")


def read_gaussian_ply(path: str | os.PathLike) -> GaussianPlyData:
    """Read a binary 3DGS PLY (any SH degree 0-3, either endianness) into raw fields.

    Raises :class:`~polysense.core.errors.InputError` naming the file for: not a PLY, ASCII format, missing
    3DGS fields, an ``f_rest`` count that is no SH degree, list properties in ``vertex``, fewer data bytes than
    the header declares (checked before anything is allocated), or NaN / inf in a 3DGS property (an opacity
    logit of +-inf is allowed: opacity exactly 1 or 0). Extra properties are kept as stored.
    """
    header = read_ply_header(path)
    if header.format == "ascii":
        raise _fail(path, "ASCII PLY is not supported for 3DGS; save it as binary_little_endian")
    vertex, rel_offset = _vertex_element(header, path)
    names = [nm for nm, _ in vertex.properties]
    if any(code == "list" for _, code in vertex.properties):
        raise _fail(path, "the 'vertex' element has list properties: not a 3DGS PLY")
    if len(set(names)) != len(names):
        raise _fail(path, "the 'vertex' element has duplicate property names")
    missing = [nm for nm in _REQUIRED if nm not in names]
    if missing:
        raise _fail(path, f"not a 3DGS PLY: vertex properties missing {missing}")
    rest_names = sorted((nm for nm in names if nm.startswith("f_rest_")), key=lambda s: (len(s), s))
    n_rest = len(rest_names)
    if n_rest not in SH_DEGREE_FOR_F_REST_COUNT or rest_names != [f"f_rest_{i}" for i in range(n_rest)]:
        raise _fail(path, f"{n_rest} f_rest_* properties (expected f_rest_0..K-1 with K in 0, 9, 24, 45)")
    has_normals = all(nm in names for nm in _NORMAL)
    dtype = np.dtype([(nm, code) for nm, code in vertex.properties])
    n = vertex.count
    start = header.body_offset + rel_offset
    need = start + n * dtype.itemsize
    size = os.path.getsize(path)
    if size < need:
        raise _fail(path, f"truncated: header declares {n} vertices ({need} bytes) but the file has {size} bytes")
    k = n_rest // 3
    groups = {"positions": list(_POSITION), "f_dc": list(_F_DC), "f_rest": rest_names, "opacity": ["opacity"],
              "log_scales": list(_SCALE), "rot_raw": list(_ROT), "normals": list(_NORMAL) if has_normals else []}  # fmt: skip
    known = {c for cols in groups.values() for c in cols}
    extras = [nm for nm in names if nm not in known]
    # Column-major blocks [len(cols), N]: every column is contiguous (what Blender's foreach_set wants) and the
    # [N, ...] fields are transposed views of them.
    blocks = {}
    for key, cols in groups.items():
        if cols:
            blocks[key] = np.empty((len(cols), n), np.result_type(*[dtype[c] for c in cols]).newbyteorder("="))
    blocks.update({nm: np.empty((1, n), dtype[nm].newbyteorder("=")) for nm in extras})
    dest = [(c, blocks[key][i]) for key, cols in groups.items() for i, c in enumerate(cols)]
    dest += [(nm, blocks[nm][0]) for nm in extras]
    if n:
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mapped:
            rows = np.frombuffer(mapped, dtype=dtype, count=n, offset=start)
            step = max(1, (1 << 20) // dtype.itemsize)  # ~1 MiB chunks stay in cache while columns are gathered
            for lo in range(0, n, step):
                chunk = rows[lo : lo + step]
                for c, out in dest:
                    out[lo : lo + step] = chunk[c]
            del rows, chunk  # release the buffer before the map closes
    for key, block in blocks.items():  # NaN is never a Gaussian; an opacity logit of +-inf is the exact limit 1 / 0
        if key in groups and block.dtype.kind == "f":
            ok = ~np.isnan(block) if key == "opacity" else np.isfinite(block)
            if not ok.all():
                bad = [c for c, row in zip(groups[key], ok) if not row.all()]
                kind = "NaN" if key == "opacity" else "NaN or infinite"
                raise _fail(path, f"{int((~ok).sum())} {kind} values in properties {bad[:6]}: not a usable 3DGS PLY")
    layout = tuple((nm, np.dtype(code).newbyteorder("<").str) for nm, code in vertex.properties)
    f_rest = blocks["f_rest"].reshape(3, k, n).transpose(2, 0, 1) if k else np.zeros((n, 3, 0), np.float32)
    return GaussianPlyData(
        positions=blocks["positions"].T,
        f_dc=blocks["f_dc"].T,
        f_rest=f_rest,
        opacity_logit=blocks["opacity"][0],
        log_scales=blocks["log_scales"].T,
        rot_raw=blocks["rot_raw"].T,
        normals=blocks["normals"].T if has_normals else None,
        extra={nm: blocks[nm][0] for nm in extras},
        property_layout=layout,
        comments=header.comments,
    )


def read_gaussian_ply_reference(path: str | os.PathLike) -> GaussianPlyData:
    """Slow reference twin of :func:`read_gaussian_ply` (whole-file ``np.fromfile``, row-major fields)."""
    fast = read_gaussian_ply(path)  # validation and header only are shared; values are read again below
    header = read_ply_header(path)
    vertex, rel_offset = _vertex_element(header, path)
    dtype = np.dtype([(nm, code) for nm, code in vertex.properties])
    with open(path, "rb") as f:
        f.seek(header.body_offset + rel_offset)
        rows = np.fromfile(f, dtype=dtype, count=vertex.count)

    def stack(cols):
        return np.stack([rows[c].astype(dtype[c].newbyteorder("=")) for c in cols], axis=1)

    k = fast.f_rest.shape[2]
    n = vertex.count
    rest = [f"f_rest_{i}" for i in range(3 * k)]
    return GaussianPlyData(
        positions=stack(_POSITION), f_dc=stack(_F_DC),
        f_rest=stack(rest).reshape(n, 3, k) if k else np.zeros((n, 3, 0), np.float32),
        opacity_logit=rows["opacity"].astype(dtype["opacity"].newbyteorder("=")),
        log_scales=stack(_SCALE), rot_raw=stack(_ROT),
        normals=stack(_NORMAL) if fast.normals is not None else None,
        extra={nm: rows[nm].astype(dtype[nm].newbyteorder("=")) for nm in fast.extra},
        property_layout=fast.property_layout, comments=fast.comments,
    )  # fmt: skip


# --- writing ------------------------------------------------------------------------------------


def _atomic_write(path: Path, header: bytes, dtype: np.dtype, n: int, columns: list[tuple[str, np.ndarray]]) -> None:
    """Write header + N rows of ``dtype`` filled from ``columns`` in ~1 MiB chunks (atomically: core/atomic_write)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    step = max(1, (1 << 20) // max(1, dtype.itemsize))
    buf = np.empty(min(n, step), dtype=dtype)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(header)
        for lo in range(0, n, step):
            chunk = buf[: min(step, n - lo)]
            for name, col in columns:
                chunk[name] = col[lo : lo + step]
            chunk.tofile(f)


def write_gaussian_ply_data(path: str | os.PathLike, data: GaussianPlyData) -> Path:
    """Write raw fields as a binary little-endian 3DGS PLY (atomically: temp file + rename).

    With ``data.property_layout`` from :func:`read_gaussian_ply` the file's property order and dtypes are
    kept, so every value round-trips bit-exactly.
    """
    path = Path(path)
    layout = data.layout()
    cols = data.columns()
    missing = [nm for nm, _ in layout if nm not in cols]
    if missing:
        raise ValueError(f"{path}: property layout names {missing} but the data has no such fields")
    dtype = np.dtype([(nm, code) for nm, code in layout])
    lines = ["ply", "format binary_little_endian 1.0"]
    lines += [f"comment {c}" for c in data.comments]
    lines.append(f"element vertex {len(data)}")
    lines += [f"property {NUMPY_TO_PLY[np.dtype(code).str[1:]]} {nm}" for nm, code in layout]
    lines.append("end_header")
    _atomic_write(
        path, ("\n".join(lines) + "\n").encode("ascii"), dtype, len(data), [(nm, cols[nm]) for nm, _ in layout]
    )
    return path


def gaussian_ply_data_from_activated(
    means: np.ndarray,  # [N, 3]
    scales: np.ndarray,  # [N, 3] standard deviations (> 0)
    quats_wxyz: np.ndarray,  # [N, 4] (w, x, y, z)
    opacities: np.ndarray,  # [N] in (0, 1)
    colors_rgb: np.ndarray,  # [N, 3] RGB (0.5 + C0 * f_dc)
    sh_rest: np.ndarray | None = None,  # [N, 3, K] channel-major, K in {3, 8, 15}
) -> GaussianPlyData:
    """Pre-activation float32 fields from activated values (inputs: numpy arrays or CPU tensors)."""
    means = np.asarray(means, dtype=np.float32)
    n = means.shape[0] if means.ndim == 2 else -1
    arrays = {
        "means": (means, (n, 3)),
        "scales": (np.asarray(scales, dtype=np.float32), (n, 3)),
        "quats_wxyz": (np.asarray(quats_wxyz, dtype=np.float32), (n, 4)),
        "opacities": (np.asarray(opacities, dtype=np.float32).reshape(-1), (n,)),
        "colors_rgb": (np.asarray(colors_rgb, dtype=np.float32), (n, 3)),
    }
    for name, (arr, shape) in arrays.items():
        if arr.shape != shape or n < 0:
            raise ValueError(f"gaussian_ply: {name} has shape {arr.shape}, expected {shape} (N from means)")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"gaussian_ply: {name} has non-finite values")
    if np.any(arrays["scales"][0] <= 0):
        raise ValueError("gaussian_ply: scales must be > 0")
    if sh_rest is None:
        f_rest = np.zeros((n, 3, 0), np.float32)
    else:
        f_rest = np.asarray(sh_rest, dtype=np.float32)
        if f_rest.ndim != 3 or f_rest.shape[:2] != (n, 3) or f_rest.shape[2] not in (0, 3, 8, 15):
            raise ValueError(f"gaussian_ply: sh_rest has shape {f_rest.shape}, expected ({n}, 3, 3|8|15) channel-major")
    eps = np.float32(1e-6)
    op = np.clip(arrays["opacities"][0], eps, 1 - eps)
    return GaussianPlyData(
        positions=means,
        f_dc=((arrays["colors_rgb"][0] - 0.5) / SH_C0).astype(np.float32),
        f_rest=np.ascontiguousarray(f_rest),
        opacity_logit=np.log(op / (1 - op)).astype(np.float32),
        log_scales=np.log(arrays["scales"][0]).astype(np.float32),
        rot_raw=arrays["quats_wxyz"][0],
        normals=np.zeros((n, 3), np.float32),
    )


def write_gaussian_ply(
    path: str | os.PathLike,
    means: np.ndarray,  # [N, 3]
    scales: np.ndarray,  # [N, 3] standard deviations (> 0)
    quats_wxyz: np.ndarray,  # [N, 4] (w, x, y, z)
    opacities: np.ndarray,  # [N] in (0, 1)
    colors_rgb: np.ndarray,  # [N, 3] RGB
    sh_rest: np.ndarray | None = None,  # [N, 3, K] channel-major, K in {3, 8, 15}
) -> Path:
    """Write activated Gaussians as a standard 3DGS PLY (float32, graphdeco order, atomically).

    Stored: opacity logit (opacities clipped to [1e-6, 1 - 1e-6]), log scales, the quaternion as given,
    f_dc = (rgb - 0.5) / C0. Returns the written path.
    """
    data = gaussian_ply_data_from_activated(means, scales, quats_wxyz, opacities, colors_rgb, sh_rest)
    return write_gaussian_ply_data(path, data)
