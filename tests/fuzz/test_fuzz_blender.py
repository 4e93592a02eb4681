"""The Blender fuzz cases (tests/fuzz/bpy_fuzz_driver.py: FBX sources, the add-on's 3DGS and reconstruction
imports), each mode in its own bpy process watched from here: a process whose resident memory passes
BPY_RSS_CAP_MB or that runs past its time limit is killed and the test fails, naming the case it was on
(the driver keeps it in ``current_case`` beside its work folder).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import require
from fuzz_support import PROFILE

pytestmark = [pytest.mark.blender, pytest.mark.slow]
DRIVER = Path(__file__).with_name("bpy_fuzz_driver.py")
#: Resident memory a bpy fuzz process may reach (Blender itself takes ~400 MiB).
BPY_RSS_CAP_MB = 2048
CASES = {"fbx": (40, 2500), "addon": (60, 4000)}


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, IndexError, ValueError):
        return 0.0


def run_driver(mode: str, cases: int, tmp_path: Path, timeout_s: float) -> dict:
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user"), "POLYSENSE_FUZZ_WORK": str(tmp_path)}
    log = tmp_path / f"{mode}.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, str(DRIVER), mode, str(cases)], stdout=out, stderr=subprocess.STDOUT, env=env
        )
        start, peak, why = time.monotonic(), 0.0, ""
        while proc.poll() is None:
            peak = max(peak, _rss_mb(proc.pid))
            if peak > BPY_RSS_CAP_MB:
                why = f"resident memory {peak:.0f} MiB passed the {BPY_RSS_CAP_MB} MiB cap"
            elif time.monotonic() - start > timeout_s:
                why = f"ran past {timeout_s:.0f} s"
            if why:
                proc.kill()
                proc.wait()
                break
            time.sleep(0.02)
    text = log.read_text(errors="replace")
    case = tmp_path / "current_case"
    assert not why, f"{mode}: {why} on case {case.read_text() if case.exists() else '?'}\n{text[-4000:]}"
    assert proc.returncode == 0, f"{mode}: driver exited {proc.returncode}\n{text[-6000:]}"
    line = next(ln for ln in text.splitlines() if ln.startswith("FUZZ_SUMMARY "))
    summary = json.loads(line.split(" ", 1)[1])
    summary["peak_rss_mb"] = round(peak)
    print(f"\n{mode}: {summary}")
    return summary


@pytest.mark.parametrize("mode", sorted(CASES))
def test_blender_fuzz(mode, tmp_path):
    require("bpy")
    quick, long = CASES[mode]
    cases = quick if PROFILE == "quick" else long
    summary = run_driver(mode, cases, tmp_path, timeout_s=90 + 3.0 * cases)
    assert summary["cases"] >= cases
