"""No half-written output: the writers of polysense's output files, killed (SIGKILL) at a random moment
while they rewrite a file over and over, leave the target either absent or byte-equal to one complete version.

Writers: core.gaussian_ply.write_gaussian_ply (gaussians.ply), core.exr_io.write_exr (depth / normal EXR),
core.dataset_format.write_json_atomic (cameras.json, report.json, meta.json). A kill can leave the temporary
``.partial`` sibling behind (nothing can remove it), never a torn target.
"""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from fuzz_support import fuzz_settings, scratch_dir
from hypothesis import event, given
from hypothesis import strategies as st

pytestmark = pytest.mark.slow  # the quick form is a few seconds to a minute: make test runs it, test-quick not
WORK = scratch_dir("writers")

CHILD = r"""
import sys, numpy as np
from pathlib import Path
kind, out = sys.argv[1], Path(sys.argv[2])

def write(path, version):
    rng = np.random.default_rng(version)
    if kind == "ply":
        from polysense.core.gaussian_ply import write_gaussian_ply
        n = 100_000
        q = rng.normal(size=(n, 4))
        write_gaussian_ply(path, rng.normal(size=(n, 3)), np.full((n, 3), 0.01), q / np.linalg.norm(q, axis=1, keepdims=True),
                           np.full(n, 0.5), rng.uniform(size=(n, 3)))
    elif kind == "exr":
        from polysense.core.exr_io import write_exr
        write_exr(path, {c: rng.uniform(size=(512, 512)).astype(np.float32) for c in "RGB"})
    else:
        from polysense.core.dataset_format import write_json_atomic
        write_json_atomic(path, {"version": version, "values": rng.uniform(size=200_000).tolist()})

write(out / "ref_0", 0)
write(out / "ref_1", 1)
print("READY", flush=True)
k = 0
while True:
    write(out / "target", k % 2)
    k += 1
"""


@fuzz_settings(quick=12, long=300)
@given(kind=st.sampled_from(("ply", "exr", "json")), delay_ms=st.integers(0, 400))
def test_killed_writer_leaves_no_torn_file(kind, delay_ms):
    import shutil

    folder = WORK / kind
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    proc = subprocess.Popen([sys.executable, "-c", CHILD, kind, str(folder)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "READY"
        time.sleep(delay_ms / 1000)
    finally:
        proc.kill()
        proc.wait()
    target = folder / "target"
    if not target.exists():
        event("killed before the first rename")
        return
    data = target.read_bytes()
    refs = [(folder / f"ref_{v}").read_bytes() for v in (0, 1)]
    assert data in refs, f"{kind}: {target} holds {len(data)} bytes that are neither complete version"
    event(f"{kind}: a complete version" + (" (a .partial left behind)" if any(folder.glob("*.partial")) else ""))
