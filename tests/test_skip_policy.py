"""tests/conftest.py's skip policy: under POLYSENSE_REQUIRE_ALL=1 a skip fails, except the two it names."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SAMPLE = """
import pytest

def test_plain_skip():
    pytest.skip("optional thing missing")

def test_assets(real_assets_dir):
    pass

@pytest.mark.xfail(reason="known")
def test_xfail():
    assert False
"""


def _run(tmp_path: Path, require_all: bool) -> str:
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    (tmp_path / "test_sample.py").write_text(SAMPLE)
    env = {k: v for k, v in os.environ.items() if not k.startswith("POLYSENSE_")}
    if require_all:
        env["POLYSENSE_REQUIRE_ALL"] = "1"
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rA", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
    )
    return r.stdout


@pytest.mark.slow
def test_require_all_turns_a_skip_into_a_failure(tmp_path):
    out = _run(tmp_path, require_all=True)
    assert (
        "FAILED test_sample.py::test_plain_skip" in out and "forbids skips" in out and "optional thing missing" in out
    )
    assert "SKIPPED [1] test_sample.py" in out and "POLYSENSE_REAL_ASSETS not set" in out  # not expected: a skip
    assert "XFAIL" in out and "1 failed" in out


@pytest.mark.slow
def test_without_the_flag_skips_stay_skips(tmp_path):
    out = _run(tmp_path, require_all=False)
    assert "2 skipped, 1 xfailed" in out and "FAILED" not in out
