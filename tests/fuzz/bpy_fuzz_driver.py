"""The fuzz cases that need Blender, run inside one bpy process (invoked by test_fuzz_blender.py).

``python bpy_fuzz_driver.py MODE CASES`` with MODE one of

* ``fbx``: generator.sources.load_file_asset on mutated FBX files (seed: a two-material box exported by
  Blender's own FBX exporter), held to the same contract and result checks as the other mesh sources;
* ``addon``: the add-on's 3DGS import (ply_operators.import_gaussian_ply, what File > Import runs) on the PLY
  cases of test_fuzz_gaussian_ply.py, and the add-on's reconstruction import (import_reconstruction) on an
  output folder whose gaussians.ply, cameras.json or mesh.ply is mutated. Either it imports, or it raises
  InputError naming the file and the blend data (objects, meshes, cameras, collections, materials, node
  groups, images) are exactly as before.

Blender is a separate process so that a crash inside its C importers cannot take the test session down.
Prints ``FUZZ_SUMMARY {json}`` (cases, outcomes) at the end; a broken contract exits non-zero with
Hypothesis's minimal failing case.
"""

from __future__ import annotations

import collections
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import bpy  # noqa: E402
from fuzz_support import (  # noqa: E402
    NAME_KINDS,
    ContractViolation,
    fresh_folder,
    fuzz_settings,
    json_text,
    mutated_bytes,
    odd_name,
    remove_scratch,
    run_reader,
    scratch_dir,
)
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from polysense.core.errors import InputError  # noqa: E402

ROOT = Path(os.environ.get("POLYSENSE_FUZZ_WORK") or scratch_dir("bpy"))
WORK = ROOT / "work"


def remember(folder: Path) -> None:
    """Name the case about to run (the watcher reports it if this process is killed; its files stay)."""
    (ROOT / "current_case").write_text(ascii(f"{folder} ({sorted(p.name for p in folder.iterdir())})"))
    if os.environ.get("POLYSENSE_FUZZ_TRACE"):
        with open("/proc/self/statm") as f:
            rss = int(f.read().split()[1]) * 4096 >> 20
        print(f"CASE rss={rss} MiB {sorted((p.name, p.stat().st_size) for p in folder.iterdir())}", flush=True)


OUTCOMES: collections.Counter = collections.Counter()
_DATA_KINDS = ("objects", "meshes", "cameras", "collections", "materials", "node_groups", "images")


def blend_data() -> dict:
    counts = {k: sorted(i.name for i in getattr(bpy.data, k)) for k in _DATA_KINDS}
    counts["scene_objects"] = sorted(o.name for o in bpy.context.scene.objects)
    return counts


def clear_scene() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)


def outcome(result) -> None:
    OUTCOMES["result" if result is not None else "InputError"] += 1


# --- FBX -------------------------------------------------------------------------------------------------


def fbx_seed() -> bytes:
    clear_scene()
    bpy.ops.mesh.primitive_cube_add(size=1.0)
    ob = bpy.context.active_object
    for name, rgb in (("red", (0.9, 0.1, 0.1, 1)), ("blue", (0.1, 0.1, 0.9, 1))):
        mat = bpy.data.materials.new(name)
        mat.diffuse_color = rgb
        ob.data.materials.append(mat)
    ob.data.polygons[0].material_index = 1
    WORK.mkdir(parents=True, exist_ok=True)
    path = WORK / "seed.fbx"
    bpy.ops.export_scene.fbx(filepath=str(path), use_selection=False)
    return path.read_bytes()


def run_fbx(cases: int) -> None:
    from test_fuzz_meshes import validate

    from polysense.generator.sources import load_file_asset

    seed = fbx_seed()

    @fuzz_settings(quick=cases, long=cases)
    @given(data=mutated_bytes(seed, hot=600, max_ops=4), name_kind=NAME_KINDS)
    def case(data, name_kind):
        folder = fresh_folder(WORK / "fbx", "case")
        path = folder / odd_name("mesh", ".fbx", name_kind)
        path.write_bytes(data)
        remember(folder)
        outcome(run_reader(lambda: load_file_asset(path), [path], validate, valid_input=data == seed))

    case()


