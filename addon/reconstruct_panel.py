"""The Reconstruct panel (3D View sidebar, "Polysense" tab) and its operators.

``POLYSENSE_OT_reconstruct.execute()`` is synchronous (tests, scripts, ``blender -b``). ``invoke()`` runs
the model as a :class:`~.reconstruct_job.ReconstructJob` (a thread that never touches bpy) and a modal
timer polls it on the main thread, updates the panel's progress bar, and imports the results when done;
Esc cancels. Both paths run the same job, so a failed or cancelled run leaves no partial files.
"""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
from pathlib import Path

import bpy

from . import reconstruct_runner as runner
from . import reconstruction_import
from .preferences import get_preferences
from .reconstruct_job import ReconstructJob

# --- properties ---------------------------------------------------------------------------------


class PolysenseImageItem(bpy.types.PropertyGroup):
    filepath: bpy.props.StringProperty(name="File", subtype="FILE_PATH")
    image: bpy.props.PointerProperty(name="Image", type=bpy.types.Image)


class PolysenseSettings(bpy.types.PropertyGroup):
    source: bpy.props.EnumProperty(
        name="Images",
        items=(("FILES", "Files", "Image files on disk"), ("BLEND", "Blend File", "Images loaded in this blend file")),
        default="FILES",
    )
    images: bpy.props.CollectionProperty(type=PolysenseImageItem)
    active_index: bpy.props.IntProperty()
    checkpoint: bpy.props.StringProperty(
        name="Checkpoint", subtype="FILE_PATH", description="Model weights (empty: preferences / model default)"
    )
    output_dir: bpy.props.StringProperty(
        name="Output Folder", subtype="DIR_PATH", description="Where results are written (empty: a temporary folder)"
    )
    out_gaussians: bpy.props.BoolProperty(name="Gaussians", default=True)
    out_mesh: bpy.props.BoolProperty(name="Mesh", default=True)
    out_cameras: bpy.props.BoolProperty(name="Cameras", default=True)
    max_gaussians: bpy.props.IntProperty(
        name="Gaussian Budget", default=0, min=0, description="Maximum number of Gaussians (0: model default)"
    )
    merge: bpy.props.BoolProperty(
        name="Merge Views", default=True, description="Fuse Gaussians seen from several views"
    )
    poses_file: bpy.props.StringProperty(
        name="Known Poses",
        subtype="FILE_PATH",
        description="Optional cameras.json / transforms.json with the images' poses (replaces the model's registration)",
    )


