"""Properties (object, scene, window manager, preferences) and the sidebar panel."""

from __future__ import annotations

import bpy
import pytest

import tetraquads
from tetraquads import properties, storage, ui
from tetraquads.core import quadric
from tetraquads.core.tetraquad import constant_tetraquad
from tetraquads.ui import panel

DISPLAY = {
    "color": "FLOAT",
    "shading": "ENUM",
    "normal_mode": "ENUM",
    "show_wireframe": "BOOLEAN",
    "wire_color": "FLOAT",
    "newton_iterations": "INT",
    "bisection_iterations": "INT",
}
BUILD = (
    "resolution", "samples", "method", "seed", "value_weight", "gradient_weight",
    "smoothness_weight", "refinement_steps", "max_tets", "max_memory",
)
SCREENSHOT = ("filepath", "width", "height", "use_scene_camera", "composite_scene")


def rna(owner, name):
    return owner.bl_rna.properties[name]


def sphere_object(name="Ball"):
    obj = storage.create_tetraquad_object(bpy.context, constant_tetraquad(quadric.sphere((0, 0, 0), 0.5), n=3), name)
    bpy.context.view_layer.objects.active = obj
    return obj


# ---------------------------------------------------------------------------------------
# properties


def test_display_properties():
    group = rna(bpy.types.Object, "tetraquad_display").fixed_type
    for name, kind in DISPLAY.items():
        assert group.properties[name].type == kind, name
    color = group.properties["color"]
    assert (color.subtype, color.array_length) == ("COLOR_GAMMA", 4)
    r, g, b, a = color.default_array
    assert 0.6 < min(r, g, b) and max(r, g, b) < 0.95 and r >= b and a == 1.0  # warm light grey
    assert group.properties["wire_color"].array_length == 4
    assert {i.identifier for i in group.properties["shading"].enum_items} == {"PHONG", "NORMAL", "FIELD"}
    assert {i.identifier for i in group.properties["normal_mode"].enum_items} == {"SMOOTH", "GRADIENT", "BLENDED"}
    assert group.properties["normal_mode"].default == "SMOOTH"  # continuous across tet faces
    # the numbers a .blend stores: files saved before SMOOTH existed hold 0 or 1
    assert {i.identifier: i.value for i in group.properties["normal_mode"].enum_items} == {
        "GRADIENT": 0, "BLENDED": 1, "SMOOTH": 2}
    tips = {i.identifier: i.description for i in group.properties["normal_mode"].enum_items}
    assert "continuous across tet faces" in tips["SMOOTH"] and "seams" in tips["GRADIENT"]
    assert "smooth across" not in tips["GRADIENT"].lower()
    newton = group.properties["newton_iterations"]
    assert (newton.default, newton.hard_min, newton.hard_max) == (4, 0, 16)
    bisect = group.properties["bisection_iterations"]
    assert (bisect.default, bisect.hard_min, bisect.hard_max) == (8, 1, 32)


def test_display_properties_are_the_draws_settings():
    """One list of display settings: the property group has DisplaySettings' fields, in
    its order, with its defaults and its enum values."""
    from tetraquads.shaders.settings import DISPLAY_FIELDS, NORMAL_MODES, SHADINGS, DisplaySettings

    group = rna(bpy.types.Object, "tetraquad_display").fixed_type
    names = [p.identifier for p in group.properties if p.identifier not in ("rna_type", "name")]
    assert tuple(names) == DISPLAY_FIELDS
    default = DisplaySettings()
    for name in DISPLAY_FIELDS:
        prop = group.properties[name]
        value = tuple(prop.default_array) if getattr(prop, "is_array", False) else prop.default
        expected = getattr(default, name)
        assert value == pytest.approx(expected) if isinstance(expected, tuple) else value == expected, name
    assert tuple(i.identifier for i in group.properties["shading"].enum_items) == SHADINGS
    assert tuple(i.identifier for i in group.properties["normal_mode"].enum_items) == NORMAL_MODES


def test_normal_mode_of_saved_files_is_kept(tmp_path):
    """A .blend stores an enum as its number: a file that stored GRADIENT (0) or BLENDED
    (1) keeps it after a save and a reopen, and reads the same as the draw's settings; an
    object that never set the mode gets the default, the smooth gradient."""
    from tetraquads.shaders.settings import DisplaySettings

    objs = {mode: sphere_object(f"Ball_{mode}") for mode in ("GRADIENT", "BLENDED", "UNSET")}
    objs["GRADIENT"].tetraquad_display.normal_mode = "GRADIENT"
    objs["BLENDED"].tetraquad_display["normal_mode"] = 1  # the raw number an older file holds
    path = tmp_path / "modes.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    read = {mode: bpy.data.objects[f"Ball_{mode}"] for mode in objs}
    assert read["GRADIENT"].tetraquad_display.normal_mode == "GRADIENT"
    assert read["BLENDED"].tetraquad_display.normal_mode == "BLENDED"
    assert read["UNSET"].tetraquad_display.normal_mode == "SMOOTH"
    assert [DisplaySettings.from_object(read[m]).normal_mode for m in objs] == ["GRADIENT", "BLENDED", "SMOOTH"]


