"""Runs one add-on check inside a fresh bpy process (invoked by test_addon_blender.py).

``python blender_driver.py CHECK ZIP [ARGS...]`` with ``BLENDER_USER_RESOURCES`` set to a temp dir by the
caller (before bpy is imported here). Installs and enables the built extension zip through Blender's
extension API, then runs ``check_<CHECK>``; a failed assertion exits non-zero with the traceback.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
from pathlib import Path

assert os.environ.get("BLENDER_USER_RESOURCES"), "BLENDER_USER_RESOURCES must be set before bpy is imported"
import bpy  # noqa: E402
import numpy as np  # noqa: E402

MODULE = "bl_ext.user_default.polysense"
_DATA_KINDS = ("objects", "meshes", "cameras", "collections", "materials", "node_groups", "images")


def install(zip_path: str):
    result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    assert result == {"FINISHED"}, result
    mod = importlib.import_module(MODULE)
    assert hasattr(bpy.types.Scene, "polysense"), "add-on not registered"
    gp = importlib.import_module("polysense.core.gaussian_ply")
    assert "extensions" in gp.__file__, f"polysense must come from the bundled wheel, got {gp.__file__}"
    return mod


def data_counts() -> dict:
    counts = {k: sorted(i.name for i in getattr(bpy.data, k)) for k in _DATA_KINDS}
    counts["scene_objects"] = sorted(o.name for o in bpy.context.scene.objects)
    return counts


def bits(a):
    a = np.ascontiguousarray(a)
    return a.view(f"u{a.dtype.itemsize}")


def attr(mesh, name, width=1, key="value", dtype=np.float32):
    n = len(mesh.vertices)
    buf = np.empty(n * width, dtype)
    mesh.attributes[name].data.foreach_get(key, buf)
    return buf.reshape(n, width) if width > 1 else buf


# --- checks ---------------------------------------------------------------------------------------


def check_import_export(zip_path, ply_path, out_path, degree):
    import plyfile

    install(zip_path)
    from polysense.core import frames  # after install: polysense.core must come from the bundled wheel

    assert bpy.ops.polysense.import_gaussian_ply(filepath=ply_path) == {"FINISHED"}
    obj = bpy.context.active_object
    mesh = obj.data
    ref = plyfile.PlyData.read(ply_path)["vertex"].data
    n = len(ref)
    assert len(mesh.vertices) == n
    np.testing.assert_allclose(np.asarray(obj.matrix_world), frames.BLENDER_FROM_CAM_CV, atol=1e-6)
    pos = attr(mesh, "position", 3, "vector")
    np.testing.assert_array_equal(pos, np.stack([ref["x"], ref["y"], ref["z"]], 1))
    n_rest = sum(1 for nm in ref.dtype.names if nm.startswith("f_rest_"))
    assert n_rest == {0: 0, 3: 45}[int(degree)]
    for nm in ref.dtype.names:  # raw fields, bit-exact
        if nm in "xyz":
            continue
        if ref.dtype[nm].kind == "f" and ref.dtype[nm].itemsize == 4:
            np.testing.assert_array_equal(bits(attr(mesh, nm)), bits(ref[nm]), err_msg=nm)
    # activated display attributes
    op = 1 / (1 + np.exp(-ref["opacity"].astype(np.float64)))
    np.testing.assert_allclose(attr(mesh, "gs_opacity"), op, rtol=1e-5)
    sc = np.exp(np.stack([ref[f"scale_{i}"] for i in range(3)], 1).astype(np.float64))
    np.testing.assert_allclose(attr(mesh, "gs_scale", 3, "vector"), sc, rtol=1e-5)
    q = np.stack([ref[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(attr(mesh, "gs_rotation", 4), q, atol=1e-6)
    rgb = np.clip(0.5 + 0.28209479177387814 * np.stack([ref[f"f_dc_{i}"] for i in range(3)], 1), 0, 1)
    rgba = attr(mesh, "gs_color", 4, "color")
    np.testing.assert_allclose(rgba[:, :3], rgb, atol=1e-6)
    np.testing.assert_allclose(rgba[:, 3], op, rtol=1e-5)
    # display: ellipsoid instances, one per Gaussian
    dg = bpy.context.evaluated_depsgraph_get()
    inst = sum(1 for i in dg.object_instances if i.is_instance and i.parent and i.parent.original == obj)
    assert inst == n, (inst, n)
    # export back, bit-exact
    assert bpy.ops.polysense.export_gaussian_ply(filepath=out_path) == {"FINISHED"}
    back = plyfile.PlyData.read(out_path)["vertex"].data
    assert back.dtype.names == ref.dtype.names
    for nm in ref.dtype.names:
        assert back.dtype[nm].str[1:] == ref.dtype[nm].str[1:], nm
        np.testing.assert_array_equal(bits(back[nm]), bits(ref[nm]), err_msg=nm)
    # light point mode evaluates to a point cloud of N points
    assert bpy.ops.polysense.gaussian_display(points_only=True) == {"FINISHED"}
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    clouds = [i.object for i in dg.object_instances if i.object.original == obj and i.object.type == "POINTCLOUD"]
    assert ev.type == "POINTCLOUD" or clouds, "point mode did not produce a point cloud"
    pc = ev.data if ev.type == "POINTCLOUD" else clouds[0].data
    assert len(pc.points) == n


def check_native_import_exports(zip_path, ply_path, out_path):
    """An object from Blender's own wm.ply_import exports the same values (attribute naming contract)."""
    import plyfile

    install(zip_path)
    assert bpy.ops.wm.ply_import(filepath=ply_path) == {"FINISHED"}
    assert bpy.ops.polysense.export_gaussian_ply(filepath=out_path) == {"FINISHED"}
    ref = plyfile.PlyData.read(ply_path)["vertex"].data
    back = plyfile.PlyData.read(out_path)["vertex"].data
    for nm in ref.dtype.names:
        if nm not in ("nx", "ny", "nz"):  # native import turns normals into mesh normals
            np.testing.assert_array_equal(bits(back[nm]), bits(ref[nm]), err_msg=nm)


