"""Shared fixtures and the skip policy.

``POLYSENSE_REQUIRE_ALL=1`` (set by .ci/run) turns every skip into a failure, so CI can never pass by skipping:
a missing optional dependency (:func:`require`), a ``skipif`` that fires, or a ``pytest.skip`` anywhere. Two
kinds of skip stay skips, because CI cannot provide them and says so:

* tests marked ``gpu``: they are skipped ("needs CUDA") where torch sees no CUDA device; CI has no GPU, so
  REQUIRE_ALL does not cover them (run them on a GPU machine without the flag to check them);
* real-world assets when they are not expected (``real_assets_dir``: POLYSENSE_REAL_ASSETS unset and
  POLYSENSE_REAL_ASSETS_EXPECTED not 1; .ci/run expects them when ../shared/assets exists).

Markers: ``blender`` / ``mitsuba`` / ``pyrender`` (the dependency, through :func:`require`), ``gpu``, and
``slow`` (more than a few seconds; ``pytest -m "not slow"`` / ``make test-quick`` is the quick loop,
``make test`` the full suite).
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import numpy as np
import pytest

REQUIRE_ALL = os.environ.get("POLYSENSE_REQUIRE_ALL", "") == "1"
#: Skip reasons REQUIRE_ALL lets through (see the module docstring).
NO_REAL_ASSETS = "POLYSENSE_REAL_ASSETS not set"
NO_CUDA = "needs CUDA (CI has no GPU; POLYSENSE_REQUIRE_ALL does not cover gpu tests)"


def _cuda_available() -> bool:
    try:
        import torch
    except Exception:
        return False
    return bool(torch.cuda.is_available())


def pytest_collection_modifyitems(config, items) -> None:
    """Tests marked ``gpu`` skip where there is no CUDA device (torch is imported only if there are any)."""
    gpu_items = [item for item in items if item.get_closest_marker("gpu")]
    if gpu_items and not _cuda_available():
        for item in gpu_items:
            item.add_marker(pytest.mark.skip(reason=NO_CUDA))


def _skip_allowed(item, report) -> bool:
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    if item.get_closest_marker("gpu") and NO_CUDA in reason:
        return True
    real_assets_expected = os.environ.get("POLYSENSE_REAL_ASSETS_EXPECTED", "") == "1"
    return NO_REAL_ASSETS in reason and not real_assets_expected


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Under REQUIRE_ALL a skip (other than those :func:`_skip_allowed` names) is reported as a failure."""
    outcome = yield
    report = outcome.get_result()
    if REQUIRE_ALL and report.skipped and not hasattr(report, "wasxfail") and not _skip_allowed(item, report):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.outcome = "failed"
        report.longrepr = f"skipped under POLYSENSE_REQUIRE_ALL=1, which forbids skips: {reason}"


def require(module: str):
    """Import ``module`` or skip (fail under POLYSENSE_REQUIRE_ALL) with the reason."""
    try:
        return importlib.import_module(module)
    except Exception as exc:  # ImportError, or a native library failing to load
        msg = f"{module} not importable: {exc}"
        if REQUIRE_ALL:
            pytest.fail(msg)
        pytest.skip(msg)


def normalized_asset(meshes_and_categories, uid: str = "obj"):
    """An ObjectAsset from (trimesh.Trimesh, material category) pairs, normalized together to the unit box."""
    from polysense.generator.asset import Material, ObjectAsset, Part, normalization_transform

    allv = np.concatenate([m.vertices for m, _ in meshes_and_categories])
    T = normalization_transform(allv.min(0), allv.max(0))
    parts = tuple(
        Part(np.asarray(m.vertices) @ T[:3, :3].T + T[:3, 3], np.asarray(m.faces, dtype=np.int64), Material(c))
        for m, c in meshes_and_categories
    )
    return ObjectAsset(uid=uid, source="procedural", parts=parts)


@pytest.fixture
def one_torch_thread():
    """Run torch on one thread for the test (model tests use it: steady on a shared 2-core machine)."""
    torch = require("torch")
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def real_assets_dir() -> Path:
    """Real-world meshes (GLB/OBJ/PLY/STL) from $POLYSENSE_REAL_ASSETS; skipped when unset."""
    path = os.environ.get("POLYSENSE_REAL_ASSETS", "")
    if not path or not Path(path).is_dir():
        if REQUIRE_ALL and os.environ.get("POLYSENSE_REAL_ASSETS_EXPECTED", "") == "1":
            pytest.fail("POLYSENSE_REAL_ASSETS is not a folder")
        pytest.skip(NO_REAL_ASSETS)
    return Path(path)