def test_display_values_clamp_and_redraw_callback_runs():
    obj = sphere_object()
    d = obj.tetraquad_display
    d.newton_iterations = 99
    assert d.newton_iterations == 16
    d.bisection_iterations = 0
    assert d.bisection_iterations == 1
    d.shading = "NORMAL"
    d.color = (0.1, 0.2, 0.3, 0.4)
    assert tuple(round(c, 5) for c in d.color) == (0.1, 0.2, 0.3, 0.4)
    with pytest.raises(TypeError):
        d.shading = "SHINY"


def test_build_properties_defaults():
    obj = bpy.data.objects.new("Holder", None)
    b = obj.tetraquad_build
    # the panel's defaults are the core's (batch.py builds with the same ones)
    from tetraquads.core.params import BuildParams

    core = BuildParams()
    assert b.resolution == pytest.approx(core.tets.resolution)
    assert b.samples == core.sampling.samples == 100_000
    assert b.method == core.fit.method.upper()
    assert b.gradient_weight == pytest.approx(core.fit.gradient_weight)
    assert b.refinement_steps == core.fit.refinement_steps
    assert {i.identifier for i in rna(b, "method").enum_items} == {"LOCAL", "GLOBAL"}
    assert set(b.as_dict()) == set(BUILD)
    assert set(properties.BUILD_FIELDS) == set(BUILD)


def test_screenshot_properties():
    s = bpy.context.scene.tetraquad_screenshot
    assert {p.identifier for p in s.bl_rna.properties} >= set(SCREENSHOT)
    assert rna(s, "filepath").subtype == "FILE_PATH"
    # '//' paths (the default) are declared blend-relative where Blender has the flag
    if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties:
        op = bpy.ops.tetraquad.render_screenshot.get_rna_type().properties["filepath"]
        assert rna(s, "filepath").is_path_supports_blend_relative and op.is_path_supports_blend_relative
    assert s.width > 0 and s.height > 0 and isinstance(s.use_scene_camera, bool)


def test_window_manager_progress_is_idle_by_default():
    wm = bpy.context.window_manager
    assert wm.tetraquad_progress == -1.0
    assert wm.tetraquad_progress_text == ""
    assert panel.build_progress(bpy.context) is None
    wm.tetraquad_progress = 0.25
    wm.tetraquad_progress_text = "Fitting quadrics"
    try:
        assert panel.build_progress(bpy.context) == (0.25, "Fitting quadrics")
        wm.tetraquad_progress_text = ""
        assert panel.build_progress(bpy.context) == (0.25, "25 %")
    finally:
        wm.tetraquad_progress = -1.0


def test_settings_are_saved_in_the_blend(tmp_path):
    obj = sphere_object("Saved")
    obj.tetraquad_display.shading = "FIELD"
    obj.tetraquad_display.newton_iterations = 7
    obj.tetraquad_build.method = "GLOBAL"
    obj.tetraquad_build.samples = 12345
    bpy.context.scene.tetraquad_screenshot.width = 333
    path = tmp_path / "settings.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    obj = bpy.data.objects["Saved"]
    assert (obj.tetraquad_display.shading, obj.tetraquad_display.newton_iterations) == ("FIELD", 7)
    assert (obj.tetraquad_build.method, obj.tetraquad_build.samples) == ("GLOBAL", 12345)
    assert bpy.context.scene.tetraquad_screenshot.width == 333


def test_preferences_and_defaults():
    prefs_cls = properties.preferences.TETRAQUAD_AP_preferences
    assert prefs_cls.is_registered
    assert prefs_cls.bl_idname == tetraquads.__name__ == "tetraquads"
    for field in BUILD:
        assert field in prefs_cls.bl_rna.properties, field
    # registered directly (not enabled through the preferences) there is no entry: the
    # static defaults apply
    expected = {f: spec["default"] for f, spec in properties.BUILD_FIELDS.items()}
    if properties.addon_preferences() is None:
        assert properties.build_defaults() == expected
    obj = bpy.data.objects.new("Holder", None)
    bpy.context.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.tetraquad_build.samples = 5
    obj.tetraquad_build.method = "GLOBAL"
    assert bpy.ops.tetraquad.reset_build_settings() == {"FINISHED"}
    assert obj.tetraquad_build.samples == properties.build_defaults()["samples"]
    assert obj.tetraquad_build.method == properties.build_defaults()["method"]


