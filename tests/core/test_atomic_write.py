"""core/atomic_write.py: the target is the old file or the whole new one; a failed write leaves no trace."""

from __future__ import annotations

import json

import pytest

from polysense.core import atomic_write as aw


def test_writes_replace_the_target(tmp_path):
    p = tmp_path / "a.json"
    aw.write_json_atomic(p, {"x": [1, 2]})
    assert json.loads(p.read_text()) == {"x": [1, 2]}
    aw.write_text_atomic(p, "new", fsync=True)
    assert p.read_text() == "new"
    aw.write_bytes_atomic(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.json"]


def test_a_failed_write_keeps_the_old_file_and_removes_the_partial(tmp_path):
    p = tmp_path / "model.bin"
    p.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="disk full"):
        with aw.atomic_path(p) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("disk full")
    assert p.read_bytes() == b"old" and not aw.partial_path(p).exists()
    with pytest.raises(TypeError):
        aw.write_json_atomic(p, {"x": object()})
    assert p.read_bytes() == b"old" and sorted(x.name for x in tmp_path.iterdir()) == ["model.bin"]
