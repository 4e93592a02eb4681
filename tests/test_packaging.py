"""The distribution maps each top-level part folder (core/, generator/, model/, addon/, bench/, demo/, cli/) onto
polysense.<part>, both in the editable install and in a built wheel."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PARTS = ("core", "generator", "model", "addon", "bench", "demo", "cli")


def test_editable_install_maps_folders():
    import importlib

    for part in PARTS:
        module = importlib.import_module(f"polysense.{part}")
        assert Path(module.__file__).resolve().parent == REPO / part, part


def test_imports_have_no_heavy_side_effects():
    code = (
        "import sys, polysense.core.frames, polysense.generator.config, polysense.core.gaussian_ply, "
        "polysense.addon; bad = [m for m in ('bpy', 'mitsuba', 'pyrender', 'torch') if m in sys.modules]; "
        "print(bad); assert not bad, bad"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.slow
def test_wheel_contains_and_imports_the_packages(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(REPO),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    wheel = next(tmp_path.glob("polysense-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for must in (
        "polysense/core/frames.py",
        "polysense/model/network.py",
        "polysense/model/reconstruction/reconstruct.py",
        "polysense/addon/__init__.py",
        "polysense/addon/blender_manifest.toml",
    ):
        assert must in names, must
    assert not any(n.startswith(tuple(f"{p}/" for p in (*PARTS, "tests"))) for n in names)
    target = tmp_path / "site"
    r = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    code = "import polysense.core.frames as f, polysense.model.gaussians as g; print(f.__file__); print(g.__file__)"
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
    )
    assert r.returncode == 0, r.stderr
    for line in r.stdout.split():
        assert line.startswith(str(target)), line


def test_package_data_ships_every_checkpoint():
    """Every checkpoint in model/checkpoints/ (the default and the polarization option), weights and JSON, is
    matched by the package data the wheel includes."""
    import fnmatch
    import tomllib

    globs = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"][
        "polysense.model"
    ]
    files = sorted(p.relative_to(REPO / "model").as_posix() for p in (REPO / "model" / "checkpoints").iterdir())
    assert {"checkpoints/polysense_small_pol.safetensors", "checkpoints/polysense_small_pol.json"} <= set(files)
    assert [f for f in files if not any(fnmatch.fnmatch(f, g) for g in globs)] == []
