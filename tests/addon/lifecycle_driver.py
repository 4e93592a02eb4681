"""The add-on's whole life, many times in one bpy process (invoked by test_addon_lifecycle.py).

``python lifecycle_driver.py ZIP CYCLES CHECKPOINT PLY IMAGE...`` with ``BLENDER_USER_RESOURCES`` set to a temp
dir. Each cycle: install the extension zip (enabled on install) -> import a 3DGS PLY (File > Import's operator)
-> Reconstruct (the panel's operator, through the external Python's model worker) -> delete what was imported
-> disable -> uninstall. Before the first cycle and after the last, it counts what an add-on can leave behind
and prints ``LIFECYCLE_JSON {before, after, per_cycle_s}``; it exits non-zero when anything differs.

Counted: bpy.app.handlers (every list), the add-on's function objects still alive anywhere (what atexit,
handlers, timers or threads would keep), classes in bpy.types named Polysense / POLYSENSE,
polysense properties on Scene / WindowManager / Object, File menu entries, model-worker processes, live threads,
open file descriptors, bl_ext.*.polysense modules, files and folders in the temp dir, Blender's temp dir and
the output folder (beyond the outputs themselves), and the blend data (objects, meshes, materials, node groups,
collections, cameras, images).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

assert os.environ.get("BLENDER_USER_RESOURCES"), "BLENDER_USER_RESOURCES must be set before bpy is imported"
import bpy  # noqa: E402

MODULE = "bl_ext.user_default.polysense"
OUTPUTS = {"gaussians.ply", "cameras.json", "mesh.ply", "mesh.glb", "report.json"}
_DATA_KINDS = ("objects", "meshes", "materials", "node_groups", "collections", "cameras", "images")


def worker_pids() -> list[int]:
    """Live model-worker processes whose parent is this process."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if (
                not entry.name.isdigit()
                or b"polysense.model.reconstruction.worker" not in (entry / "cmdline").read_bytes()
            ):
                continue
            fields = dict(ln.split(":", 1) for ln in (entry / "status").read_text().splitlines() if ":" in ln)
        except OSError:
            continue
        if int(fields["PPid"]) == os.getpid() and not fields["State"].strip().startswith("Z"):
            pids.append(int(entry.name))
    return pids


def _listing(folder: str | Path, keep=lambda name: True) -> list[str]:
    folder = Path(folder)
    return sorted(p.name for p in folder.iterdir() if keep(p.name)) if folder.is_dir() else []


def _live_addon_functions() -> int:
    import gc
    import types

    gc.collect()
    return sum(
        1
        for o in gc.get_objects()
        if isinstance(o, types.FunctionType)
        and (o.__module__ or "").startswith("bl_ext.")
        and "polysense" in o.__module__
    )


def snapshot(out_dir: Path) -> dict:
    handlers = {k: len(v) for k in dir(bpy.app.handlers) if isinstance(v := getattr(bpy.app.handlers, k), list)}
    menus = [f.__name__ for m in (bpy.types.TOPBAR_MT_file_import, bpy.types.TOPBAR_MT_file_export)
             for f in getattr(m.draw, "_draw_funcs", [])]  # fmt: skip
    props = sorted(f"{t.__name__}.{name}" for t in (bpy.types.Scene, bpy.types.WindowManager, bpy.types.Object)
                   for name in dir(t) if name.startswith("polysense"))  # fmt: skip
    return {
        "handlers": handlers,
        # atexit has no live count (_ncallbacks only grows: unregister empties a slot); instead every function object
        # from the add-on's modules still alive anywhere (atexit, handlers, timers, threads, caches all hold them)
        "live_addon_functions": _live_addon_functions(),
        "classes": sorted(n for n in dir(bpy.types) if n.upper().startswith("POLYSENSE") or "Polysense" in n),
        "properties": props,
        "menus": menus,
        "worker_processes": len(worker_pids()),
        "threads": threading.active_count(),
        "open_fds": len(os.listdir("/proc/self/fd")),
        "modules": sorted(m for m in sys.modules if m.startswith("bl_ext.") and "polysense" in m),
        # what the add-on names in the temp dir (tempfile prefixes polysense_, polysense_ext_), not the fuzz suite's
        "temp_files": _listing(tempfile.gettempdir(), lambda n: n.startswith(("polysense_", ".polysense"))),
        "blender_temp_files": _listing(bpy.app.tempdir) if bpy.app.tempdir else [],
        "output_extras": _listing(out_dir, lambda n: n not in OUTPUTS),
        "blend_data": {k: len(getattr(bpy.data, k)) for k in _DATA_KINDS},
    }


