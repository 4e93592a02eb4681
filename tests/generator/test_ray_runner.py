"""The Ray backend when a worker is SIGKILLed mid-object: the object is rerun (RAY_RETRIES), or, when every
attempt dies, recorded in errors.jsonl; in both cases nothing half-written is listed or left behind."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest
from conftest import require

from polysense.core import dataset_format as fmt
from polysense.core import shards
from polysense.generator import runner
from polysense.generator.config import GenerateConfig, RunConfig
from polysense.generator.procedural import procedural_uids
from polysense.generator.surface_points import PointsConfig

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ray():
    ray = require("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _descends_from_us(pid: int) -> bool:
    """``pid`` is a process of this test's own Ray instance (its raylet is our child)."""
    me = os.getpid()
    while pid > 1:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            return False
        pid = int(stat.rsplit(")", 1)[1].split()[1])
        if pid == me:
            return True
    return False


class _Killer(threading.Thread):
    """SIGKILLs the Ray worker building ``uid`` once its temporary object folder exists (the object is half
    written), at most ``times`` times."""

    def __init__(self, tmp_root: Path, uid: str, times: int) -> None:
        super().__init__(daemon=True)
        self.tmp_root, self.uid, self.times = tmp_root, uid, times
        self.killed: list[int] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set() and len(self.killed) < self.times:
            for p in self.tmp_root.glob(f"{self.uid}.*") if self.tmp_root.is_dir() else []:
                pid = int(p.name.rsplit(".", 1)[1])
                if pid in self.killed:  # its half-written folder outlives it
                    continue
                try:  # the worker may exit between the listing and the read (its /proc entry goes with it)
                    cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
                except OSError:
                    continue
                if cmd.startswith(b"ray::build") and _descends_from_us(pid):
                    time.sleep(0.2)  # inside generate_object: files are being written
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        continue
                    self.killed.append(pid)
            time.sleep(0.01)


def _cfg(tmp_path: Path, **kw) -> GenerateConfig:
    args = dict(
        out=str(tmp_path / "ds"),
        count=3,
        views=2,
        resolution=16,
        sensors=("points",),
        write_glb=False,
        points=PointsConfig(surface_count=400_000),  # ~1 s per object: time to be killed inside it
        run=RunConfig(backend="ray", timeout_s=300),
    )
    return GenerateConfig(**{**args, **kw})


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds Ray workers through /proc (Linux)")
def test_worker_killed_mid_object_is_rerun(tmp_path, ray):
    cfg = _cfg(tmp_path)
    uid = procedural_uids(3)[1]
    killer = _Killer(Path(cfg.out) / ".tmp", uid, times=1)
    killer.start()
    s = runner.run(cfg, progress=False)
    killer.stop.set()
    killer.join()
    assert len(killer.killed) == 1
    assert sorted(s.done) == sorted(procedural_uids(3)) and not s.failed  # the killed object was rerun
    assert [r["uid"] for r in fmt.read_jsonl(Path(cfg.out) / "manifest.jsonl")].count(uid) == 1
    for d in fmt.list_objects(cfg.out):
        assert {"meta.json", "cameras.json", "points/surface.npz"} <= set(shards.object_files(d))
    assert not (Path(cfg.out) / ".tmp").exists()


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds Ray workers through /proc (Linux)")
def test_worker_killed_on_every_attempt_is_recorded_in_errors(tmp_path, ray):
    cfg = _cfg(tmp_path, output_format="webdataset", shard_size=2)
    uid = procedural_uids(3)[0]
    killer = _Killer(Path(cfg.out) / ".staging" / ".tmp", uid, times=1 + runner.RAY_RETRIES)
    killer.start()
    s = runner.run(cfg, progress=False)
    killer.stop.set()
    killer.join()
    assert len(killer.killed) == 1 + runner.RAY_RETRIES
    errors = fmt.read_jsonl(Path(cfg.out) / "errors.jsonl")
    assert [e["uid"] for e in errors] == [uid] and "ray task failed" in errors[0]["error"]
    assert [f["uid"] for f in s.failed] == [uid] and sorted(s.done) == sorted(procedural_uids(3)[1:])
    assert fmt.finished_uids(cfg.out) == set(s.done)  # the killed object is in no shard
    assert [set(got) for _, got in [(p, dict(shards.read_shard(p))) for p, _ in fmt.list_shards(cfg.out)]] == [
        set(s.done)
    ]
    assert sorted(p.name for p in Path(cfg.out).iterdir()) == [
        "config.json",
        "errors.jsonl",
        "manifest.jsonl",
        "shards",
    ]


def test_objects_run_concurrently_on_every_cpu(tmp_path, ray):
    """Two CPUs: two objects are built at once, also in a run that follows another (the in-flight bound once
    read available_resources(), which lags behind the tasks that just finished, and held a 2-CPU instance to one
    task at a time)."""
    runner.run(_cfg(tmp_path, out=str(tmp_path / "before"), count=2), progress=False)
    cfg = _cfg(tmp_path, count=4)
    tmp_root, most, stop = Path(cfg.out) / ".tmp", [0], threading.Event()

    def watch():
        while not stop.is_set():
            building = len(list(tmp_root.glob("proc-*"))) if tmp_root.is_dir() else 0
            most[0] = max(most[0], building)
            time.sleep(0.01)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    s = runner.run(cfg, progress=False)
    stop.set()
    watcher.join()
    assert len(s.done) == 4 and most[0] == 2
