"""Properties of the extension: per-object build and display settings, the scene's
screenshot settings, build progress on the window manager, and add-on preferences.

``register()`` is idempotent; ``unregister()`` removes every class and every pointer
property it added (``Object.tetraquad_display``, ``Object.tetraquad_build``, ``Object.tetraquad_surface``,
``Scene.tetraquad_screenshot``, ``WindowManager.tetraquad_progress`` and
``WindowManager.tetraquad_progress_text``).
"""

import bpy
from bpy.props import FloatProperty, PointerProperty, StringProperty

from ..registration import part
from . import build, display, preferences, screenshot, surface
from .build import BUILD_FIELDS
from .preferences import addon_preferences, apply_build_defaults, build_defaults

CLASSES = display.CLASSES + surface.CLASSES + build.CLASSES + screenshot.CLASSES + preferences.CLASSES

#: (owner type, attribute name, property factory)
POINTERS = (
    (bpy.types.Object, "tetraquad_display", lambda: PointerProperty(type=display.TETRAQUAD_PG_display)),
    (bpy.types.Object, "tetraquad_build", lambda: PointerProperty(type=build.TETRAQUAD_PG_build)),
    (bpy.types.Object, "tetraquad_surface", lambda: PointerProperty(type=surface.TETRAQUAD_PG_surface)),
    (bpy.types.Scene, "tetraquad_screenshot", lambda: PointerProperty(type=screenshot.TETRAQUAD_PG_screenshot)),
    (
        bpy.types.WindowManager,
        "tetraquad_progress",
        lambda: FloatProperty(
            name="Build Progress",
            description="Progress of the running build (0..1), -1 when no build runs",
            default=-1.0,
            min=-1.0,
            max=1.0,
            subtype="FACTOR",
            options={"SKIP_SAVE"},
        ),
    ),
    (
        bpy.types.WindowManager,
        "tetraquad_progress_text",
        lambda: StringProperty(
            name="Build Stage",
            description="What the running build is doing",
            default="",
            options={"SKIP_SAVE"},
        ),
    ),
)

def _attach() -> None:
    for owner, name, factory in POINTERS:
        setattr(owner, name, factory())


def _detach() -> None:
    for owner, name, _factory in reversed(POINTERS):
        if hasattr(owner, name):
            delattr(owner, name)


register, unregister = part(CLASSES, _attach, _detach)


__all__ = [
    "BUILD_FIELDS",
    "CLASSES",
    "POINTERS",
    "addon_preferences",
    "apply_build_defaults",
    "build_defaults",
    "register",
    "unregister",
]