def check_rejects(zip_path, *paths_and_messages):
    install(zip_path)
    bpy.ops.mesh.primitive_cube_add()
    before = data_counts()
    pairs = list(zip(paths_and_messages[::2], paths_and_messages[1::2]))
    for path, expected in pairs:
        try:
            bpy.ops.polysense.import_gaussian_ply(filepath=path)
        except RuntimeError as exc:
            msg = str(exc)
            assert expected in msg and os.path.basename(path) in msg, f"{path}: unexpected message {msg!r}"
        else:
            raise AssertionError(f"{path}: import did not fail")
        assert data_counts() == before, f"{path}: the scene changed"
    print("REJECT_OK", len(pairs))


def check_register_cycle(zip_path):
    import addon_utils

    def snapshot():
        classes = sorted(n for n in dir(bpy.types) if n.upper().startswith("POLYSENSE") or "Polysense" in n)
        handlers = {k: len(getattr(bpy.app.handlers, k)) for k in dir(bpy.app.handlers)
                    if isinstance(getattr(bpy.app.handlers, k), list)}  # fmt: skip
        menus = [f.__name__ for m in (bpy.types.TOPBAR_MT_file_import, bpy.types.TOPBAR_MT_file_export)
                 for f in getattr(m.draw, "_draw_funcs", [])]  # fmt: skip
        ops = [n for n in dir(bpy.ops.polysense)]
        props = [hasattr(bpy.types.Scene, "polysense"), hasattr(bpy.types.WindowManager, "polysense_job")]
        return classes, handlers, menus, ops, props

    install(zip_path)
    on = snapshot()
    assert on[0] and any("polysense" in m or m.startswith("_menu") for m in on[2]) and all(on[4]), on
    addon_utils.disable(MODULE)
    off = snapshot()
    assert off[0] == [], f"classes left: {off[0]}"
    assert not any(off[4]), "properties left"
    assert not any(m in ("_menu_import", "_menu_export") for m in off[2]), f"menu entries left: {off[2]}"
    assert not hasattr(bpy.types, "POLYSENSE_OT_reconstruct")
    for _ in range(2):
        addon_utils.enable(MODULE, default_set=True)
        assert snapshot() == on, "re-register differs"
        addon_utils.disable(MODULE)
        assert snapshot() == off, "second unregister differs"
    assert not bpy.app.timers.is_registered(lambda: None)


