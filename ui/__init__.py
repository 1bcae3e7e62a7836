"""User interface: the View3D sidebar panel (``ui.panel``) and the File > Import /
File > Export menu entries of the import/export operators.

``register()`` is idempotent; ``unregister()`` removes the panels and both menu entries.
"""

import bpy

from ..operators.import_export import menu_export, menu_import
from ..registration import part
from . import panel

CLASSES = panel.CLASSES
#: (menu type, draw function)
MENUS = (
    (bpy.types.TOPBAR_MT_file_import, menu_import),
    (bpy.types.TOPBAR_MT_file_export, menu_export),
)

def _attach() -> None:
    for menu, func in MENUS:
        menu.append(func)


def _detach() -> None:
    for menu, func in reversed(MENUS):
        menu.remove(func)


register, unregister = part(CLASSES, _attach, _detach)
