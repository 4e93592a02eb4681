"""The persistent model worker with real processes and the shipped checkpoint, on two tiny images.

The worker runs in this test's Python (the project's environment), as the add-on runs it in the external
Python: ``python -m polysense.model.reconstruction.worker``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import require

from polysense.addon import model_worker as mw
from polysense.addon import reconstruct_runner as rr
from polysense.addon.reconstruct_job import ReconstructJob

pytestmark = pytest.mark.slow
OUTPUT_FILES = ("gaussians.ply", "cameras.json", "mesh.ply", "mesh.glb")
#: report.json keys that describe the process, not the reconstruction.
PROCESS_KEYS = ("timings_s", "peak_memory_mb")


@pytest.fixture(scope="module")
def checkpoint() -> str:
    require("torch")
    from polysense.model import checkpoint as ckpt

    if not ckpt.DEFAULT_CHECKPOINT.is_file():
        pytest.skip(f"shipped checkpoint missing: {ckpt.DEFAULT_CHECKPOINT}")
    return str(ckpt.DEFAULT_CHECKPOINT)


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> list[str]:
    """Two 48 px views of a two-coloured blob on white."""
    from PIL import Image, ImageDraw

    root = tmp_path_factory.mktemp("views")
    paths = []
    for i, (rgb, shift) in enumerate((((200, 80, 40), 0), ((60, 160, 200), 6))):
        img = Image.new("RGB", (48, 48), (255, 255, 255))
        draw = ImageDraw.Draw(img)
        draw.ellipse((10 + shift, 8, 38 + shift, 40), fill=rgb)
        draw.rectangle((18, 20, 30 + shift, 44), fill=(rgb[2], rgb[0], rgb[1]))
        img.save(root / f"view_{i}.png")
        paths.append(str(root / f"view_{i}.png"))
    return paths


@pytest.fixture(scope="module")
def worker(checkpoint):
    w = mw.ModelWorker(sys.executable)
    yield w
    w.stop()


def worker_pids() -> list[int]:
    """Live model-worker processes that are children of this process."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
            status = (entry / "status").read_text()
        except OSError:
            continue
        ppid = next((int(ln.split()[1]) for ln in status.splitlines() if ln.startswith("PPid:")), -1)
        state = next((ln.split()[1] for ln in status.splitlines() if ln.startswith("State:")), "")
        if ppid == os.getpid() and mw.WORKER_MODULE.encode() in cmdline and state != "Z":
            pids.append(int(entry.name))
    return pids


def cold_cli(images: list[str], out: Path, checkpoint: str) -> None:
    cmd = [
        sys.executable,
        "-m",
        "polysense.cli.main",
        "reconstruct",
        *images,
        "-o",
        str(out),
        "--checkpoint",
        checkpoint,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]


def reconstruction_record(out: Path) -> dict:
    report = json.loads((out / "report.json").read_text())
    return {
        "files": {name: (out / name).read_bytes() for name in OUTPUT_FILES},
        "report": {k: v for k, v in report.items() if k not in PROCESS_KEYS},
        "timing_keys": sorted(report["timings_s"]),
    }


def test_two_worker_requests_equal_two_cold_runs(tmp_path, worker, images, checkpoint):
    """Byte-equal outputs: the CPU model is deterministic run to run and process to process."""
    opts = rr.ReconstructOptions(checkpoint=checkpoint)
    cold = []
    for k in range(2):
        cold_cli(images, tmp_path / f"cold_{k}", checkpoint)
        cold.append(reconstruction_record(tmp_path / f"cold_{k}"))
    warm = []
    for k in range(2):
        outputs = worker.reconstruct(images, tmp_path / f"warm_{k}", opts)
        assert Path(outputs["report"]) == tmp_path / f"warm_{k}" / "report.json"
        warm.append(reconstruction_record(tmp_path / f"warm_{k}"))
    assert worker.starts == 1
    for record in (cold[1], *warm):
        assert record["files"] == cold[0]["files"]
        assert record["report"] == cold[0]["report"]
        assert record["timing_keys"] == cold[0]["timing_keys"]


def test_worker_count_during_and_after_stop(tmp_path, checkpoint, images):
    w = mw.ModelWorker(sys.executable)
    before = worker_pids()
    w.reconstruct(images, tmp_path / "a", rr.ReconstructOptions(checkpoint=checkpoint, outputs=("gaussians",)))
    assert len(worker_pids()) == len(before) + 1 and w.pid in worker_pids()
    w.stop()
    assert worker_pids() == before and not w.alive
    w.stop()  # idempotent


def test_next_request_succeeds_after_kill_9(tmp_path, worker, images, checkpoint):
    opts = rr.ReconstructOptions(checkpoint=checkpoint, outputs=("gaussians",))
    worker.reconstruct(images, tmp_path / "a", opts)
    first_pid, starts = worker.pid, worker.starts
    os.kill(first_pid, signal.SIGKILL)
    out = worker.reconstruct(images, tmp_path / "b", opts)  # idle death: restarted transparently
    assert Path(out["gaussians"]).is_file()
    assert worker.pid != first_pid and worker.starts == starts + 1
    assert first_pid not in worker_pids()


def test_kill_9_mid_request_fails_that_job_and_the_next_succeeds(tmp_path, worker, images, checkpoint):
    opts = rr.ReconstructOptions(checkpoint=checkpoint)

    def run(out_dir, progress, cancel):
        return worker.reconstruct(images, out_dir, opts, progress, cancel)

    def kill_at_network(stage, fraction):
        if stage == "network" and worker.pid:
            os.kill(worker.pid, signal.SIGKILL)

    def killing_run(out_dir, progress, cancel):
        return worker.reconstruct(images, out_dir, opts, lambda s, f: (kill_at_network(s, f), progress(s, f)), cancel)

    out = tmp_path / "killed"
    state = ReconstructJob(killing_run, out, owns_out_dir=True).start().wait(600)
    assert state.phase == "failed" and "died" in state.error, state
    assert not out.exists()
    state = ReconstructJob(run, tmp_path / "after").start().wait(600)
    assert state.phase == "done" and Path(state.outputs["gaussians"]).is_file()


def test_cancel_mid_request_halts_it_and_leaves_no_files(tmp_path, worker, images, checkpoint):
    opts = rr.ReconstructOptions(checkpoint=checkpoint)
    worker.reconstruct(images, tmp_path / "warm", opts)  # the worker is up: the cancel lands mid-model
    pid = worker.pid
    job: ReconstructJob | None = None
    stages = []

    def run(out_dir, progress, cancel):
        def on_progress(stage, fraction):
            stages.append(stage)
            if stage == "network":
                job.cancel()
            progress(stage, fraction)

        return worker.reconstruct(images, out_dir, opts, on_progress, cancel)

    for owned in (True, False):
        out = tmp_path / f"cancelled_{owned}"
        job = ReconstructJob(run, out, owns_out_dir=owned)
        state = job.start().wait(600)
        assert state.phase == "cancelled" and state.outputs is None
        assert not out.exists() if owned else list(out.iterdir()) == []
        assert "mesh" not in stages  # halted before the end, not run to completion
        stages.clear()
    assert worker.pid == pid  # the worker halted the request and kept serving
    assert Path(worker.reconstruct(images, tmp_path / "next", opts)["gaussians"]).is_file()