def test_reset_build_settings_polls():
    bpy.context.view_layer.objects.active = None
    with pytest.raises(RuntimeError, match="No active object"):
        bpy.ops.tetraquad.reset_build_settings()


def test_preferences_when_enabled_as_addon():
    """Enabled through Blender's add-on system, the preferences exist under the package
    name and supply the defaults."""
    addons = bpy.context.preferences.addons
    if "tetraquads" in addons:
        pytest.skip("already enabled by another test")
    entry = addons.new()
    entry.module = "tetraquads"
    try:
        prefs = properties.addon_preferences()
        assert prefs is not None and isinstance(prefs, properties.preferences.TETRAQUAD_AP_preferences)
        prefs.samples = 4321
        prefs.method = "GLOBAL"
        assert properties.build_defaults()["samples"] == 4321
        obj = bpy.data.objects.new("Holder", None)
        properties.apply_build_defaults(obj.tetraquad_build)
        assert (obj.tetraquad_build.samples, obj.tetraquad_build.method) == (4321, "GLOBAL")
    finally:
        addons.remove(entry)
    assert properties.addon_preferences() is None


# ---------------------------------------------------------------------------------------
# panel


def test_panels_are_registered_in_the_sidebar():
    main = bpy.types.TETRAQUAD_PT_main
    assert (main.bl_space_type, main.bl_region_type, main.bl_category) == ("VIEW_3D", "UI", "TetraQuad")
    for name in ("build", "display", "surface", "statistics", "screenshot"):
        sub = getattr(bpy.types, f"TETRAQUAD_PT_{name}")
        assert sub.bl_parent_id == "TETRAQUAD_PT_main" and sub.bl_category == "TetraQuad"


def test_surface_mesh_settings_reach_the_extraction_operators():
    from types import SimpleNamespace

    from tetraquads.core.extract import DEFAULT_SUBDIVISIONS

    obj = sphere_object()
    settings = obj.tetraquad_surface
    assert settings.mesh_subdivisions == DEFAULT_SUBDIVISIONS and settings.mesh_crop is False
    assert bpy.ops.tetraquad.convert_to_mesh.get_rna_type().properties["subdivisions"].default == DEFAULT_SUBDIVISIONS
    assert bpy.ops.tetraquad.export_mesh.get_rna_type().properties["crop"].default is False
    settings.mesh_subdivisions, settings.mesh_crop = 3, True
    op = SimpleNamespace(subdivisions=None, crop=None)
    panel.apply_mesh_settings(op, settings)
    assert (op.subdivisions, op.crop) == (3, True)
    assert bpy.types.TETRAQUAD_PT_surface.poll(bpy.context)
    bpy.context.view_layer.objects.active = None
    assert not bpy.types.TETRAQUAD_PT_surface.poll(bpy.context)


def test_panel_buttons_follow_registration():
    buttons = {b.idname: b for b in panel.panel_buttons()}
    assert set(buttons) == {"tetraquad.build", "tetraquad.rebuild", "tetraquad.convert_to_mesh", "tetraquad.render_screenshot"}
    for idname, button in buttons.items():
        module, _, name = idname.partition(".")
        registered = True
        try:
            getattr(getattr(bpy.ops, module), name).get_rna_type()
        except KeyError:
            registered = False
        assert button.available == registered, idname
    assert buttons["tetraquad.convert_to_mesh"].available
    assert not panel.operator_available("tetraquad.no_such_operator")


def test_panel_polls_depend_on_the_active_object():
    ctx = bpy.context
    ctx.view_layer.objects.active = None
    assert not bpy.types.TETRAQUAD_PT_build.poll(ctx)
    assert not bpy.types.TETRAQUAD_PT_display.poll(ctx)
    bpy.ops.mesh.primitive_cube_add()
    assert bpy.types.TETRAQUAD_PT_build.poll(ctx)
    assert not bpy.types.TETRAQUAD_PT_statistics.poll(ctx)
    sphere_object()
    assert bpy.types.TETRAQUAD_PT_display.poll(ctx) and bpy.types.TETRAQUAD_PT_statistics.poll(ctx)
    # the convert button greys out with a reason on a plain mesh
    bpy.ops.mesh.primitive_cube_add()
    assert not bpy.ops.tetraquad.convert_to_mesh.poll()


