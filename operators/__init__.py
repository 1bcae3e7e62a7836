"""Operators (``bpy.ops.tetraquad.*``): thin layers that poll, validate, call the core,
store the result and report.  Each module lists its classes in ``CLASSES``."""

from __future__ import annotations

from ..registration import part
from . import build, convert, import_export, screenshot

_MODULES = (import_export, convert, build, screenshot)
CLASSES = tuple(cls for module in _MODULES for cls in module.CLASSES)

register, unregister = part(CLASSES)
