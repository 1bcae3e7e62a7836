"""Operators (``bpy.ops.tetraquad.*``): thin layers that poll, validate, call the core,
store the result and report.  Each module lists its classes in ``CLASSES``."""

from __future__ import annotations

import bpy

from . import build, convert, import_export, screenshot

_MODULES = (import_export, convert, build, screenshot)


def _classes():
    for module in _MODULES:
        yield from module.CLASSES


def register() -> None:
    for cls in _classes():
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(list(_classes())):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
