"""Import a reconstruct output folder (gaussians.ply, mesh.ply, cameras.json) as one Blender collection.

Everything is built into a new collection that is linked to the scene only when all parts succeeded; on
any failure every datablock created meanwhile is removed (:func:`datablock_rollback`), so nothing
half-imported is left. Frames: the reconstruction's world is its reference camera's OpenCV frame; a root
empty carries ``frames.BLENDER_FROM_CAM_CV`` and the Gaussians, the mesh and the cameras are its children
in that frame (cameras as Blender/OpenGL-axed cameras via ``frames.world_from_cam_cv_to_gl``).
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import numpy as np

from polysense.core import dataset_format, frames, gaussian_ply
from polysense.core.errors import InputError

_DATA_KINDS = ("objects", "meshes", "cameras", "collections", "materials", "node_groups", "images")


@contextlib.contextmanager
def datablock_rollback():
    """On an exception inside the block, remove every datablock created in it, then re-raise."""
    import bpy

    before = {kind: {id_.session_uid for id_ in getattr(bpy.data, kind)} for kind in _DATA_KINDS}
    try:
        yield
    except BaseException:
        created = [
            id_ for kind in _DATA_KINDS for id_ in getattr(bpy.data, kind) if id_.session_uid not in before[kind]
        ]
        if created:
            bpy.data.batch_remove(created)
        raise


def read_cameras_json(path: str | os.PathLike) -> list[dict]:
    """Parse ``cameras.json`` (polysense.core.dataset_format) -> views with ``K`` [3,3], ``world_from_cam``
    [4,4] (OpenCV), width, height, checked for what the importer needs. A reconstruction's ``placed_views``
    (pose-free: the reference view alone) limits the views to those the reconstruction placed."""
    try:
        out = []
        data = json.loads(Path(path).read_text())
        placed = data.get("placed_views") if isinstance(data, dict) else None
        keep = None if not isinstance(placed, list) else {int(i) for i in placed if isinstance(i, int)}
        for i, v in enumerate(dataset_format.parse_camera_file(Path(path), data)):
            if keep is not None and i not in keep:
                continue
            if v.camera is None:
                raise ValueError(f"view {i}: no K, width or height")
            K, world_from_cam = v.camera.K_px, v.world_from_cam
            width, height = int(v.camera.width), int(v.camera.height)
            if K.shape != (3, 3) or world_from_cam.shape != (4, 4) or width <= 0 or height <= 0:
                raise ValueError(f"view {i}: K {K.shape}, world_from_cam {world_from_cam.shape}, size {width}x{height}")
            if not (np.all(np.isfinite(K)) and np.all(np.isfinite(world_from_cam))) or K[0, 0] <= 0:
                raise ValueError(f"view {i}: non-finite values or fx <= 0")
            out.append(
                {"K": K, "world_from_cam": world_from_cam, "width": width, "height": height, "name": v.name, "index": i}
            )
    except InputError:  # parse_camera_file names the file and the problem
        raise
    except (OSError, KeyError, TypeError, ValueError, RecursionError) as exc:
        raise InputError(f"{path}: bad cameras.json: {exc}") from None
    return out


def _matrix(a: np.ndarray):
    from mathutils import Matrix

    return Matrix(np.asarray(a, dtype=np.float64).tolist())


def _mesh_material(color_attribute: str | None):
    import bpy

    mat = bpy.data.materials.new("Polysense Mesh")
    mat.use_nodes = True
    nt = mat.node_tree
    bsdf = next(n for n in nt.nodes if n.type == "BSDF_PRINCIPLED")
    if color_attribute:
        attr = nt.nodes.new("ShaderNodeVertexColor")
        attr.layer_name = color_attribute
        attr.location = (-300, 200)
        nt.links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


@contextlib.contextmanager
def _utf8_path(path: Path):
    """``path``, or, when it is not valid UTF-8 (Blender's string properties are), a symlink to it in a temporary
    folder, removed afterwards."""
    try:
        os.fsencode(path).decode("utf-8")
    except UnicodeDecodeError:
        import tempfile

        with tempfile.TemporaryDirectory(prefix="polysense_") as tmp:
            link = Path(tmp) / "mesh.ply"
            link.symlink_to(path.resolve())
            yield link
    else:
        yield path


def import_mesh_ply(context, path: str | os.PathLike, collection, parent):
    """Import a mesh PLY with Blender's own importer, then move it from the scene into ``collection``."""
    import bpy

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: mesh file not found")
    # Blender's PLY importer reads header numbers with std::stoi and does not catch what it throws: a malformed
    # count ('element vertex', an empty or 2^31+ one) aborts Blender itself. Our parser checks the header first.
    # It also allocates what the header's counts declare before reading: 'element face 10000000' in a 2 KiB file
    # took 5 GiB. The counts must fit in the bytes the file has.
    header = gaussian_ply.read_ply_header(path)
    if any(e.count > 2**31 - 1 for e in header.elements):
        raise InputError(f"{path}: an element count of 2^31 or more, beyond what Blender's PLY importer reads")
    need, have = gaussian_ply.min_body_bytes(header), path.stat().st_size - header.body_offset
    if need > have:
        counts = ", ".join(f"{e.count} {e.name}" for e in header.elements)
        raise InputError(f"{path}: the header declares {counts} (at least {need} bytes) but {have} bytes follow it")
    before = {o.session_uid for o in bpy.data.objects}
    try:
        with _utf8_path(path) as readable:
            result = bpy.ops.wm.ply_import(filepath=str(readable))
    except RuntimeError as exc:  # the operator reports a bad file as RuntimeError("Error: PLY Importer: ...")
        raise InputError(f"{path}: Blender's PLY importer failed ({str(exc).strip()})") from None
    new_objs = [o for o in bpy.data.objects if o.session_uid not in before]
    if "FINISHED" not in result or len(new_objs) != 1 or new_objs[0].type != "MESH":
        raise InputError(f"{path}: Blender's PLY importer did not produce one mesh ({result})")
    obj = new_objs[0]
    for coll in list(obj.users_collection):
        coll.objects.unlink(obj)
    collection.objects.link(obj)
    obj.name = "Mesh"
    obj.parent = parent
    obj.matrix_parent_inverse.identity()
    obj.matrix_basis.identity()
    colors = obj.data.color_attributes
    name = colors.active_color.name if colors.active_color is not None else (colors[0].name if len(colors) else None)
    obj.data.materials.append(_mesh_material(name))
    return obj


def blender_camera_settings(K_px: np.ndarray, width_px: int, height_px: int) -> dict:
    """Blender camera settings reproducing ``K_px`` (sensor_fit HORIZONTAL; see ``frames.blender_lens_from_K``)."""
    return dict(frames.blender_lens_from_K(K_px, width_px, height_px))


def add_cameras(views: list[dict], collection, parent) -> list:
    """Blender cameras (children of ``parent``, in the reconstruction frame) reproducing each view's K."""
    import bpy

    objs = []
    for i, v in enumerate(views):
        lens = blender_camera_settings(v["K"], v["width"], v["height"])
        cam = bpy.data.cameras.new(v.get("name") or f"View {i:02d}")
        cam.sensor_fit = lens["sensor_fit"]
        cam.sensor_width = lens["sensor_width_mm"]
        cam.lens = lens["lens_mm"]
        cam.shift_x, cam.shift_y = lens["shift_x"], lens["shift_y"]
        cam.clip_start = 0.01
        obj = bpy.data.objects.new(cam.name, cam)
        obj.parent = parent
        obj.matrix_basis = _matrix(frames.world_from_cam_cv_to_gl(v["world_from_cam"]))
        obj["polysense_width_px"], obj["polysense_height_px"] = v["width"], v["height"]
        obj["polysense_K_px"] = np.asarray(v["K"]).ravel().tolist()
        obj["polysense_view"] = int(v.get("index", i))  # the input view this camera belongs to
        collection.objects.link(obj)
        objs.append(obj)
    return objs


OUTPUT_FILES = {"gaussians": "gaussians.ply", "mesh": "mesh.ply", "cameras": "cameras.json"}


def available_outputs(out_dir: str | os.PathLike, outputs: tuple[str, ...]) -> tuple[str, ...]:
    """The requested outputs whose files exist in ``out_dir``."""
    return tuple(k for k in outputs if (Path(out_dir) / OUTPUT_FILES[k]).is_file())


def report_note(out_dir: str | os.PathLike) -> str:
    """Reason the model gave in report.json for a missing mesh, formatted for a UI message ('' if none)."""
    try:
        reason = json.loads((Path(out_dir) / "report.json").read_text()).get("mesh_error")
    except (OSError, ValueError, AttributeError):
        return ""
    return f": {reason}" if reason else ""


def import_reconstruction(
    context, out_dir: str | os.PathLike, outputs: tuple[str, ...] = ("gaussians", "mesh", "cameras"),
    name: str = "Polysense Reconstruction", display_mode: str = "AUTO", set_scene_camera: bool = True,
):  # fmt: skip
    """Build the collection from ``out_dir`` and link it to the scene; returns it.

    Raises InputError naming the bad file; then the scene and blend data are as before.
    """
    from . import gaussian_object

    out_dir = Path(out_dir)
    files = {k: out_dir / v for k, v in OUTPUT_FILES.items()}
    missing = [str(files[k]) for k in outputs if not files[k].is_file()]
    if missing:
        raise InputError(f"{out_dir}: reconstruction output missing: {', '.join(missing)}")
    # parse files before creating anything
    gaussians = gaussian_ply.read_gaussian_ply(files["gaussians"]) if "gaussians" in outputs else None
    views = read_cameras_json(files["cameras"]) if "cameras" in outputs else []
    import bpy

    with datablock_rollback():
        coll = bpy.data.collections.new(name)
        root = bpy.data.objects.new(name, None)
        root.empty_display_size = 0.2
        root.matrix_world = _matrix(frames.BLENDER_FROM_CAM_CV)
        coll.objects.link(root)
        if gaussians is not None:
            obj = gaussian_object.build_gaussian_object(gaussians, "Gaussians", display_mode=display_mode)
            obj.parent = root
            coll.objects.link(obj)
        if "mesh" in outputs:
            import_mesh_ply(context, files["mesh"], coll, root)
        cams = add_cameras(views, coll, root)
        context.scene.collection.children.link(coll)
    if set_scene_camera and cams:
        context.scene.camera = cams[0]
        context.scene.render.resolution_x = views[0]["width"]
        context.scene.render.resolution_y = views[0]["height"]
        context.scene.render.pixel_aspect_x = context.scene.render.pixel_aspect_y = 1.0
    return coll
