"""Add-on preferences: the external Python that runs the model, and a default checkpoint."""

from __future__ import annotations

import bpy

from . import reconstruct_runner


class PolysensePreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    python_path: bpy.props.StringProperty(
        name="External Python",
        description="Python interpreter with torch and polysense installed, used when Blender's own Python "
        "cannot import them (run as a subprocess reporting progress as JSON lines)",
        subtype="FILE_PATH",
        default="",
    )
    default_checkpoint: bpy.props.StringProperty(
        name="Default Checkpoint",
        description="Model weights used when the panel's checkpoint is empty (empty: the model's default)",
        subtype="FILE_PATH",
        default="",
    )
    force_external: bpy.props.BoolProperty(
        name="Always Use External Python",
        description="Run the model in the external Python even when Blender's Python could import it",
        default=False,
    )
    keep_model_loaded: bpy.props.BoolProperty(
        name="Keep Model Loaded",
        description="Keep the external Python running with the model loaded between reconstructions (started "
        "on the first, stopped when the add-on is disabled or Blender quits); off: a fresh process each time",
        default=True,
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "python_path")
        layout.prop(self, "default_checkpoint")
        layout.prop(self, "force_external")
        layout.prop(self, "keep_model_loaded")
        ok, reason = reconstruct_runner.in_process_available()
        layout.label(text="Blender's Python can run the model" if ok else f"In-process model unavailable: {reason}")


def get_preferences(context=None):
    """This add-on's preferences, or None when it is not registered as an add-on (e.g. in tests)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon is not None else None


_CLASSES = (PolysensePreferences,)


def register() -> None:
    for cls in _CLASSES:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
