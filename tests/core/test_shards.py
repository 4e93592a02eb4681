"""WebDataset shards (core/shards.py): member names, fixed headers, atomic writes, strict reading."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import pytest

from polysense.core import dataset_format as fmt
from polysense.core import shards
from polysense.core.errors import InputError


def _object(root: Path, uid: str, files: dict[str, bytes]) -> Path:
    d = root / uid
    for rel, data in files.items():
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        (d / rel).write_bytes(data)
    return d


@pytest.mark.parametrize(
    "uid, rel",
    [
        ("proc-blob-00000", "rgb/0000.png"),
        ("chair.v2-1a2b3c4d5e6f7a8b", "points/surface.npz"),
        ("a%b c", "lidar/scan 0.npz"),
        ("x", "meta.json"),
    ],
)
def test_member_name_round_trip(uid, rel):
    name = shards.member_name(uid, rel)
    assert "/" not in name and name.index(".") == len(name.split(".")[0])  # WebDataset's key: up to the 1st dot
    assert shards.split_member_name(name) == (uid, rel)
    assert shards.split_member_name(name.lower().replace(uid.lower(), uid)) == (uid, rel.lower())  # %2f too


@pytest.mark.parametrize("name", ["nodot", ".meta.json", "uid.%2Fetc%2Fpasswd", "uid.a%2F..%2Fb", "..%2E.x", "a%2Fb.x"])
def test_bad_member_names_are_refused(name):
    with pytest.raises(InputError):
        shards.split_member_name(name)


def test_write_read_round_trip_and_fixed_headers(tmp_path):
    a = _object(tmp_path / "src", "obj.a", {"meta.json": b"{}", "rgb/0000.png": b"\x89PNG", "rgb/0001.png": b"2"})
    b = _object(tmp_path / "src", "obj-b", {"meta.json": b"{ }", "points/surface.npz": b"npz"})
    p1, p2 = tmp_path / "one.tar", tmp_path / "two.tar"
    assert shards.write_shard(p1, [("obj.a", a), ("obj-b", b)]) == ["obj.a", "obj-b"]
    (a / "rgb/0000.png").touch()  # a newer mtime must not change the shard's bytes
    shards.write_shard(p2, [("obj.a", a), ("obj-b", b)])
    assert p1.read_bytes() == p2.read_bytes()
    got = list(shards.read_shard(p1))
    assert [u for u, _ in got] == ["obj.a", "obj-b"]
    assert got[0][1] == {"meta.json": b"{}", "rgb/0000.png": b"\x89PNG", "rgb/0001.png": b"2"}
    with tarfile.open(p1) as tar:
        infos = tar.getmembers()
    assert [i.name for i in infos][:3] == ["obj%2Ea.meta.json", "obj%2Ea.rgb%2F0000.png", "obj%2Ea.rgb%2F0001.png"]
    assert all(i.mtime == 0 and i.uid == 0 and i.uname == "" and i.mode == 0o644 for i in infos)
    extracted = {
        uid: sorted(p.relative_to(d).as_posix() for p in d.rglob("*") if p.is_file())
        for uid, d in shards.extracted_objects(p1, {"obj-b"})
    }
    assert extracted == {"obj-b": ["meta.json", "points/surface.npz"]}


def test_failed_write_leaves_no_shard(tmp_path):
    a = _object(tmp_path, "a", {"meta.json": b"{}"})
    target = tmp_path / "shards" / "shard-000000.tar"

    def objects():
        yield "a", a
        raise RuntimeError("killed mid-shard")

    with pytest.raises(RuntimeError):
        shards.write_shard(target, objects())
    assert list((tmp_path / "shards").iterdir()) == []


def test_read_refuses_non_tar_links_and_scattered_objects(tmp_path):
    (tmp_path / "junk.tar").write_bytes(b"not a tar" * 100)
    with pytest.raises(InputError, match="junk.tar"):
        list(shards.read_shard(tmp_path / "junk.tar"))

    def tar_of(path, members):
        with tarfile.open(path, "w") as tar:
            for name, kind in members:
                info = tarfile.TarInfo(name)
                if kind == "link":
                    info.type, info.linkname = tarfile.SYMTYPE, "/etc/passwd"
                    tar.addfile(info)
                else:
                    info.size = 1
                    tar.addfile(info, io.BytesIO(b"x"))

    tar_of(tmp_path / "link.tar", [("a.meta.json", "file"), ("a.rgb%2F0.png", "link")])
    with pytest.raises(InputError, match="not a regular file"):
        list(shards.read_shard(tmp_path / "link.tar"))
    tar_of(tmp_path / "split.tar", [("a.meta.json", "file"), ("b.meta.json", "file"), ("a.mesh.ply", "file")])
    with pytest.raises(InputError, match="not consecutive"):
        list(shards.read_shard(tmp_path / "split.tar"))


def test_manifest_lists_shards_last_record_wins(tmp_path):
    (tmp_path / "shards").mkdir()
    for i in range(2):
        (tmp_path / shards.shard_name(i)).write_bytes(b"")
    fmt.append_jsonl(
        tmp_path / "manifest.jsonl",
        [
            {"uid": "a", "shard": shards.shard_name(0)},
            {"uid": "b", "shard": shards.shard_name(0)},
            {"uid": "a", "shard": shards.shard_name(1)},  # rebuilt (--overwrite): read from shard 1 only
            {"uid": "c", "shard": "shards/missing.tar"},
        ],
    )
    assert fmt.list_shards(tmp_path) == [
        (tmp_path / shards.shard_name(0), {"b"}),
        (tmp_path / shards.shard_name(1), {"a"}),
    ]
    assert fmt.finished_uids(tmp_path) == {"a", "b"}
    assert fmt.list_objects(tmp_path) == []  # folders only
    fmt.append_jsonl(tmp_path / "manifest.jsonl", {"uid": "d", "shard": 3})
    with pytest.raises(InputError, match="manifest.jsonl"):
        fmt.list_shards(tmp_path)