# --- the add-on ----------------------------------------------------------------------------------------


def _unchanged_on_error(read, names, before_check=None):
    """run_reader, plus: after an InputError the blend data equal what they were before."""
    before = blend_data()
    try:
        result = run_reader(read, names)
    except BaseException:
        raise
    if result is None and blend_data() != before:
        raise ContractViolation(f"the blend data changed although the import failed: {before} -> {blend_data()}")
    return result


def _remove(objects) -> None:
    meshes = [o.data for o in objects if o.type == "MESH"]
    bpy.data.batch_remove(list(objects) + meshes)


def run_addon(cases: int) -> None:
    from fuzz_seeds import camera_docs, gaussian_ply, mesh_files
    from test_fuzz_gaussian_ply import ply_files
    from test_fuzz_meshes import _ply_edit

    from polysense.addon import ply_operators, reconstruction_import
    from polysense.core import gaussian_ply as gp

    clear_scene()

    @fuzz_settings(quick=cases, long=cases)
    @given(case=ply_files(), name_kind=NAME_KINDS)
    def import_ply(case, name_kind):
        data, seed = case
        path = write(WORK / "ply", odd_name("gaussians", ".ply", name_kind), data)
        before = {o.session_uid for o in bpy.data.objects}
        obj = _unchanged_on_error(lambda: ply_operators.import_gaussian_ply(bpy.context, str(path)), [path])
        outcome(obj)
        if obj is None:
            if data == seed:
                raise ContractViolation("a valid PLY was refused")
            return
        if len(obj.data.vertices) != len(gp.read_gaussian_ply(path)):
            raise ContractViolation("the imported object holds another number of Gaussians than the file")
        _remove([o for o in bpy.data.objects if o.session_uid not in before])

    def write(folder: Path, name: str, data: bytes) -> Path:
        folder = fresh_folder(folder, "case")
        path = folder / name
        path.write_bytes(data)
        remember(folder)
        return path

    cams, _ = camera_docs()
    seeds = {"gaussians.ply": gaussian_ply(1), "cameras.json": json.dumps(cams, indent=1).encode(),
             "mesh.ply": mesh_files()["mesh.ply"]}  # fmt: skip

    @st.composite
    def output_folders(draw):
        files = dict(seeds)
        name = draw(st.sampled_from(sorted(files)))
        if name == "cameras.json":
            files[name] = draw(json_text(cams))
        elif name == "gaussians.ply":
            files[name] = draw(ply_files())[0]
        else:  # Blender's own PLY importer: header counts edited (it aborts on what std::stoi throws), then bytes
            if draw(st.booleans()):
                files[name] = _ply_edit(draw, files[name])
            files[name] = draw(mutated_bytes(files[name], hot=300, max_ops=3))
        if draw(st.integers(0, 5)) == 0:
            del files[name]
        return files

    @fuzz_settings(quick=max(1, cases // 2), long=max(1, cases // 2))
    @given(files=output_folders(), name_kind=NAME_KINDS)
    def import_folder(files, name_kind):
        folder = fresh_folder(WORK / "out", odd_name("reconstruction", "", name_kind))
        for name, data in files.items():
            (folder / name).write_bytes(data)
        remember(folder)
        before = {c.session_uid for c in bpy.data.collections}
        coll = _unchanged_on_error(lambda: reconstruction_import.import_reconstruction(bpy.context, folder), [folder])
        outcome(coll)
        if coll is None and files == seeds:
            raise ContractViolation("a valid reconstruction folder was refused")
        if coll is not None:
            new = [c for c in bpy.data.collections if c.session_uid not in before]
            objs = [o for c in new for o in c.objects]
            for c in new:
                bpy.context.scene.collection.children.unlink(c)
            _remove(objs)
            bpy.data.batch_remove(new)
            bpy.data.orphans_purge(do_recursive=True)

    import_ply()
    import_folder()


def run_regressions(_: int) -> None:
    """The add-on failures the fuzzing found, each with its minimal input (test_regressions.py runs this)."""
    from fuzz_seeds import camera_docs, gaussian_ply, mesh_files

    from polysense.addon import ply_operators, reconstruction_import
    from polysense.core import gaussian_ply as gp

    clear_scene()
    folder = fresh_folder(WORK / "regressions", "case")
    seed = gaussian_ply()
    empty = seed.replace(b"element vertex 6", b"element vertex 0").split(b"end_header\n")[0] + b"end_header\n"
    (folder / "empty.ply").write_bytes(empty)
    obj = ply_operators.import_gaussian_ply(bpy.context, str(folder / "empty.ply"))
    assert len(obj.data.vertices) == 0
    assert len(gp.read_gaussian_ply(ply_operators.export_gaussian_ply(obj, str(folder / "empty_out.ply")))) == 0
    odd = folder / os.fsdecode(b"caf\xe9.ply")
    odd.write_bytes(seed)
    assert ply_operators.import_gaussian_ply(bpy.context, str(odd)).name.startswith("caf\ufffd")
    out = folder / "reconstruction"
    out.mkdir()
    (out / "gaussians.ply").write_bytes(seed)
    (out / "cameras.json").write_text(json.dumps(camera_docs()[0]))
    good = mesh_files()["mesh.ply"]
    body = good.index(b"end_header\n") + len(b"end_header\n")
    bad_face = good[: body + 42 * 12] + b"\x00" + good[body + 42 * 12 + 1 :]  # the first face has 0 corners
    cases = {  # mesh.ply -> what the InputError says
        bad_face: "mesh.ply: Blender's PLY importer failed",  # its RuntimeError escaped
        good[: good.index(b"end_header") + 30]: "(at least 584 bytes) but 19 bytes follow it",
        good[:40]: "PLY header has no 'end_header' line",
        good.replace(b"element vertex 42", b"element \nex 42"): "bad element line",  # std::stoi: Blender aborted
        good.replace(b"element face 80", b"element face 2147483648"): "an element count of 2^31",  # std::out_of_range
        good.replace(b"binary_little_endian 1.0", b"binary_little_endian x"): "bad format line",
        good.replace(b"element face 80", b"element face 10000000"): "declares 42 vertex, 10000000 face",  # 5 GiB
    }
    for data, message in cases.items():
        (out / "mesh.ply").write_bytes(data)
        before = blend_data()
        try:
            reconstruction_import.import_reconstruction(bpy.context, out)
            raise AssertionError(f"a corrupt mesh.ply was imported ({message})")
        except InputError as exc:
            assert message in str(exc), exc
        assert blend_data() == before, "the blend data changed although the import failed"
    odd_out = folder / os.fsdecode(b"reconstruction-caf\xe9")  # a valid folder under a non-UTF-8 name was refused
    odd_out.mkdir()
    (odd_out / "gaussians.ply").write_bytes(seed)
    (odd_out / "cameras.json").write_text(json.dumps(camera_docs()[0]))
    (odd_out / "mesh.ply").write_bytes(good)
    coll = reconstruction_import.import_reconstruction(bpy.context, odd_out)
    assert any(o.type == "MESH" and o.name.startswith("Mesh") for o in coll.objects), list(coll.objects)
    print("REGRESSIONS_OK")


if __name__ == "__main__":
    mode, n = sys.argv[1], int(sys.argv[2])
    {"fbx": run_fbx, "addon": run_addon, "regressions": run_regressions}[mode](n)
    print("FUZZ_SUMMARY " + json.dumps({"mode": mode, "cases": sum(OUTCOMES.values()), **OUTCOMES}))
    sys.stdout.flush()
    remove_scratch()
    os._exit(0)  # skip bpy's atexit teardown (slow, and irrelevant here)
