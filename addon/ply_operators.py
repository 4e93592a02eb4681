"""File > Import / Export operators for 3DGS PLY files."""

from __future__ import annotations

import os

import bpy
from bpy_extras.io_utils import ExportHelper, ImportHelper

from polysense.core import frames, gaussian_ply

from . import gaussian_display, gaussian_object

_AXES_ITEMS = (
    ("OPENCV", "OpenCV (3DGS / polysense)", "The file is in an OpenCV camera frame (Y down, Z forward), as "
     "polysense model output and most 3DGS scenes: rotate it upright into Blender's Z-up world"),
    ("NONE", "As Stored", "Use the file's coordinates as Blender coordinates"),
)  # fmt: skip
_DISPLAY_ITEMS = (
    ("AUTO", "Auto", f"Ellipsoids up to {gaussian_display.AUTO_POINTS_THRESHOLD:,} Gaussians, points above"),
    ("ELLIPSOIDS", "Ellipsoids", "Oriented, scaled ellipsoid instances (renders in Cycles and EEVEE)"),
    ("POINTS", "Points", "Light point mode for millions of splats"),
    ("SPLATS", "Splats", "Each Gaussian renders with its anisotropic exp(-r^2/2) falloff and opacity, as in a 3DGS "
     "viewer (Cycles and EEVEE; raises Cycles' transparent bounces)"),
)  # fmt: skip


def import_gaussian_ply(context, filepath: str, axes: str = "OPENCV", display_mode: str = "AUTO", collection=None):
    """Read ``filepath`` and link a new Gaussian object into ``collection`` (default: the active one).

    Raises InputError (polysense.core.errors, a ValueError) naming the file before anything is added to the scene.
    """
    data = gaussian_ply.read_gaussian_ply(filepath)
    # Blender names are UTF-8: a file name that is not (a surrogate-escaped str) is shown with replacement marks
    name = os.fsencode(os.path.splitext(os.path.basename(filepath))[0]).decode("utf-8", "replace") or "Gaussians"
    obj = gaussian_object.build_gaussian_object(data, name, display_mode=display_mode)
    if gaussian_display.splats_for(display_mode):
        gaussian_display.splat_render_settings(context.scene)
    if axes == "OPENCV":
        from mathutils import Matrix

        obj.matrix_world = Matrix(frames.BLENDER_FROM_CAM_CV.tolist())
    (collection or context.collection or context.scene.collection).objects.link(obj)
    return obj


def export_gaussian_ply(obj, filepath: str) -> str:
    """Write ``obj``'s Gaussians (local coordinates, raw values) to ``filepath``."""
    data = gaussian_object.gaussian_data_from_object(obj)
    return str(gaussian_ply.write_gaussian_ply_data(filepath, data))


class POLYSENSE_OT_import_gaussian_ply(bpy.types.Operator, ImportHelper):
    """Import a 3D Gaussian Splatting PLY (SH degree 0-3)"""

    bl_idname = "polysense.import_gaussian_ply"
    bl_label = "Import 3DGS PLY"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filename_ext = ".ply"
    filter_glob: bpy.props.StringProperty(default="*.ply", options={"HIDDEN"})
    axes: bpy.props.EnumProperty(name="Axes", items=_AXES_ITEMS, default="OPENCV")
    display_mode: bpy.props.EnumProperty(name="Display", items=_DISPLAY_ITEMS, default="AUTO")

    def execute(self, context):
        try:
            obj = import_gaussian_ply(context, self.filepath, self.axes, self.display_mode)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, f"3DGS import failed: {exc}")
            return {"CANCELLED"}
        for other in context.selected_objects:
            other.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, f"Imported {len(obj.data.vertices):,} Gaussians from {os.path.basename(self.filepath)}")
        return {"FINISHED"}


class POLYSENSE_OT_export_gaussian_ply(bpy.types.Operator, ExportHelper):
    """Export the active Gaussian object as a 3DGS PLY (raw values preserved)"""

    bl_idname = "polysense.export_gaussian_ply"
    bl_label = "Export 3DGS PLY"
    bl_options = {"REGISTER"}

    filename_ext = ".ply"
    filter_glob: bpy.props.StringProperty(default="*.ply", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type == "MESH"

    def execute(self, context):
        try:
            path = export_gaussian_ply(context.active_object, self.filepath)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, f"3DGS export failed: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"Exported {len(context.active_object.data.vertices):,} Gaussians to {path}")
        return {"FINISHED"}


class POLYSENSE_OT_gaussian_display(bpy.types.Operator):
    """Switch the selected Gaussian objects between ellipsoids, points and splats"""

    bl_idname = "polysense.gaussian_display"
    bl_label = "Gaussian Display"
    bl_options = {"REGISTER", "UNDO"}

    points_only: bpy.props.BoolProperty(name="Points Only", default=False)
    sigma_scale: bpy.props.FloatProperty(name="Sigma Scale", default=gaussian_display.DEFAULT_SIGMA_SCALE, min=0.0)
    splats: bpy.props.BoolProperty(name="Splats", default=False, description="Splat-faithful display (over the others)")

    def execute(self, context):
        objs = [o for o in context.selected_objects if gaussian_display.MODIFIER_NAME in o.modifiers]
        for obj in objs:
            gaussian_display.set_display(obj, self.points_only, self.sigma_scale, self.splats)
        if objs and self.splats:
            gaussian_display.splat_render_settings(context.scene)
        return {"FINISHED"} if objs else {"CANCELLED"}


def _menu_import(self, context):
    self.layout.operator(POLYSENSE_OT_import_gaussian_ply.bl_idname, text="3D Gaussian Splatting (.ply)")


def _menu_export(self, context):
    self.layout.operator(POLYSENSE_OT_export_gaussian_ply.bl_idname, text="3D Gaussian Splatting (.ply)")


_CLASSES = (POLYSENSE_OT_import_gaussian_ply, POLYSENSE_OT_export_gaussian_ply, POLYSENSE_OT_gaussian_display)


def register() -> None:
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_import.append(_menu_import)
    bpy.types.TOPBAR_MT_file_export.append(_menu_export)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_export.remove(_menu_export)
    bpy.types.TOPBAR_MT_file_import.remove(_menu_import)
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
