"""User interface: the View3D sidebar panel (``ui.panel``) and the File > Import /
File > Export menu entries of the import/export operators.

``register()`` is idempotent; ``unregister()`` removes the panels and both menu entries.
"""

import bpy

from ..operators.import_export import menu_export, menu_import
from . import panel

CLASSES = panel.CLASSES
#: (menu type, draw function)
MENUS = (
    (bpy.types.TOPBAR_MT_file_import, menu_import),
    (bpy.types.TOPBAR_MT_file_export, menu_export),
)

_registered = False


def register() -> None:
    global _registered
    if _registered:
        return
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    for menu, func in MENUS:
        menu.append(func)
    _registered = True


def unregister() -> None:
    global _registered
    if not _registered:
        return
    for menu, func in reversed(MENUS):
        menu.remove(func)
    for cls in reversed(CLASSES):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
    _registered = False
