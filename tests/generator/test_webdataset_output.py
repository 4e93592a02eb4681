"""``--output-format webdataset``: shards hold the folder output's files byte for byte, the model's loader and
``webdataset`` read them, a resumed or killed run neither loses nor duplicates an object."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import pytest
from conftest import require

from polysense.core import dataset_format as fmt
from polysense.core import shards
from polysense.generator.config import GenerateConfig, RunConfig
from polysense.generator.cycles_render import CyclesConfig
from polysense.generator.runner import run
from polysense.generator.surface_points import PointsConfig

POINTS_ONLY = dict(views=2, resolution=16, sensors=("points",), write_glb=False, run=RunConfig(workers=0))


def _files(obj_dir: Path) -> dict[str, bytes]:
    return {rel: (obj_dir / rel).read_bytes() for rel in shards.object_files(obj_dir)}


def _meta_without_run_fields(data: bytes) -> dict:
    """meta.json less what legitimately differs between two runs of one seed: wall-clock timings (``timings_s``,
    the sensors' ``*_s`` fields) and the run's own output settings (``config.out``, ``output_format``,
    ``shard_size``)."""
    meta = json.loads(data)
    meta.pop("timings_s")
    for sensor in meta["sensors"].values():
        for key in [k for k, v in sensor.items() if k.endswith("_s") and isinstance(v, float)]:
            sensor.pop(key)
    for key in ("out", "output_format", "shard_size"):
        meta["config"].pop(key)
    return meta


@pytest.mark.blender
@pytest.mark.slow
def test_shards_match_folder_output_and_both_load_equal(tmp_path):
    require("bpy")
    wds = require("webdataset")
    from polysense.model.training import data

    base = GenerateConfig(
        count=2,
        views=2,
        resolution=32,
        samples=4,
        sensors=("rgb", "depth", "normal", "mask", "points"),
        write_glb=False,
        cycles=CyclesConfig(threads=1),
        points=PointsConfig(surface_count=512, near_surface_count=0, uniform_count=0),
        run=RunConfig(workers=0),
        seed=5,
    )
    folder = dataclasses.replace(base, out=str(tmp_path / "folder"))
    sharded = dataclasses.replace(base, out=str(tmp_path / "wds"), output_format="webdataset", shard_size=1)
    assert len(run(folder, progress=False).done) == 2
    assert len(run(sharded, progress=False).done) == 2
    root = Path(sharded.out)
    assert sorted(p.name for p in root.iterdir()) == ["config.json", "manifest.jsonl", "shards"]
    listed = fmt.list_shards(root)
    assert [p.name for p, _ in listed] == ["shard-000000.tar", "shard-000001.tar"]

    # read back with webdataset itself: one sample per object, every folder file, the same bytes
    samples = list(wds.WebDataset(str(root / "shards/shard-{000000..000001}.tar"), shardshuffle=False))
    assert [s["__key__"] for s in samples] == [d.name for d in fmt.list_objects(folder.out)]
    differing = set()
    for s in samples:
        want = _files(Path(folder.out) / s["__key__"])
        got = {unquote(k): v for k, v in s.items() if not k.startswith("__")}
        assert sorted(got) == sorted(want)
        differing |= {rel for rel in want if got[rel] != want[rel]}
        assert _meta_without_run_fields(got["meta.json"]) == _meta_without_run_fields(want["meta.json"])
    assert differing <= {"meta.json"}, differing  # every image, EXR, npz, mesh and camera file byte for byte

    # the model's loader: the same arrays from a folder and from its shard
    dcfg = data.DataConfig(image_size=32)
    from_shards = {o.uid: o for shard, uids in listed for o in data.load_shard(shard, dcfg, uids)}
    for obj_dir in fmt.list_objects(folder.out):
        a, b = data.load_object(obj_dir, dcfg), from_shards[obj_dir.name]
        for f in dataclasses.fields(a):
            va, vb = getattr(a, f.name), getattr(b, f.name)
            assert np.array_equal(va, vb) if isinstance(va, np.ndarray) else va == vb, f.name
    ds_folder, ds_shards = data.ObjectDataset(folder.out, dcfg, "all"), data.ObjectDataset(root, dcfg, "all")
    assert sorted(o.uid for o in ds_folder.objects) == sorted(o.uid for o in ds_shards.objects)
    item_a, item_b = ds_folder[0, 3], ds_shards[[o.uid for o in ds_shards.objects].index(ds_folder.objects[0].uid), 3]
    assert all(np.array_equal(item_a[k], item_b[k]) for k in item_a)


@pytest.mark.slow
def test_resume_continues_shards_and_staged_objects_are_not_rebuilt(tmp_path):
    out = str(tmp_path / "ds")
    cfg = GenerateConfig(**POINTS_ONLY, out=out, count=3, output_format="webdataset", shard_size=2)
    s1 = run(cfg, progress=False)
    assert s1.done == [r["uid"] for r in fmt.read_jsonl(Path(out) / "manifest.jsonl")]
    assert [sorted(u) for _, u in fmt.list_shards(out)] == [sorted(s1.done[:2]), [s1.done[2]]]
    s2 = run(dataclasses.replace(cfg, count=5), progress=False)
    assert len(s2.skipped) == 3 and len(s2.done) == 2
    assert [p.name for p, _ in fmt.list_shards(out)] == [f"shard-00000{i}.tar" for i in range(3)]
    assert sorted(fmt.finished_uids(out)) == sorted(s1.done + s2.done)
    assert not (Path(out) / ".staging").exists() and not (Path(out) / ".tmp").exists()

    # a run killed with an object staged but not yet sharded: the next run packs it without rebuilding it
    from polysense.generator.object_pipeline import generate_object
    from polysense.generator.procedural import procedural_uids
    from polysense.generator.sources import SourceItem
    from polysense.generator.webdataset_output import ShardWriter

    writer = ShardWriter(Path(out), shard_size=10)
    uid = procedural_uids(6)[5]
    writer.add(generate_object(SourceItem(uid, "procedural"), cfg, writer.staging))  # staged (1 < 10), no shard
    (Path(out) / shards.shard_name(7)).write_bytes(b"half")  # an unlisted shard of a killed run
    (Path(out) / (shards.shard_name(3) + ".partial")).write_bytes(b"half")
    s3 = run(dataclasses.replace(cfg, count=6), progress=False)
    assert s3.done == [] and uid in s3.skipped and len(s3.skipped) == 6
    assert sorted(p.name for p in (Path(out) / "shards").iterdir()) == [f"shard-00000{i}.tar" for i in range(4)]
    assert fmt.list_shards(out)[-1][1] == {uid}


@pytest.mark.slow
def test_sigkill_leaves_only_whole_shards_and_restart_finishes(tmp_path):
    out = tmp_path / "ds"
    cmd = [
        *[sys.executable, "-m", "polysense.cli", "generate", "--out", str(out), "--count", "7", "--views", "2"],
        *["--resolution", "16", "--sensors", "points", "--no-write-glb", "--run.workers", "1"],
        *["--output-format", "webdataset", "--shard-size", "2"],
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(fmt.read_jsonl(out / "manifest.jsonl")) < 2:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    listed = fmt.read_jsonl(out / "manifest.jsonl")
    assert len(listed) >= 2
    for shard, uids in fmt.list_shards(out):  # every listed object is whole in its shard
        got = dict(shards.read_shard(shard))
        assert uids <= set(got)
        assert all({"meta.json", "cameras.json", "points/surface.npz"} <= set(got[u]) for u in uids)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    uids = [u for _, us in fmt.list_shards(out) for u in us]
    assert len(uids) == len(set(uids)) == 7
    assert sorted(p.name for p in (out / "shards").iterdir()) == [p.name for p, _ in fmt.list_shards(out)]
    assert not (out / ".staging").exists() and not (out / ".tmp").exists()