class PolysenseJobState(bpy.types.PropertyGroup):
    """Runtime state of the background job (on the window manager: never saved)."""

    running: bpy.props.BoolProperty(default=False)
    progress: bpy.props.FloatProperty(default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    status: bpy.props.StringProperty(default="")


# --- job plumbing -----------------------------------------------------------------------------------

_active_jobs: set[ReconstructJob] = set()  # running background jobs (unregister cancels them)


def _selected_outputs(settings) -> tuple[str, ...]:
    return tuple(k for k in runner.OUTPUT_KINDS if getattr(settings, f"out_{k}"))


def _image_paths(settings, tmp_dir: Path) -> list[str]:
    """Input images as files; images from the blend file without a file on disk are saved as PNG."""
    paths = []
    for i, item in enumerate(settings.images):
        if settings.source == "FILES":
            if item.filepath:
                paths.append(bpy.path.abspath(item.filepath))
            continue
        img = item.image
        if img is None:
            continue
        disk = bpy.path.abspath(img.filepath) if img.filepath else ""
        if disk and os.path.isfile(disk) and not img.packed_file and not img.is_dirty:
            paths.append(disk)
            continue
        target = tmp_dir / f"blend_image_{i:03d}.png"
        copy = img.copy()
        try:
            copy.filepath_raw, copy.file_format = str(target), "PNG"
            copy.save()
        except RuntimeError as exc:
            raise runner.ReconstructError(f"cannot save blend image {img.name!r}: {exc}") from None
        finally:
            bpy.data.images.remove(copy)
        paths.append(str(target))
    return paths


def _prepare(context):
    """A not yet started :class:`ReconstructJob` and its options, from the panel settings and preferences."""
    settings = context.scene.polysense
    prefs = get_preferences(context)
    out_dir = (
        Path(bpy.path.abspath(settings.output_dir))
        if settings.output_dir
        else Path(tempfile.mkdtemp(prefix="polysense_"))
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    checkpoint = settings.checkpoint or (prefs.default_checkpoint if prefs else "")
    options = runner.ReconstructOptions(
        checkpoint=bpy.path.abspath(checkpoint) if checkpoint else None,
        outputs=_selected_outputs(settings),
        max_gaussians=settings.max_gaussians or None,
        merge=settings.merge,
        poses=bpy.path.abspath(settings.poses_file) if settings.poses_file else None,
    )
    try:
        images = runner.validate_inputs(_image_paths(settings, out_dir), options)
    except runner.ReconstructError:
        if not settings.output_dir:
            shutil.rmtree(out_dir, ignore_errors=True)
        raise
    python = bpy.path.abspath(prefs.python_path) if prefs and prefs.python_path else ""
    run = functools.partial(_run, images, options, python, bool(prefs and prefs.force_external),
                            bool(prefs.keep_model_loaded) if prefs else True)  # fmt: skip
    return ReconstructJob(run, out_dir, owns_out_dir=not settings.output_dir), options


def _run(images, options, python, force_external, keep_worker, out_dir, progress, cancel) -> dict:
    """The job's run function (on its thread: no bpy)."""
    return runner.run_reconstruction(images, out_dir, options, python=python, force_external=force_external,
                                     progress=progress, cancel=cancel, keep_worker=keep_worker)  # fmt: skip


def _import_results(context, out_dir: Path, outputs: tuple[str, ...]):
    """Import what the model wrote; returns (collection, note on requested outputs it did not write)."""
    present = reconstruction_import.available_outputs(out_dir, outputs)
    if not present:
        raise ValueError(f"the model wrote none of {', '.join(outputs)} into {out_dir}")
    coll = reconstruction_import.import_reconstruction(context, out_dir, outputs=present)
    missing = [k for k in outputs if k not in present]
    note = ""
    if missing:
        note = f" (not produced: {', '.join(missing)}{reconstruction_import.report_note(out_dir)})"
    return coll, note


class POLYSENSE_OT_reconstruct(bpy.types.Operator):
    """Reconstruct Gaussians, a mesh and cameras from the chosen images and import them"""

    bl_idname = "polysense.reconstruct"
    bl_label = "Reconstruct"
    bl_options = {"REGISTER", "UNDO"}

    _timer = None
    _job = None
    _outputs = ()

    @classmethod
    def poll(cls, context):
        return not context.window_manager.polysense_job.running

    def execute(self, context):
        try:
            job, options = _prepare(context)
        except (runner.ReconstructError, ValueError, OSError) as exc:
            self.report({"ERROR"}, f"Reconstruct failed: {exc}")
            return {"CANCELLED"}
        _active_jobs.add(job)
        try:
            state = job.start().wait()
        finally:
            _active_jobs.discard(job)
        if state.phase != "done":
            self.report({"ERROR"}, f"Reconstruct failed: {state.error or state.phase}")
            return {"CANCELLED"}
        try:
            coll, note = _import_results(context, job.out_dir, options.outputs)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, f"Reconstruct failed while importing: {exc}")
            return {"CANCELLED"}
        self.report({"WARNING" if note else "INFO"}, f"Reconstructed into {coll.name!r}{note}")
        return {"FINISHED"}

    def invoke(self, context, event):
        try:
            self._job, options = _prepare(context)
        except (runner.ReconstructError, ValueError, OSError) as exc:
            self.report({"ERROR"}, f"Reconstruct failed: {exc}")
            return {"CANCELLED"}
        self._outputs = options.outputs
        job = context.window_manager.polysense_job
        job.running, job.progress, job.status = True, 0.0, "Starting"
        _active_jobs.add(self._job)
        self._job.start()
        self._timer = context.window_manager.event_timer_add(0.1, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _finish(self, context, level: str | None = None, message: str = ""):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        _active_jobs.discard(self._job)
        wm.polysense_job.running = False
        wm.polysense_job.status = message
        if level:
            self.report({level}, message)
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()

    def modal(self, context, event):
        job = context.window_manager.polysense_job
        if event.type == "ESC":
            self._job.cancel()
        if event.type != "TIMER":
            return {"RUNNING_MODAL"}
        state = self._job.poll()
        if state.phase == "running":
            job.status = "Cancelling" if self._job.cancel_requested else (state.stage or "Starting")
            job.progress = state.progress
        elif state.phase == "cancelled":
            self._finish(context, "WARNING", "Reconstruct cancelled")
            return {"CANCELLED"}
        elif state.phase == "failed":
            self._finish(context, "ERROR", f"Reconstruct failed: {state.error}")
            return {"CANCELLED"}
        else:
            try:
                coll, note = _import_results(context, self._job.out_dir, self._outputs)
            except (ValueError, OSError) as exc:
                self._finish(context, "ERROR", f"Reconstruct failed while importing: {exc}")
                return {"CANCELLED"}
            self._finish(context, "WARNING" if note else "INFO", f"Reconstruction imported into {coll.name!r}{note}")
            return {"FINISHED"}
        for area in context.screen.areas if context.screen else ():
            if area.type == "VIEW_3D":
                area.tag_redraw()
        return {"RUNNING_MODAL"}


# --- image list operators -------------------------------------------------------------------------


class POLYSENSE_OT_add_image_files(bpy.types.Operator):
    """Add image files to the reconstruction inputs"""

    bl_idname = "polysense.add_image_files"
    bl_label = "Add Image Files"
    bl_options = {"REGISTER", "UNDO"}

    directory: bpy.props.StringProperty(subtype="DIR_PATH")
    files: bpy.props.CollectionProperty(type=bpy.types.OperatorFileListElement)
    filter_image: bpy.props.BoolProperty(default=True, options={"HIDDEN"})

    def execute(self, context):
        settings = context.scene.polysense
        for f in self.files:
            if f.name:
                settings.images.add().filepath = os.path.join(self.directory, f.name)
        settings.source = "FILES"
        return {"FINISHED"}

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


def _blend_image_items(self, context):
    return [(img.name, img.name, "") for img in bpy.data.images if img.type in {"IMAGE", "UV_TEST"}] or [
        ("", "(none)", "")
    ]


class POLYSENSE_OT_add_blend_image(bpy.types.Operator):
    """Add an image already loaded in this blend file"""

    bl_idname = "polysense.add_blend_image"
    bl_label = "Add Blend Image"
    bl_options = {"REGISTER", "UNDO"}
    bl_property = "image_name"

    image_name: bpy.props.EnumProperty(name="Image", items=_blend_image_items)

    def execute(self, context):
        img = bpy.data.images.get(self.image_name)
        if img is None:
            self.report({"ERROR"}, f"no image named {self.image_name!r}")
            return {"CANCELLED"}
        settings = context.scene.polysense
        settings.images.add().image = img
        settings.source = "BLEND"
        return {"FINISHED"}

    def invoke(self, context, event):
        context.window_manager.invoke_search_popup(self)
        return {"RUNNING_MODAL"}


class POLYSENSE_OT_remove_image(bpy.types.Operator):
    """Remove the selected input image (all with Shift)"""

    bl_idname = "polysense.remove_image"
    bl_label = "Remove Image"
    bl_options = {"REGISTER", "UNDO"}

    all: bpy.props.BoolProperty(name="All", default=False)

    def execute(self, context):
        settings = context.scene.polysense
        if self.all:
            settings.images.clear()
        elif 0 <= settings.active_index < len(settings.images):
            settings.images.remove(settings.active_index)
            settings.active_index = max(0, settings.active_index - 1)
        return {"FINISHED"}


class POLYSENSE_UL_images(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        if data.source == "BLEND":
            layout.label(text=item.image.name if item.image else "(missing)", icon="IMAGE_DATA")
        else:
            layout.label(text=os.path.basename(item.filepath) or "(empty)", icon="FILE_IMAGE")


class POLYSENSE_PT_reconstruct(bpy.types.Panel):
    bl_label = "Reconstruct"
    bl_idname = "POLYSENSE_PT_reconstruct"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Polysense"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.polysense
        job = context.window_manager.polysense_job
        layout.prop(settings, "source", expand=True)
        row = layout.row()
        row.template_list("POLYSENSE_UL_images", "", settings, "images", settings, "active_index", rows=3)
        col = row.column(align=True)
        col.operator(POLYSENSE_OT_add_image_files.bl_idname, text="", icon="FILE_IMAGE")
        col.operator(POLYSENSE_OT_add_blend_image.bl_idname, text="", icon="IMAGE_DATA")
        col.operator(POLYSENSE_OT_remove_image.bl_idname, text="", icon="REMOVE")
        col.operator(POLYSENSE_OT_remove_image.bl_idname, text="", icon="TRASH").all = True
        layout.prop(settings, "checkpoint")
        layout.prop(settings, "output_dir")
        row = layout.row(align=True)
        for kind in runner.OUTPUT_KINDS:
            row.prop(settings, f"out_{kind}", toggle=True)
        layout.prop(settings, "max_gaussians")
        layout.prop(settings, "merge")
        layout.prop(settings, "poses_file")
        if job.running:
            layout.progress(factor=job.progress, type="BAR", text=f"{job.status} (Esc to cancel)")
        else:
            layout.operator(POLYSENSE_OT_reconstruct.bl_idname, icon="PLAY")
            if job.status:
                layout.label(text=job.status)


_CLASSES = (
    PolysenseImageItem, PolysenseSettings, PolysenseJobState, POLYSENSE_OT_reconstruct,
    POLYSENSE_OT_add_image_files, POLYSENSE_OT_add_blend_image, POLYSENSE_OT_remove_image,
    POLYSENSE_UL_images, POLYSENSE_PT_reconstruct,
)  # fmt: skip


def register() -> None:
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.polysense = bpy.props.PointerProperty(type=PolysenseSettings)
    bpy.types.WindowManager.polysense_job = bpy.props.PointerProperty(type=PolysenseJobState)


def unregister() -> None:
    for job in list(_active_jobs):  # running jobs: stop their request / subprocess / model loop
        job.cancel()
    _active_jobs.clear()
    del bpy.types.WindowManager.polysense_job
    del bpy.types.Scene.polysense
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
