"""The Reconstruct job (thread, progress, cancel, clean-up) and the model worker client, without a UI and
without torch: fake run functions and a fake worker process that speaks the worker's protocol."""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

import pytest

from polysense.addon import model_worker as mw
from polysense.addon import reconstruct_runner as rr
from polysense.addon.reconstruct_job import STAGING_PREFIX, ReconstructJob, run_staged


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")) if root.exists() else []


def _writer(names=("gaussians.ply", "report.json"), stages=("network", "merge")):
    def run(out_dir: Path, progress, cancel) -> dict:
        for i, stage in enumerate(stages):
            progress(stage, (i + 1) / len(stages))
        written = {}
        for name in names:
            (out_dir / name).write_text(name)
            written[name.split(".")[0]] = str(out_dir / name)
        return written

    return run


def test_job_relays_progress_and_publishes_outputs(tmp_path):
    seen = []
    run = _writer()

    def spy(out_dir, progress, cancel):
        return run(out_dir, lambda s, f: (seen.append((s, f)), progress(s, f)), cancel)

    job = ReconstructJob(spy, tmp_path / "out").start()
    state = job.wait(30)
    assert state.phase == "done" and state.finished and state.progress == 1.0
    assert seen == [("network", 0.5), ("merge", 1.0)]
    assert state.outputs == {"gaussians": str(tmp_path / "out" / "gaussians.ply"),
                             "report": str(tmp_path / "out" / "report.json")}  # fmt: skip
    assert _files(tmp_path / "out") == ["gaussians.ply", "report.json"]  # no staging folder left
    assert (tmp_path / "out" / "gaussians.ply").read_text() == "gaussians.ply"


def test_job_poll_sees_each_stage(tmp_path):
    gate = threading.Event()

    def run(out_dir, progress, cancel):
        progress("network", 0.25)
        gate.wait(30)
        return {}

    job = ReconstructJob(run, tmp_path / "out").start()
    for _ in range(3000):
        state = job.poll()
        if state.stage == "network":
            break
        threading.Event().wait(0.01)
    assert (state.phase, state.stage, state.progress) == ("running", "network", 0.25)
    gate.set()
    assert job.wait(30).phase == "done"


def test_job_failure_reported_and_cleaned(tmp_path):
    def run(out_dir, progress, cancel):
        (out_dir / "gaussians.ply").write_text("partial")
        raise rr.ReconstructError("the model failed: boom")

    keep = tmp_path / "user_out"
    keep.mkdir()
    (keep / "mine.txt").write_text("user file")
    state = ReconstructJob(run, keep).start().wait(30)
    assert state.phase == "failed" and "boom" in state.error and state.outputs is None
    assert _files(keep) == ["mine.txt"]  # the user's folder keeps its files, gains none
    owned = tmp_path / "polysense_tmp"
    assert ReconstructJob(run, owned, owns_out_dir=True).start().wait(30).phase == "failed"
    assert not owned.exists()


@pytest.mark.parametrize("owned", [False, True])
def test_job_cancel_mid_run_leaves_no_files(tmp_path, owned):
    started = threading.Event()

    def run(out_dir, progress, cancel):
        (out_dir / "gaussians.ply").write_text("partial")
        progress("network", 0.0)
        started.set()
        assert cancel.wait(30)
        raise rr.ReconstructCancelled("cancelled")

    out = tmp_path / "out"
    job = ReconstructJob(run, out, owns_out_dir=owned).start()
    assert started.wait(30)
    assert job.poll().phase == "running"
    job.cancel()
    state = job.wait(30)
    assert state.phase == "cancelled" and state.outputs is None
    assert not out.exists() if owned else _files(out) == []


def test_cancel_that_arrives_as_the_run_returns_publishes_nothing(tmp_path):
    job = None

    def run(out_dir, progress, cancel):
        job.cancel()  # e.g. Esc pressed while the last file was written: the run did not see it
        return _writer()(out_dir, progress, cancel)

    job = ReconstructJob(run, tmp_path / "out")
    assert job.start().wait(30).phase == "cancelled"
    assert _files(tmp_path / "out") == []


def test_run_staged_maps_relative_and_foreign_paths(tmp_path):
    def run(out_dir, progress, cancel):
        (out_dir / "sub").mkdir()
        (out_dir / "sub" / "a.txt").write_text("a")
        return {"a": str(out_dir / "sub" / "a.txt"), "input": "/elsewhere/img.png"}

    out = run_staged(run, tmp_path / "o")
    assert out == {"a": str(tmp_path / "o" / "sub" / "a.txt"), "input": "/elsewhere/img.png"}
    assert not any(p.name.startswith(STAGING_PREFIX) for p in (tmp_path / "o").iterdir())


# --- the worker client against a fake worker ----------------------------------------------------------


