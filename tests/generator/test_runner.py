"""The run as a whole: dataset format, resume, bad assets, hangs, crashes, SIGKILL, regeneration."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from polysense.core import dataset_format as fmt
from polysense.core import frames
from polysense.generator.config import GenerateConfig, RunConfig
from polysense.generator.runner import run

FAST = dict(views=2, resolution=16, sensors=("points",), write_glb=False)


def _cfg(tmp_path, **kw) -> GenerateConfig:
    args = {**FAST, "out": str(tmp_path / "ds"), "count": 3, "run": RunConfig(workers=0)}
    args.update(kw)
    return GenerateConfig(**args)


@pytest.mark.slow
def test_dataset_format_files(tmp_path):
    cfg = _cfg(tmp_path, count=2)
    s = run(cfg, progress=False)
    assert len(s.done) == 2 and not s.failed
    root = Path(cfg.out)
    objs = fmt.list_objects(root)
    assert [o.name for o in objs] == s.done
    for o in objs:
        cams, files = fmt.read_cameras(o)
        assert len(cams) == 2
        meta = json.loads((o / "meta.json").read_text())
        for key in ("source", "uid", "categories", "normalization", "ground_truth_mesh", "seed", "config", "versions"):
            assert key in meta
        for rel in meta["files"].values():
            assert (o / rel).is_file(), rel
        tr = json.loads((o / "transforms.json").read_text())
        for cam, fr in zip(cams, tr["frames"]):
            # transforms.json cameras equal cameras.json cameras after the documented flip
            assert np.allclose(frames.world_from_cam_gl_to_cv(np.array(fr["transform_matrix"])), cam.world_from_cam)
            assert np.isclose(fr["fl_x"], cam.K_px[0, 0]) and np.isclose(fr["cx"], cam.K_px[0, 2])
        mesh = trimesh.load(o / meta["ground_truth_mesh"], process=False)
        assert np.isclose(np.ptp(mesh.vertices, axis=0).max(), 1.0)
    assert not (root / ".tmp").exists()


@pytest.mark.slow
def test_resume_skips_finished_and_overwrite_redoes(tmp_path):
    cfg = _cfg(tmp_path, count=2)
    run(cfg, progress=False)
    s2 = run(_cfg(tmp_path, count=3), progress=False)
    assert len(s2.skipped) == 2 and len(s2.done) == 1
    s3 = run(_cfg(tmp_path, count=3, overwrite=True), progress=False)
    assert len(s3.done) == 3
    assert len(fmt.list_objects(cfg.out)) == 3


@pytest.mark.slow
def test_regenerate_one_object_identically(tmp_path):
    a = _cfg(tmp_path, count=3, out=str(tmp_path / "a"))
    run(a, progress=False)
    uid = fmt.list_objects(a.out)[2].name
    b = _cfg(tmp_path, count=3, out=str(tmp_path / "b"), source="procedural")
    from polysense.generator.object_pipeline import generate_object
    from polysense.generator.sources import SourceItem

    Path(b.out).mkdir()
    generate_object(SourceItem(uid, "procedural"), b, Path(b.out))
    for name in ("cameras.json", "mesh.ply", "points/surface.npz"):
        pa, pb = Path(a.out) / uid / name, Path(b.out) / uid / name
        if name.endswith(".npz"):
            da, db = np.load(pa), np.load(pb)
            assert all(np.array_equal(da[k], db[k]) for k in da.files)
        else:
            assert pa.read_bytes() == pb.read_bytes(), name


def test_bad_assets_recorded_and_skipped(tmp_path):
    src = tmp_path / "assets"
    src.mkdir()
    trimesh.creation.box().export(src / "good.stl")
    (src / "empty.glb").write_bytes(b"")
    (src / "trunc.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    (src / "nofaces.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n"
    )
    (src / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    lst = tmp_path / "list.txt"
    lst.write_text(
        "\n".join(
            [
                "assets/good.stl",
                "assets/empty.glb",
                "assets/trunc.glb",
                "assets/nofaces.ply",
                "assets/nan.obj",
                "assets/unknown.xyz",
                "assets/missing.stl",
            ]
        )
    )
    (src / "unknown.xyz").write_text("?")
    cfg = _cfg(tmp_path, source=str(lst), count=0)
    s = run(cfg, progress=False)
    assert len(s.done) == 1
    errors = fmt.read_jsonl(Path(cfg.out) / "errors.jsonl")
    assert len(errors) == 6
    for e in errors:
        assert Path(e["file"]).name in e["error"], e  # the message names the file
    assert len(fmt.list_objects(cfg.out)) == 1


@pytest.mark.slow
def test_timeout_kills_worker_and_resume_finishes(tmp_path):
    from polysense.generator.surface_points import PointsConfig

    # 20M surface samples take far longer than 1.5 s: every object times out, its worker is killed.
    slow = _cfg(
        tmp_path, count=2, points=PointsConfig(surface_count=20_000_000), run=RunConfig(workers=1, timeout_s=1.5)
    )
    s = run(slow, progress=False)
    assert not s.done and len(s.failed) == 2 and all("timed out" in f["error"] for f in s.failed)
    assert fmt.list_objects(slow.out) == []
    s2 = run(_cfg(tmp_path, count=2, run=RunConfig(workers=1)), progress=False)
    assert len(s2.done) == 2


@pytest.mark.slow
def test_worker_crash_is_recorded_and_run_continues(tmp_path):
    import multiprocessing as mp

    cfg = _cfg(tmp_path, count=3, run=RunConfig(workers=1, timeout_s=120))
    killed = []

    def killer():
        deadline = time.time() + 60
        while time.time() < deadline and not killed:
            for child in mp.active_children():
                if child.pid and not killed:
                    time.sleep(0.5)
                    os.kill(child.pid, signal.SIGKILL)
                    killed.append(child.pid)
            time.sleep(0.05)

    t = threading.Thread(target=killer)
    t.start()
    s = run(cfg, progress=False)
    t.join()
    assert killed
    assert len(s.done) + len(s.failed) == 3 and len(s.done) >= 2
    assert all("crashed" in f["error"] for f in s.failed)


@pytest.mark.slow
def test_sigkill_and_restart_loses_nothing(tmp_path):
    out = tmp_path / "ds"
    cmd = [
        sys.executable,
        "-m",
        "polysense.cli",
        "generate",
        "--out",
        str(out),
        "--count",
        "6",
        "--views",
        "2",
        "--resolution",
        "16",
        "--sensors",
        "points",
        "--no-write-glb",
        "--run.workers",
        "1",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(fmt.read_jsonl(out / "manifest.jsonl")) < 2:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the parent and its worker die at once
    proc.wait()
    listed = fmt.read_jsonl(out / "manifest.jsonl")
    assert len(listed) >= 2
    for rec in listed:  # everything listed is complete
        assert (out / rec["dir"] / "meta.json").is_file() and (out / rec["dir"] / "cameras.json").is_file()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"{len({x['uid'] for x in listed})} already done" in r.stdout
    assert len(fmt.list_objects(out)) == 6
    assert not (out / ".tmp").exists()


@pytest.mark.slow
def test_ray_backend(tmp_path):
    from conftest import require

    ray = require("ray")
    cfg = _cfg(tmp_path, count=3, run=RunConfig(backend="ray", recycle_every=2, timeout_s=300))
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        s = run(cfg, progress=False)
    finally:
        ray.shutdown()
    assert len(s.done) == 3 and not s.failed
    assert {o.name for o in fmt.list_objects(cfg.out)} == set(s.done)
