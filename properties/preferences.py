"""Add-on preferences: the default build parameters for new objects.

``bl_idname`` is the top package's ``__package__`` (``tetraquads`` from the source tree,
``bl_ext.<repo>.tetraquads`` when installed); this module lives one level below it.
"""

import bpy

from .build import BUILD_FIELDS, make_property

ADDON_PACKAGE = __package__.rpartition(".")[0]


class TETRAQUAD_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE
    __annotations__ = {field: make_property(field) for field in BUILD_FIELDS}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.label(text="Default build settings of new objects")
        for field in BUILD_FIELDS:
            layout.prop(self, field)


def addon_preferences(context=None):
    """This add-on's preferences, or None when it is not enabled as an add-on (e.g. when
    the package is registered directly by tests or batch scripts)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return None if addon is None else addon.preferences


def build_defaults(context=None) -> dict:
    """The default build parameters: the preferences' values, else BUILD_FIELDS defaults."""
    prefs = addon_preferences(context)
    if prefs is None:
        return {field: spec["default"] for field, spec in BUILD_FIELDS.items()}
    return {field: getattr(prefs, field) for field in BUILD_FIELDS}


def apply_build_defaults(settings, context=None) -> None:
    """Copy the default build parameters into an object's ``tetraquad_build`` settings."""
    for field, value in build_defaults(context).items():
        setattr(settings, field, value)


class TETRAQUAD_OT_reset_build_settings(bpy.types.Operator):
    """Reset the active object's build settings to the defaults of the add-on preferences"""

    bl_idname = "tetraquad.reset_build_settings"
    bl_label = "Reset Build Settings"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if context.active_object is None:
            cls.poll_message_set("No active object")
            return False
        return True

    def execute(self, context):
        apply_build_defaults(context.active_object.tetraquad_build, context)
        return {"FINISHED"}


CLASSES = (TETRAQUAD_AP_preferences, TETRAQUAD_OT_reset_build_settings)