def test_statistics_of_a_tetraquad():
    obj = sphere_object()
    storage.set_metadata(obj, {"residual": 0.00123, "build_seconds": 2.5, "source_object": "Bunny"})
    rows = dict(panel.statistics(obj))
    assert rows["Tets"] == f"{len(obj.data.polygons):,}" == f"{6 * 27:,}"
    assert rows["Vertices"] == f"{4 ** 3:,}"
    assert rows["Residual"] == "0.00123"
    assert rows["Build Time"] == "2.50 s"
    assert rows["Source"] == "Bunny"
    assert rows["GPU Memory"] == "n/a" or rows["GPU Memory"].split()[-1] in {"B", "KiB", "MiB", "GiB"}
    storage.set_metadata(obj, {})
    rows = dict(panel.statistics(obj))
    assert rows["Residual"] == "n/a" and rows["Build Time"] == "n/a" and "Source" not in rows
    bpy.ops.mesh.primitive_cube_add()
    assert panel.statistics(bpy.context.active_object) == []
    assert panel.statistics(None) == []


def test_format_bytes():
    assert panel.format_bytes(512) == "512 B"
    assert panel.format_bytes(2048) == "2.0 KiB"
    assert panel.format_bytes(3 * 1024**2) == "3.0 MiB"
    assert panel.format_bytes(5 * 1024**4) == "5120.0 GiB"


# ---------------------------------------------------------------------------------------
# registration of these parts


def _our_state():
    props = [
        f"{owner.__name__}.{p}"
        for owner in (bpy.types.Object, bpy.types.Scene, bpy.types.WindowManager)
        for p in ("tetraquad_display", "tetraquad_build", "tetraquad_screenshot", "tetraquad_progress", "tetraquad_progress_text")
        if p in owner.bl_rna.properties
    ]
    classes = [c.__name__ for c in properties.CLASSES + ui.CLASSES if getattr(c, "is_registered", False)]
    menus = [
        f.__name__
        for m in (bpy.types.TOPBAR_MT_file_import, bpy.types.TOPBAR_MT_file_export)
        for f in m._dyn_ui_initialize()
        if f.__name__ in ("menu_import", "menu_export")
    ]
    return props, classes, menus


def test_register_unregister_register_of_properties_and_ui():
    props, classes, menus = _our_state()
    assert len(props) == 5 and len(classes) == len(properties.CLASSES + ui.CLASSES) and menus == ["menu_import", "menu_export"]
    try:
        tetraquads.unregister()
        assert _our_state() == ([], [], [])
        for name in ("TETRAQUAD_PT_main", "TETRAQUAD_PG_display", "TETRAQUAD_PG_build", "TETRAQUAD_OT_import_file"):
            assert not hasattr(bpy.types, name), name
        assert not properties.preferences.TETRAQUAD_AP_preferences.is_registered
    finally:
        tetraquads.register()
    tetraquads.register()  # idempotent
    properties.register()
    ui.register()
    assert _our_state() == (props, classes, menus)
    obj = bpy.data.objects.new("After", None)
    assert obj.tetraquad_display.newton_iterations == 4


class _RecordingLayout:
    """Stands in for the UILayout Blender passes to ``Panel.draw`` (panels cannot be
    drawn in background mode): records each container and the labels put in it, in
    order, so the test sees which label ends up beside which value."""

    def __init__(self, kind="root"):
        self.kind, self.items = kind, []

    def _child(self, kind):
        child = _RecordingLayout(kind)
        self.items.append(child)
        return child

    def column(self, **_):
        return self._child("column")

    def row(self, **_):
        return self._child("row")

    def split(self, **_):
        return self._child("split")

    def grid_flow(self, columns=0, **_):
        return self._child(f"grid_flow:{columns}")

    def label(self, text="", **_):
        self.items.append(text)


def _label_rows(layout):
    """The rows a reader sees: each split/row container's labels, left to right.  A
    ``grid_flow`` with ``columns=2`` fills column by column, as Blender lays it out."""
    rows = []
    for item in layout.items:
        if isinstance(item, str):
            rows.append([item])
        elif item.kind.startswith("grid_flow:"):
            labels = [x for x in item.items if isinstance(x, str)]
            half = (len(labels) + 1) // 2
            left, right = labels[:half], labels[half:]
            rows += [[a] + ([right[i]] if i < len(right) else []) for i, a in enumerate(left)]
        elif item.kind in ("split", "row") and all(isinstance(x, str) for x in item.items):
            rows.append(list(item.items))
        else:
            rows += _label_rows(item)
    return rows


@pytest.mark.parametrize("n_rows", [1, 2, 3, 5, 6])
def test_statistics_panel_pairs_each_label_with_its_value(n_rows, monkeypatch):
    fake_rows = [(f"label {k}", f"value {k}") for k in range(n_rows)]
    monkeypatch.setattr(panel, "statistics", lambda obj: fake_rows)
    layout = _RecordingLayout()
    holder = type("PanelSelf", (), {"layout": layout})()
    panel.TETRAQUAD_PT_statistics.draw(holder, bpy.context)
    assert _label_rows(layout) == [list(r) for r in fake_rows]