def check_render(zip_path, ply_path, png_path):
    """Tiny Cycles render of imported Gaussians; returns (via stdout JSON) the alpha image and expected mask."""
    from mathutils import Matrix

    install(zip_path)
    scene = bpy.context.scene
    for o in list(scene.objects):
        bpy.data.objects.remove(o)
    assert bpy.ops.polysense.import_gaussian_ply(filepath=ply_path, axes="NONE", display_mode="ELLIPSOIDS") == {
        "FINISHED"
    }
    obj = bpy.context.active_object
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    scene.collection.objects.link(cam)
    cam.data.lens, cam.data.sensor_width, cam.data.sensor_fit = 50.0, 36.0, "HORIZONTAL"
    cam.matrix_world = Matrix(((1, 0, 0, 0), (0, 0, -1, -3), (0, 1, 0, 0), (0, 0, 0, 1)))  # at -3Y looking +Y
    scene.camera = cam
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 4
    scene.cycles.use_denoising = False
    scene.cycles.transparent_max_bounces = 64
    scene.render.resolution_x = scene.render.resolution_y = 40
    scene.render.film_transparent = True
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    scene.render.filepath = png_path
    bpy.ops.render.render(write_still=True)
    from bpy_extras.object_utils import world_to_camera_view

    mesh = obj.data
    pos = attr(mesh, "position", 3, "vector")
    uv = np.array([tuple(world_to_camera_view(scene, cam, obj.matrix_world @ __import__("mathutils").Vector(p)))[:2]
                   for p in pos[:: max(1, len(pos) // 2000)]])  # fmt: skip
    print("UV_JSON", json.dumps(uv.tolist()))


def check_reconstruction_import(zip_path, out_dir, bad_dir):
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    install(zip_path)
    from polysense.core import frames  # after install (see check_import_export)

    mod = importlib.import_module(MODULE + ".reconstruction_import")
    before = data_counts()
    try:
        mod.import_reconstruction(bpy.context, bad_dir)
    except ValueError as exc:
        assert "cameras.json" in str(exc), exc
    else:
        raise AssertionError("bad cameras.json accepted")
    assert data_counts() == before, "failed import left data behind"
    coll = mod.import_reconstruction(bpy.context, out_dir)
    assert coll.name in bpy.context.scene.collection.children
    objs = {o.name: o for o in coll.objects}
    gauss, mesh = objs["Gaussians"], objs["Mesh"]
    cams = [o for o in coll.objects if o.type == "CAMERA"]
    views = json.loads(Path(out_dir, "cameras.json").read_text())["views"]
    assert len(cams) == len(views) == 3
    assert len(mesh.data.color_attributes) >= 1, "mesh lost its vertex colours"
    cols = np.empty(4 * len(mesh.data.vertices), np.float32)
    ca = mesh.data.color_attributes[0]
    assert ca.domain == "POINT"
    ca.data.foreach_get("color", cols)
    assert cols.reshape(-1, 4)[:, 0].std() > 0.05, "vertex colours are flat"
    bpy.context.view_layer.update()
    pts = attr(gauss.data, "position", 3, "vector")[:50]
    np.testing.assert_allclose(np.asarray(gauss.matrix_world), frames.BLENDER_FROM_CAM_CV, atol=1e-6)
    scene = bpy.context.scene
    for cam, v in zip(sorted(cams, key=lambda c: c.name), views):
        K, world_from_cam, W, H = np.array(v["K"]), np.array(v["world_from_cam"]), v["width"], v["height"]
        assert cam.data.sensor_fit == "HORIZONTAL"
        np.testing.assert_allclose(cam.data.lens, K[0, 0] / W * cam.data.sensor_width, rtol=1e-6)
        np.testing.assert_allclose([cam.data.shift_x, cam.data.shift_y], [(W / 2 - K[0, 2]) / W, (K[1, 2] - H / 2) / W],
                                   atol=1e-7)  # fmt: skip
        expected = frames.BLENDER_FROM_CAM_CV @ frames.world_from_cam_cv_to_gl(world_from_cam)
        np.testing.assert_allclose(np.asarray(cam.matrix_world), expected, atol=1e-5)
        scene.render.resolution_x, scene.render.resolution_y = W, H
        cam_from_world = frames.invert_rigid(world_from_cam)
        p_cam = pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        uv_K = frames.project_points_cv(p_cam, K)
        uv_bl = np.array([tuple(world_to_camera_view(scene, cam, gauss.matrix_world @ Vector(p)))[:2] for p in pts])
        uv_bl_px = np.stack([uv_bl[:, 0] * W, (1 - uv_bl[:, 1]) * H], 1)
        np.testing.assert_allclose(uv_bl_px, uv_K, atol=1e-3)
    print("RECON_IMPORT_OK")


def check_reconstruct_failures(zip_path, image_path, no_torch_python):
    install(zip_path)
    scene = bpy.context.scene
    s = scene.polysense
    before = data_counts()

    def expect(fragment):
        try:
            bpy.ops.polysense.reconstruct()
        except RuntimeError as exc:
            assert fragment in str(exc), f"expected {fragment!r} in {exc}"
        else:
            raise AssertionError(f"reconstruct did not fail ({fragment})")
        assert data_counts() == before, f"scene changed after failure ({fragment})"

    expect("no input images")
    s.images.add().filepath = "/nonexistent/view.png"
    expect("image not found")
    s.images.clear()
    s.images.add().filepath = image_path
    s.checkpoint = "/nonexistent/weights.safetensors"
    expect("checkpoint not found")
    s.checkpoint = ""
    prefs = bpy.context.preferences.addons[MODULE].preferences
    prefs.force_external, prefs.python_path = True, ""
    expect("no external Python")
    prefs.python_path = no_torch_python
    expect("cannot import torch")
    print("FAILURES_OK")


def check_reconstruct_e2e(zip_path, out_root, checkpoint, external_python, *images):
    """The Reconstruct operator end to end: in Blender's Python, then through the external Python, then in
    Blender's Python with the render script's camera poses (transforms.json beside the images)."""
    install(zip_path)
    scene = bpy.context.scene
    s = scene.polysense
    for p in images:
        s.images.add().filepath = p
    s.checkpoint = checkpoint
    s.max_gaussians = 20000
    prefs = bpy.context.preferences.addons[MODULE].preferences
    stats = []
    for mode in ("in_process", "external", "in_process_known_poses"):
        s.output_dir = os.path.join(out_root, mode)
        s.poses_file = os.path.join(os.path.dirname(images[0]), "transforms.json") if "known_poses" in mode else ""
        prefs.force_external = mode == "external"
        prefs.python_path = external_python if mode == "external" else ""
        names_before = {c.name for c in scene.collection.children}
        result = bpy.ops.polysense.reconstruct("INVOKE_DEFAULT")  # in the bpy module this runs execute()
        assert result == {"FINISHED"}, result
        (coll,) = [c for c in scene.collection.children if c.name not in names_before]
        objs = list(coll.objects)
        gauss = next(o for o in objs if o.name.startswith("Gaussians"))
        cams = [o for o in objs if o.type == "CAMERA"]
        meshes = [o for o in objs if o.type == "MESH" and o.name.startswith("Mesh")]
        n = len(gauss.data.vertices)
        assert 100 <= n <= 20000, n
        # known poses place every view; pose-free only the reference view (cameras.json placed_views)
        assert len(cams) == (len(images) if "known_poses" in mode else 1), (mode, len(cams), len(images))
        if meshes:
            assert len(meshes[0].data.polygons) > 10 and len(meshes[0].data.color_attributes) >= 1
        mesh_expected = os.path.isfile(os.path.join(s.output_dir, "mesh.ply"))
        assert bool(meshes) == mesh_expected
        pos = attr(gauss.data, "position", 3, "vector")
        assert np.all(np.isfinite(pos))
        extent = np.percentile(pos, 95, axis=0) - np.percentile(pos, 5, axis=0)
        with open(os.path.join(s.output_dir, "cameras.json")) as f:
            ref = json.load(f)["reference_view"]  # the output frame's camera (0 with known poses)
        assert ref == 0 or "known_poses" not in mode, ref
        (cam_ref,) = [o for o in cams if o["polysense_view"] == ref]  # cameras keep their input index
        cam0 = np.asarray(cam_ref.matrix_basis)[:3, 3]
        dist = np.linalg.norm(np.median(pos, 0) - cam0)
        assert np.abs(cam0).max() < 1e-5, f"the reference camera should sit at the reconstruction origin, got {cam0}"
        assert 1e-3 < extent.max() < 100 and 1e-3 < dist < 100, (extent, dist)
        with open(os.path.join(s.output_dir, "report.json")) as f:
            report = json.load(f)
        methods = {a["method"] for a in report["alignment"][1:]}
        assert (methods == {"given"}) == ("known_poses" in mode), methods
        stats.append({"mode": mode, "gaussians": n, "faces": len(meshes[0].data.polygons) if meshes else 0,
                      "cameras": len(cams)})  # fmt: skip
    print("E2E_JSON", json.dumps(stats))


def _worker_pids() -> list[int]:
    """Live model-worker processes started by this (Blender) process."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            cmdline = (entry / "cmdline").read_bytes() if entry.name.isdigit() else b""
            status = (entry / "status").read_text() if b"polysense.model.reconstruction.worker" in cmdline else ""
        except OSError:
            continue
        fields = dict(ln.split(":", 1) for ln in status.splitlines() if ":" in ln)
        if fields and int(fields["PPid"]) == os.getpid() and not fields["State"].strip().startswith("Z"):
            pids.append(int(entry.name))
    return pids


def check_worker_lifecycle(zip_path, out_root, checkpoint, external_python, *images):
    """Two clicks through the external Python share one model worker; disabling the add-on stops it;
    re-enabled, none runs until the next click, and the one that click starts is left for quit (atexit)."""
    import addon_utils

    install(zip_path)
    s = bpy.context.scene.polysense
    for p in images:
        s.images.add().filepath = p
    s.checkpoint, s.out_mesh = checkpoint, False
    prefs = bpy.context.preferences.addons[MODULE].preferences
    prefs.force_external, prefs.python_path, prefs.keep_model_loaded = True, external_python, True
    counts = {"before": len(_worker_pids())}
    pids = []
    for click in range(2):
        s.output_dir = os.path.join(out_root, f"click_{click}")
        assert bpy.ops.polysense.reconstruct() == {"FINISHED"}
        pids.append(_worker_pids())
    counts["during"] = len(pids[-1])
    assert pids[0] == pids[1] and len(pids[0]) == 1, pids  # the second click reused the first click's worker
    addon_utils.disable(MODULE)
    counts["after_disable"] = len(_worker_pids())
    addon_utils.enable(MODULE, default_set=True)
    counts["after_enable"] = len(_worker_pids())
    s = bpy.context.scene.polysense
    prefs = bpy.context.preferences.addons[MODULE].preferences
    prefs.force_external, prefs.python_path = True, external_python
    s.output_dir = os.path.join(out_root, "click_2")
    assert bpy.ops.polysense.reconstruct() == {"FINISHED"}
    left = _worker_pids()
    counts["left_for_quit"] = len(left)
    print("WORKER_JSON", json.dumps({"counts": counts, "pid_at_quit": left}))
    assert counts == {"before": 0, "during": 1, "after_disable": 0, "after_enable": 0, "left_for_quit": 1}, counts


if __name__ == "__main__":
    check, zip_arg, *rest = sys.argv[1:]
    globals()[f"check_{check}"](zip_arg, *rest)
    print("CHECK_DONE", check)
