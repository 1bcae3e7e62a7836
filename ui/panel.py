"""The sidebar panel: View3D › N › TetraQuad.

What the panel shows is computed by plain functions of the context (``panel_buttons``,
``statistics``, ``build_progress``) so it can be checked without drawing; ``draw`` only
lays those out.  Buttons whose operator cannot act on the selection are greyed out by
Blender and their tooltip shows the operator's ``poll_message_set`` reason; a button
whose operator is not registered is drawn as a label instead.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import bpy

from .. import storage
from ..properties import BUILD_FIELDS
from ..shaders.settings import DISPLAY_FIELDS

#: (operator idname, button text, icon)
BUTTONS = (
    ("tetraquad.build", "Build", "MESH_ICOSPHERE"),
    ("tetraquad.rebuild", "Rebuild", "FILE_REFRESH"),
    ("tetraquad.convert_to_mesh", "Convert to Mesh", "MESH_DATA"),
    ("tetraquad.render_screenshot", "Render Screenshot", "RENDER_STILL"),
)



class Button(NamedTuple):
    idname: str
    text: str
    icon: str
    available: bool  # the operator is registered


def operator_available(idname: str) -> bool:
    """True when the operator ``module.name`` is registered."""
    module, _, name = idname.partition(".")
    try:
        getattr(getattr(bpy.ops, module), name).get_rna_type()
    except (KeyError, AttributeError):
        return False
    return True


def panel_buttons() -> list[Button]:
    return [Button(idname, text, icon, operator_available(idname)) for idname, text, icon in BUTTONS]


def format_bytes(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return f"{n:.1f} GiB"


def gpu_memory(obj: Any) -> str:
    """GPU memory the viewport renderer holds for ``obj`` (``n/a`` when unknown)."""
    try:
        from ..shaders.viewport import gpu_memory_bytes

        n = gpu_memory_bytes(obj)
    except Exception:  # the renderer may be absent or not yet drawn
        return "n/a"
    if n is None:
        return "n/a"
    return format_bytes(int(n))


def statistics(obj: Any) -> list[tuple[str, str]]:
    """(label, value) rows describing the TetraQuad ``obj``; empty for other objects."""
    if obj is None or not storage.is_tetraquad(obj):
        return []
    mesh = obj.data
    meta = storage.get_metadata(obj)
    rows = [("Tets", f"{len(mesh.polygons):,}"), ("Vertices", f"{len(mesh.vertices):,}")]
    residual = meta.get("residual")
    rows.append(("Residual", f"{residual:.3g}" if isinstance(residual, (int, float)) else "n/a"))
    seconds = meta.get("build_seconds", meta.get("seconds"))
    rows.append(("Build Time", f"{seconds:.2f} s" if isinstance(seconds, (int, float)) else "n/a"))
    rows.append(("GPU Memory", gpu_memory(obj)))
    source = storage.source_object_name(obj)
    if source:
        rows.append(("Source", source))
    return rows


def build_progress(context: Any) -> tuple[float, str] | None:
    """(fraction, text) of the running build, or None when no build runs."""
    wm = getattr(context, "window_manager", None)
    progress = getattr(wm, "tetraquad_progress", -1.0)
    if progress is None or progress < 0.0:
        return None
    return float(progress), getattr(wm, "tetraquad_progress_text", "") or f"{progress * 100:.0f} %"


def _split_layout(panel):
    """The panel's layout with labels beside the values and no animation decorators."""
    layout = panel.layout
    layout.use_property_split = True
    layout.use_property_decorate = False
    return layout


class _Sidebar:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "TetraQuad"


class _ForTetraQuad:
    """Sub-panels shown only while the active object is a TetraQuad."""

    @classmethod
    def poll(cls, context):
        return storage.is_tetraquad(context.active_object)