def _fake_worker(tmp_path: Path, on_request: str) -> str:
    """An executable 'python' that answers the import probes and, as the worker, says ready and runs
    ``on_request`` (Python, with ``rid``, ``req``, ``send`` in scope) for each request line."""
    script = tmp_path / "fakeworker"
    body = "\n".join("        " + line for line in on_request.splitlines())
    script.write_text(
        f"#!{sys.executable}\n"
        "import json, os, sys, time\n"
        "if sys.argv[1] == '-c':\n    sys.exit(0)\n"
        "def send(obj):\n    sys.stdout.write(json.dumps(obj) + '\\n'); sys.stdout.flush()\n"
        "send({'ready': True, 'pid': os.getpid()})\n"
        "for line in sys.stdin:\n"
        "    msg = json.loads(line)\n"
        "    if 'reconstruct' in msg:\n"
        "        rid, req = msg['id'], msg['reconstruct']\n"
        f"{body}\n"
    )
    script.chmod(0o755)
    return str(script)


def test_worker_client_reuses_one_process(tmp_path):
    py = _fake_worker(
        tmp_path,
        "send({'id': rid, 'stage': 'network', 'progress': 0.5})\n"
        "print('a stray line on stdout')\n"
        "send({'id': rid, 'done': True, 'outputs': {'report': req['out'] + '/report.json', 'pid': os.getpid()}})",
    )
    worker = mw.ModelWorker(py)
    try:
        seen = []
        first = worker.reconstruct(["/a.png"], "/o1", rr.ReconstructOptions(), progress=lambda s, f: seen.append(s))
        second = worker.reconstruct(["/a.png"], "/o2", rr.ReconstructOptions())
        assert first["report"] == "/o1/report.json" and second["report"] == "/o2/report.json"
        assert first["pid"] == second["pid"] == worker.pid and worker.starts == 1
        assert seen == ["start_model", "start_model", "network"]
    finally:
        worker.stop()
    assert not worker.alive


def test_worker_client_kills_a_worker_that_ignores_cancel(tmp_path):
    py = _fake_worker(tmp_path, "send({'id': rid, 'stage': 'network', 'progress': 0.0})\ntime.sleep(60)")
    worker = mw.ModelWorker(py, cancel_grace_s=0.3)
    cancel = threading.Event()
    with pytest.raises(rr.ReconstructCancelled):
        worker.reconstruct(["/a.png"], "/o", rr.ReconstructOptions(), progress=lambda s, f: s == "network" and cancel.set(), cancel=cancel)  # fmt: skip
    assert not worker.alive


def test_worker_client_reports_a_death_mid_request_then_restarts(tmp_path):
    marker = tmp_path / "died_once"
    py = _fake_worker(
        tmp_path,
        f"if not os.path.exists({str(marker)!r}):\n"
        f"    open({str(marker)!r}, 'w').close()\n"
        "    send({'id': rid, 'stage': 'network', 'progress': 0.0})\n"
        "    print('Killed: out of memory', file=sys.stderr); sys.stderr.flush(); os._exit(9)\n"
        "send({'id': rid, 'done': True, 'outputs': {}})",
    )
    worker = mw.ModelWorker(py)
    try:
        with pytest.raises(rr.ReconstructError, match=r"died \(exit code 9\).*out of memory"):
            worker.reconstruct(["/a.png"], "/o", rr.ReconstructOptions())
        assert worker.reconstruct(["/a.png"], "/o", rr.ReconstructOptions()) == {}
        assert worker.starts == 2
    finally:
        worker.stop()


def test_worker_start_failure_names_the_missing_module(tmp_path):
    script = tmp_path / "notorch"
    script.write_text(
        f"#!{sys.executable}\nimport sys\nprint(\"ModuleNotFoundError: No module named 'torch'\", file=sys.stderr)\nsys.exit(1)\n"
    )
    script.chmod(0o755)
    with pytest.raises(rr.ReconstructError, match="cannot import torch"):
        mw.ModelWorker(str(script)).reconstruct(["/a.png"], "/o", rr.ReconstructOptions())
    with pytest.raises(rr.ReconstructError, match="no external Python"):
        mw.ModelWorker("").reconstruct(["/a.png"], "/o", rr.ReconstructOptions())


def test_request_matches_the_command_line():
    opts = rr.ReconstructOptions(checkpoint="/w.safetensors", outputs=("gaussians",), max_gaussians=500, merge=False,
                                 poses="/cams.json")  # fmt: skip
    req = mw.request_for(["/a.png"], "/out", opts)
    assert json.loads(json.dumps(req)) == {
        "images": ["/a.png"],
        "out": "/out",
        "config": {"outputs": ["gaussians"], "merge": False, "checkpoint": "/w.safetensors", "max_gaussians": 500,
                   "poses": "/cams.json"},
    }  # fmt: skip
    assert mw.worker_command("/py", "/w.safetensors") == [
        "/py",
        "-m",
        mw.WORKER_MODULE,
        "--checkpoint",
        "/w.safetensors",
    ]


def test_shared_worker_follows_the_python_and_stops(tmp_path):
    made = []

    class Stub:
        def __init__(self, python):
            self.python, self.stopped = python, False
            made.append(self)

        def stop(self):
            self.stopped = True

    try:
        a = mw.shared_worker("/py1", factory=Stub)
        assert mw.shared_worker("/py1", factory=Stub) is a
        b = mw.shared_worker("/py2", factory=Stub)
        assert a.stopped and not b.stopped
        mw.unregister()
        assert b.stopped
        mw.unregister()  # twice is harmless
    finally:
        mw.stop_shared_worker()
