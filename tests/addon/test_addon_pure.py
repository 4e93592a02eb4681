"""Add-on parts that need no bpy: package import, attribute encoding, the runner's plumbing."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from polysense.addon import gaussian_object as go
from polysense.addon import reconstruct_runner as rr


def test_package_imports_without_bpy():
    code = "import sys; import polysense.addon as a; a.register; assert 'bpy' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("code", ["<f4", "<i1", "<u1", "<i2", "<u2", "<i4", "<u4", "<f8"])
def test_attribute_encoding_round_trips_bits(rng, code):
    dt = np.dtype(code)
    if dt.kind == "f":
        values = rng.normal(size=64).astype(dt)
        values[:3] = [np.nan, -np.inf, -0.0]
    else:
        info = np.iinfo(dt)
        values = rng.integers(info.min, info.max, 64, endpoint=True, dtype=dt)
    buf = go.encode_column(values, code)
    kind = go.attribute_type_for(code)
    assert buf.dtype == (np.float32 if kind == "FLOAT" else np.int32)
    assert buf.size == (2 * 64 if kind == "INT32_2D" else 64)
    back = go.decode_column(buf, code)
    assert back.dtype == dt.newbyteorder("=")
    np.testing.assert_array_equal(back.view(f"u{dt.itemsize}"), values.view(f"u{dt.itemsize}"))


def test_external_command_and_progress_parsing():
    opts = rr.ReconstructOptions(
        checkpoint="/w.safetensors", outputs=("gaussians", "cameras"), max_gaussians=5000, merge=False
    )
    cmd = rr.external_command("/py", ["/a.png", "/b.png"], "/out", opts)
    assert cmd[:6] == ["/py", "-m", "polysense.cli", "reconstruct", "/a.png", "/b.png"]
    assert cmd[cmd.index("-o") + 1] == "/out" and "--progress-jsonl" in cmd and "--no-merge" in cmd
    assert cmd[cmd.index("--checkpoint") + 1] == "/w.safetensors"
    assert cmd[cmd.index("--max-gaussians") + 1] == "5000"
    assert cmd[cmd.index("--outputs") + 1 :] == ["gaussians", "cameras"]
    assert "--poses" not in cmd
    posed = rr.external_command("/py", ["/a.png"], "/out", rr.ReconstructOptions(poses="/cams.json"))
    assert posed[posed.index("--poses") + 1] == "/cams.json"
    assert rr.parse_progress_line('{"stage": "encode", "progress": 0.5}\n') == {"stage": "encode", "progress": 0.5}
    assert rr.parse_progress_line("loading weights...") is None
    assert rr.parse_progress_line("{broken") is None


def test_validate_inputs_errors(tmp_path):
    img = tmp_path / "a.png"
    img.write_bytes(b"\x89PNG" + b"0" * 32)
    assert rr.validate_inputs([img], rr.ReconstructOptions()) == [str(img.resolve())]
    with pytest.raises(rr.ReconstructError, match="no input images"):
        rr.validate_inputs([], rr.ReconstructOptions())
    with pytest.raises(rr.ReconstructError, match="image not found"):
        rr.validate_inputs([tmp_path / "nope.png"], rr.ReconstructOptions())
    with pytest.raises(rr.ReconstructError, match="checkpoint not found"):
        rr.validate_inputs([img], rr.ReconstructOptions(checkpoint=str(tmp_path / "w.safetensors")))
    with pytest.raises(rr.ReconstructError, match="poses file not found"):
        rr.validate_inputs([img], rr.ReconstructOptions(poses=str(tmp_path / "cameras.json")))
    with pytest.raises(rr.ReconstructError, match="outputs"):
        rr.validate_inputs([img], rr.ReconstructOptions(outputs=("points",)))


def _fake_python(tmp_path, body: str):
    """An executable 'python' that answers the import probes and runs ``body`` for the model command."""
    script = tmp_path / "fakepython"
    script.write_text(f"#!{sys.executable}\nimport sys, json, time\nif sys.argv[1] == '-c':\n    sys.exit(0)\n{body}\n")
    script.chmod(0o755)
    return str(script)


def test_subprocess_relays_progress_and_outputs(tmp_path):
    py = _fake_python(
        tmp_path,
        "for i in range(3):\n    print(json.dumps({'stage': 's', 'progress': i / 2}), flush=True)\n"
        "print('noise')\nprint(json.dumps({'done': True, 'outputs': {'gaussians': 'g.ply'}}))",
    )
    seen = []
    out = rr.run_subprocess(
        py, ["/a.png"], tmp_path / "out", rr.ReconstructOptions(), progress=lambda s, f: seen.append(f)
    )
    assert out == {"gaussians": "g.ply"} and seen == [0.0, 0.5, 1.0]


def test_subprocess_failure_and_cancel(tmp_path):
    py = _fake_python(tmp_path, "print('Traceback: boom', file=sys.stderr); sys.exit(3)")
    with pytest.raises(rr.ReconstructError, match="exit code 3.*boom"):
        rr.run_subprocess(py, ["/a.png"], tmp_path / "o1", rr.ReconstructOptions())
    slow = _fake_python(
        tmp_path / ".." / tmp_path.name, "print(json.dumps({'stage': 's', 'progress': 0}), flush=True)\ntime.sleep(60)"
    )
    cancel = threading.Event()
    with pytest.raises(rr.ReconstructCancelled):
        rr.run_subprocess(
            slow,
            ["/a.png"],
            tmp_path / "o2",
            rr.ReconstructOptions(),
            progress=lambda s, f: cancel.set(),
            cancel=cancel,
        )


def test_external_python_missing_torch_is_reported(tmp_path):
    with pytest.raises(rr.ReconstructError, match="no external Python"):
        rr.check_external_python("")
    with pytest.raises(rr.ReconstructError, match="not found"):
        rr.check_external_python(str(tmp_path / "nothing"))
    script = tmp_path / "notorch"
    script.write_text(
        f"#!{sys.executable}\nimport sys\nprint(\"ModuleNotFoundError: No module named 'torch'\", file=sys.stderr)\nsys.exit(1)\n"
    )
    script.chmod(0o755)
    with pytest.raises(rr.ReconstructError, match="cannot import torch.*No module named 'torch'"):
        rr.check_external_python(str(script))


@pytest.mark.slow
def test_bundled_wheel_carries_only_what_blender_runs(tmp_path):
    """The extension's wheel: core, the add-on and the model's network, training data and reconstruction;
    no generator, evaluation, benches, demos, CLI, tests, checkpoints or the build script itself."""
    import importlib.util
    import zipfile
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "build_extension", Path(__file__).resolve().parents[2] / "addon" / "build_extension.py"
    )
    build_extension = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build_extension)
    names = zipfile.ZipFile(build_extension.build_wheel(tmp_path)).namelist()
    for must in (
        "polysense/core/frames.py",
        "polysense/addon/__init__.py",
        "polysense/addon/blender_manifest.toml",
        "polysense/model/network.py",
        "polysense/model/reconstruction/reconstruct.py",
    ):
        assert must in names, must
    parts = {n.split("/")[1] for n in names if n.startswith("polysense/")}
    assert parts == {"core", "addon", "model"}, parts
    assert not [n for n in names if "/evaluation/" in n or n.endswith(("build_extension.py", ".safetensors"))]
    assert not [n for n in names if n.endswith("entry_points.txt")]


def test_reconstruction_cameras_keep_only_the_placed_views(tmp_path):
    """A pose-free reconstruction's cameras.json lists placed_views; the importer brings in only those."""
    from polysense.addon.reconstruction_import import read_cameras_json
    from polysense.core import dataset_format
    from polysense.core.cameras import Camera

    cams = [Camera(np.diag([50.0, 50.0, 1.0]) + np.array([[0, 0, 32], [0, 0, 32], [0, 0, 0]]), np.eye(4), 64, 64)] * 3
    data = dataset_format.cameras_json(cams, {}, extra={"reference_view": 1, "placed_views": [1]})
    (tmp_path / "cameras.json").write_text(json.dumps(data))
    assert len(read_cameras_json(tmp_path / "cameras.json")) == 1
    del data["placed_views"]
    (tmp_path / "cameras.json").write_text(json.dumps(data))
    assert len(read_cameras_json(tmp_path / "cameras.json")) == 3
