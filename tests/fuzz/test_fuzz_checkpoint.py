"""Fuzz checkpoint loading (model.checkpoint.load_model: ``polysense reconstruct --checkpoint``, the add-on's
checkpoint preference, ``polysense train --init-from``): a ``.safetensors`` file and its ``.json`` config.

Seed: the ``tiny`` preset's model saved by checkpoint.save_model. Mutations: the safetensors header length
(0, off by a few bytes, 2^40, 2^63: a huge header), header JSON edits (a tensor's dtype, shape, data offsets;
tensors removed, renamed, added; ``__metadata__``), NaN / inf weights, byte-level edits of header and
body, and config JSON edits (wrong types, negative, zero and 10^9 dimensions, missing fields). A result must
be a model whose every parameter is finite and equal to the file's tensor of that name; the config must
describe exactly the tensors in the file.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from fuzz_seeds import tiny_checkpoint
from fuzz_support import (
    NAME_KINDS,
    ContractViolation,
    fresh_folder,
    fuzz_settings,
    json_text,
    mutated_bytes,
    mutated_json,
    odd_name,
    run_reader,
    scratch_dir,
)
from hypothesis import given
from hypothesis import strategies as st

pytestmark = pytest.mark.slow  # the quick form is a few seconds to a minute: make test runs it, test-quick not
WORK = scratch_dir("ckpt")
DTYPES = ("F16", "BF16", "F64", "I64", "I32", "I8", "U8", "BOOL", "F8_E4M3", "XX", 3)
HEADER_LENGTHS = (0, 1, 2, 7, 2**40, 2**63, 100_000_001)
ODD_FLOATS = (np.nan, np.inf, -np.inf, 3.4e38)


def _split(weights: bytes) -> tuple[dict, bytes]:
    (n,) = struct.unpack_from("<Q", weights, 0)
    return json.loads(weights[8 : 8 + n]), weights[8 + n :]


def _join(header: dict, body: bytes, pad: int = 0) -> bytes:
    text = json.dumps(header).encode() + b" " * pad
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + body


def _intact(entry) -> bool:
    """A header entry this strategy can still edit (earlier JSON edits may have scrambled it)."""
    if not isinstance(entry, dict) or not isinstance(entry.get("shape"), list):
        return False
    offsets = entry.get("data_offsets")
    return isinstance(offsets, list) and len(offsets) == 2 and all(type(x) is int for x in offsets)


@st.composite
def weights_files(draw) -> tuple[bytes, bool]:
    """(safetensors bytes, whether they are the seed unchanged)."""
    seed, _ = tiny_checkpoint()
    header, body = _split(seed)
    names = sorted(k for k in header if k != "__metadata__")
    body = bytearray(body)
    changed = False
    for _ in range(draw(st.integers(0, 2))):
        changed = True
        name = draw(st.sampled_from(names))
        op = draw(st.sampled_from(("dtype", "shape", "offsets", "drop", "rename", "add", "nan", "metadata", "json")))
        if not isinstance(header, dict):  # an earlier JSON edit replaced the whole header
            break
        entry = header.get(name)
        if op in ("dtype", "shape", "offsets", "nan") and not _intact(entry):
            continue  # dropped, renamed or scrambled by an earlier edit
        if op == "dtype":
            entry["dtype"] = draw(st.sampled_from(DTYPES))
        elif op == "shape":
            shape = list(entry["shape"])
            entry["shape"] = draw(st.sampled_from((shape[::-1], shape + [1], shape[:-1], [0], [], [10**12], [-1],
                                                   [s * 2 for s in shape], [2**62, 2**62])))  # fmt: skip
        elif op == "offsets":
            a, b = entry["data_offsets"]
            entry["data_offsets"] = draw(st.sampled_from(([b, a], [a, b + 4], [a + 4, b], [0, b - a], [a, 2**40],
                                                          [a, len(body) + 8], [-8, b], [a, "x"])))  # fmt: skip
        elif op == "drop":
            header.pop(name, None)
        elif op == "rename" and name in header:
            header[name + ".renamed"] = header.pop(name)
        elif op == "add":
            header["extra.weight"] = {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}
        elif op == "nan":
            a, b = entry["data_offsets"]
            if b - a >= 4 and entry.get("dtype") == "F32" and 0 <= a and b <= len(body):
                pos = a + 4 * draw(st.integers(0, (b - a) // 4 - 1))
                body[pos : pos + 4] = np.float32(draw(st.sampled_from(ODD_FLOATS))).tobytes()
        elif op == "metadata":
            header["__metadata__"] = draw(st.sampled_from(({"a": 1}, [], "x", {"format": "pt"}, None)))
        else:
            header = draw(mutated_json(header, max_ops=1))
    data = _join(header, bytes(body), pad=draw(st.sampled_from((0, 0, 0, 1 << 16))))  # a 64 KiB header, too
    if draw(st.integers(0, 5)) == 0:
        changed = True
        data = struct.pack("<Q", draw(st.sampled_from(HEADER_LENGTHS))) + data[8:]
    mutated = draw(mutated_bytes(data, hot=min(len(data), 2000), max_ops=draw(st.sampled_from((0, 0, 0, 1, 3)))))
    return mutated, not changed and mutated == data and data == seed


@st.composite
def config_files(draw) -> tuple[bytes, bool]:
    _, seed = tiny_checkpoint()
    if draw(st.integers(0, 3)):
        return seed, True
    doc = json.loads(seed)
    if draw(st.booleans()):
        key = draw(st.sampled_from(sorted(doc["model_config"])))
        doc["model_config"][key] = draw(
            st.sampled_from((0, -1, 2048, 10**9, 2**31, 1.5, "x", None, True, [], [10**9], [2048] * 3, float("nan")))
        )
        return json.dumps(doc).encode(), False
    data = draw(json_text(doc))
    return data, data == json.dumps(doc, indent=1).encode() and json.loads(data) == json.loads(seed)


def validate(weights_path: Path):
    def check(result) -> None:
        import torch

        from polysense.model.checkpoint import read_safetensors

        model, cfg = result
        state = read_safetensors(weights_path)
        own = model.state_dict()
        if set(state) != set(own):
            raise ContractViolation(f"model tensors {sorted(set(own) ^ set(state))[:5]} differ from the file's")
        for name, t in own.items():
            if not torch.isfinite(t).all():
                raise ContractViolation(f"parameter {name} is not finite")
            if t.shape != state[name].shape or not torch.equal(t, state[name].to(t.dtype)):
                raise ContractViolation(f"parameter {name} differs from the file's tensor")

    return check


@fuzz_settings(quick=250, long=12000)
@given(weights=weights_files(), config=config_files(), name_kind=NAME_KINDS)
def test_load_model(weights, config, name_kind):
    from polysense.model.checkpoint import load_model

    (wdata, wvalid), (cdata, cvalid) = weights, config
    folder = fresh_folder(WORK / "case", odd_name("run", "", name_kind))
    path = folder / odd_name("model", ".safetensors", name_kind)
    path.write_bytes(wdata)
    path.with_suffix(".json").write_bytes(cdata)
    run_reader(
        lambda: load_model(path), [path, path.with_suffix(".json")], validate(path), valid_input=wvalid and cvalid
    )