class TETRAQUAD_PT_main(_Sidebar, bpy.types.Panel):
    bl_idname = "TETRAQUAD_PT_main"
    bl_label = "TetraQuad"

    def draw(self, context):
        layout = self.layout
        progress = build_progress(context)
        if progress is not None:
            fraction, text = progress
            layout.progress(factor=fraction, type="BAR", text=text)
        col = layout.column(align=True)
        obj = context.active_object
        for button in panel_buttons():
            if button.available:
                op = col.operator(button.idname, text=button.text, icon=button.icon)
                if button.idname == "tetraquad.convert_to_mesh" and storage.is_tetraquad(obj):
                    apply_mesh_settings(op, obj.tetraquad_surface)
            else:
                col.label(text=f"{button.text} (not available)", icon="ERROR")
        if obj is None:
            layout.label(text="No active object", icon="INFO")


class TETRAQUAD_PT_build(_Sidebar, bpy.types.Panel):
    bl_idname = "TETRAQUAD_PT_build"
    bl_label = "Build"
    bl_parent_id = "TETRAQUAD_PT_main"

    @classmethod
    def poll(cls, context):
        return context.active_object is not None

    def draw(self, context):
        layout = _split_layout(self)
        settings = context.active_object.tetraquad_build
        for field in BUILD_FIELDS:
            layout.prop(settings, field)
        layout.operator("tetraquad.reset_build_settings", icon="LOOP_BACK")


class TETRAQUAD_PT_display(_ForTetraQuad, _Sidebar, bpy.types.Panel):
    bl_idname = "TETRAQUAD_PT_display"
    bl_label = "Display"
    bl_parent_id = "TETRAQUAD_PT_main"

    def draw(self, context):
        layout = _split_layout(self)
        settings = context.active_object.tetraquad_display
        for field in DISPLAY_FIELDS:
            row = layout.row()
            row.prop(settings, field)
            if field == "wire_color":
                row.enabled = settings.show_wireframe


#: the display settings shaping the surface mesh, and the operator property each sets
MESH_FIELDS = (("mesh_subdivisions", "subdivisions"), ("mesh_crop", "crop"))


def apply_mesh_settings(op: Any, settings: Any) -> None:
    """Give an extraction operator's button the object's surface-mesh settings."""
    for field, prop in MESH_FIELDS:
        setattr(op, prop, getattr(settings, field))


class TETRAQUAD_PT_surface(_ForTetraQuad, _Sidebar, bpy.types.Panel):
    bl_idname = "TETRAQUAD_PT_surface"
    bl_label = "Surface Mesh"
    bl_parent_id = "TETRAQUAD_PT_main"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        settings = context.active_object.tetraquad_surface
        for field, _prop in MESH_FIELDS:
            layout.prop(settings, field)
        row = layout.row(align=True)
        for idname, text, icon in (("tetraquad.convert_to_mesh", "Convert", "MESH_DATA"),
                                   ("tetraquad.export_mesh", "Export", "EXPORT")):
            if operator_available(idname):
                apply_mesh_settings(row.operator(idname, text=text, icon=icon), settings)


class TETRAQUAD_PT_statistics(_ForTetraQuad, _Sidebar, bpy.types.Panel):
    bl_idname = "TETRAQUAD_PT_statistics"
    bl_label = "Statistics"
    bl_parent_id = "TETRAQUAD_PT_main"

    def draw(self, context):
        # One split per row keeps each label beside its own value for any number of
        # rows (a two-column grid_flow fills column by column).
        column = self.layout.column(align=True)
        for label, value in statistics(context.active_object):
            row = column.split(factor=0.5, align=True)
            row.label(text=label)
            row.label(text=value)


class TETRAQUAD_PT_screenshot(_Sidebar, bpy.types.Panel):
    bl_idname = "TETRAQUAD_PT_screenshot"
    bl_label = "Screenshot"
    bl_parent_id = "TETRAQUAD_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = _split_layout(self)
        settings = context.scene.tetraquad_screenshot
        for field in ("filepath", "width", "height", "use_scene_camera", "composite_scene"):
            layout.prop(settings, field)


CLASSES = (
    TETRAQUAD_PT_main,
    TETRAQUAD_PT_build,
    TETRAQUAD_PT_display,
    TETRAQUAD_PT_surface,
    TETRAQUAD_PT_statistics,
    TETRAQUAD_PT_screenshot,
)
