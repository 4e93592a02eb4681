"""Build the installable Blender extension zip: ``python addon/build_extension.py --out dist/``.

Steps: build the pure-Python polysense wheel (``pip wheel --no-deps`` from a staged copy of the project
holding only what Blender runs: ``polysense.core``, ``polysense.addon`` and the model's network, training
data helpers and reconstruction, without checkpoints; no generator, evaluation, benches, demos, CLI or
tests), stage ``addon/`` (without this build script) with the wheel under ``wheels/`` and a manifest listing it,
then run Blender's own extension builder (``blender_ext.py build``, found next to the installed ``bpy``
module). The checked-in ``addon/blender_manifest.toml`` is never edited; ``addon/wheels/`` (git-ignored)
receives a copy of the wheel so the source folder also works as a linked development extension.
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ADDON_DIR = Path(__file__).resolve().parent
PROJECT_DIR = ADDON_DIR.parent
#: The packages the bundled wheel carries: what the add-on imports in Blender (core), itself, and the model
#: for an in-process reconstruction when Blender's Python has torch (reconstruction imports training.data).
BUNDLED_PACKAGES = (
    "polysense.core",
    "polysense.addon",
    "polysense.model",
    "polysense.model.training",
    "polysense.model.reconstruction",
)
#: Project folders copied into the wheel build staging folder (checkpoints and build outputs stay out).
_BUNDLED_DIRS = ("core", "addon", "model")
_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "checkpoints", "wheels", "*.blend1", ".*")
#: Left out of the staged model/ (not run by Blender) and of the extension's own folder (a build tool).
_IGNORE_STAGED = shutil.ignore_patterns(
    "__pycache__", "*.pyc", "checkpoints", "wheels", "*.blend1", ".*", "evaluation", "build_extension.py"
)


def staged_pyproject(text: str) -> str:
    """The project's pyproject.toml for the bundled wheel: only :data:`BUNDLED_PACKAGES`, no console script."""
    package_dir = ", ".join(f'"polysense.{d}" = "{d}"' for d in _BUNDLED_DIRS)
    packages = "".join(f'    "{p}",\n' for p in BUNDLED_PACKAGES)
    text, n_dir = re.subn(r"(?m)^package-dir\s*=.*$", f"package-dir = {{ {package_dir} }}", text)
    text, n_pkg = re.subn(r"(?ms)^packages\s*=\s*\[.*?^\]", f"packages = [\n{packages}]", text)
    text, _ = re.subn(r"(?ms)^\[project\.scripts\]\n.*?(?=^\[)", "", text)
    if (n_dir, n_pkg) != (1, 1):
        raise RuntimeError(
            "build_extension: pyproject.toml must have one 'package-dir = {...}' and one 'packages = [...]'"
        )
    return text


def find_blender_ext_cli() -> Path:
    """Path of Blender's ``blender_ext.py`` inside the installed ``bpy`` module (not imported)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.origin:
        raise RuntimeError("build_extension: the bpy module is not installed, cannot find Blender's extension builder")
    bpy_root = Path(spec.origin).resolve().parent
    while bpy_root.name != "bpy" and bpy_root != bpy_root.parent:  # origin may be bpy/5.0/scripts/modules/bpy
        bpy_root = bpy_root.parent
    for root in (bpy_root, bpy_root.parent.parent.parent.parent):
        hits = sorted(root.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
        if hits:
            return hits[-1]
    raise RuntimeError(f"build_extension: no */scripts/addons_core/bl_pkg/cli/blender_ext.py under {bpy_root}")


def build_wheel(work_dir: Path) -> Path:
    """Build the pure-Python polysense wheel into ``work_dir/wheel`` and return its path."""
    src = work_dir / "src"
    src.mkdir(parents=True)
    for entry in _BUNDLED_DIRS:
        shutil.copytree(PROJECT_DIR / entry, src / entry, ignore=_IGNORE_STAGED)
    shutil.copy2(PROJECT_DIR / "README.md", src / "README.md")
    (src / "pyproject.toml").write_text(staged_pyproject((PROJECT_DIR / "pyproject.toml").read_text()))
    out = work_dir / "wheel"
    cmd = [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "-q", "-w", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"build_extension: pip wheel failed:\n{proc.stdout}\n{proc.stderr}")
    wheels = sorted(out.glob("polysense-*-py3-none-any.whl"))
    if len(wheels) != 1:
        raise RuntimeError(
            f"build_extension: expected one pure-Python polysense wheel, got {[w.name for w in out.iterdir()]}"
        )
    return wheels[0]


def stage_extension(stage: Path, wheel: Path) -> Path:
    """Copy ``addon/`` to ``stage`` with the wheel in ``wheels/`` and a manifest that lists it."""
    shutil.copytree(ADDON_DIR, stage, ignore=_IGNORE_STAGED)
    (stage / "wheels").mkdir()
    shutil.copy2(wheel, stage / "wheels" / wheel.name)
    manifest = (ADDON_DIR / "blender_manifest.toml").read_text()
    manifest, n = re.subn(r"(?m)^wheels\s*=.*$", f'wheels = ["./wheels/{wheel.name}"]', manifest)
    if n != 1:
        raise RuntimeError("build_extension: addon/blender_manifest.toml must have exactly one 'wheels = [...]' line")
    (stage / "blender_manifest.toml").write_text(manifest)
    return stage


def build(out_dir: str | Path, copy_wheel_to_source: bool = True) -> Path:
    """Build the extension zip into ``out_dir``; returns the zip path."""
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    cli = find_blender_ext_cli()
    with tempfile.TemporaryDirectory(prefix="polysense_ext_") as tmp:
        tmp = Path(tmp)
        wheel = build_wheel(tmp)
        if copy_wheel_to_source:
            (ADDON_DIR / "wheels").mkdir(exist_ok=True)
            for old in (ADDON_DIR / "wheels").glob("polysense-*.whl"):
                old.unlink()
            shutil.copy2(wheel, ADDON_DIR / "wheels" / wheel.name)
        stage = stage_extension(tmp / "polysense", wheel)
        before = set(out_dir.glob("*.zip"))
        cmd = [sys.executable, str(cli), "build", "--source-dir", str(stage), "--output-dir", str(out_dir)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"build_extension: blender_ext.py build failed:\n{proc.stdout}\n{proc.stderr}")
    zips = sorted(out_dir.glob("polysense-*.zip"), key=lambda p: p.stat().st_mtime)
    if not zips:
        raise RuntimeError(f"build_extension: the builder wrote no zip into {out_dir} (had {sorted(before)})")
    return zips[-1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="dist", help="output folder for the extension zip")
    parser.add_argument("--no-source-wheel", action="store_true", help="do not copy the wheel into addon/wheels/")
    args = parser.parse_args(argv)
    path = build(args.out, copy_wheel_to_source=not args.no_source_wheel)
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