def _trace(step: str) -> None:  # POLYSENSE_LIFECYCLE_TRACE=1: counts after every step
    if os.environ.get("POLYSENSE_LIFECYCLE_TRACE"):
        print(f"STEP {step}: functions={_live_addon_functions()} threads={threading.active_count()}", flush=True)


def cycle(zip_path: str, checkpoint: str, ply: str, images: list[str], out_dir: Path, python: str) -> None:
    import addon_utils  # on the path once bpy is imported

    _trace("start")
    assert bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True) == {
        "FINISHED"
    }
    assert hasattr(bpy.types.Scene, "polysense"), "the add-on did not register"
    _trace("installed")
    before = {k: {i.session_uid for i in getattr(bpy.data, k)} for k in _DATA_KINDS}
    assert bpy.ops.polysense.import_gaussian_ply(filepath=ply) == {"FINISHED"}
    _trace("imported")
    s = bpy.context.scene.polysense
    s.images.clear()
    for p in images:
        s.images.add().filepath = p
    s.checkpoint, s.output_dir, s.out_mesh = checkpoint, str(out_dir), True
    prefs = bpy.context.preferences.addons[MODULE].preferences
    prefs.force_external, prefs.python_path, prefs.keep_model_loaded = True, python, True
    assert bpy.ops.polysense.reconstruct() == {"FINISHED"}
    assert len(worker_pids()) == 1, "no model worker served the reconstruction"
    _trace("reconstructed")
    created = [i for k in _DATA_KINDS for i in getattr(bpy.data, k) if i.session_uid not in before[k]]
    for coll in [c for c in created if isinstance(c, bpy.types.Collection)]:
        if coll.name in bpy.context.scene.collection.children:
            bpy.context.scene.collection.children.unlink(coll)
    bpy.data.batch_remove(created)
    bpy.data.orphans_purge(do_recursive=True)
    addon_utils.disable(MODULE)
    assert not worker_pids(), "the model worker outlived disable"
    _trace("disabled")
    assert bpy.ops.extensions.package_uninstall(repo_index=1, pkg_id="polysense") == {"FINISHED"}
    _trace("removed")


def main(zip_path: str, cycles: str, checkpoint: str, ply: str, *images: str) -> None:
    out_dir = Path(tempfile.mkdtemp(prefix="lifecycle_out_", dir=os.environ["BLENDER_USER_RESOURCES"]))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    before = snapshot(out_dir)
    times = []
    for _ in range(int(cycles)):
        t0 = time.perf_counter()
        cycle(zip_path, checkpoint, ply, list(images), out_dir, sys.executable)
        times.append(round(time.perf_counter() - t0, 2))
    time.sleep(0.5)  # let the last worker's reaper thread finish
    after = snapshot(out_dir)
    print(
        "LIFECYCLE_JSON " + json.dumps({"cycles": int(cycles), "before": before, "after": after, "per_cycle_s": times})
    )
    changed = {k: (before[k], after[k]) for k in before if before[k] != after[k]}
    assert not changed, f"left behind after {cycles} cycles: {changed}"


if __name__ == "__main__":
    main(*sys.argv[1:])
    print("LIFECYCLE_DONE", flush=True)
    os._exit(0)
