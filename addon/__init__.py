"""Polysense Blender extension: Reconstruct panel, 3DGS PLY import/export and Gaussian display.

Installed in Blender this package is ``bl_ext.<repo>.polysense``; in the project it is ``polysense.addon``.
Importing it needs no bpy: the bpy-based submodules are imported lazily by :func:`register`.
"""

from __future__ import annotations

import importlib

#: Submodules with a register/unregister pair, registered in this order and unregistered in reverse
#: (model_worker first: unregistered last, it stops the external model process after the panel's jobs).
_MODULE_NAMES = ("model_worker", "preferences", "ply_operators", "reconstruct_panel")
_registered: list = []


def _modules() -> list:
    return [importlib.import_module(f".{name}", __package__) for name in _MODULE_NAMES]


def register() -> None:
    for module in _modules():
        module.register()
        _registered.append(module)


def unregister() -> None:
    while _registered:
        _registered.pop().unregister()
