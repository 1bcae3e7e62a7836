"""The viewport handler's side: which objects it draws, its GPU cache and its updates.

Draw handlers never fire in background mode, so the tests call the same pieces the
callback calls (``visible_items`` + the shared ``draw``) inside an offscreen buffer."""

from __future__ import annotations

import bpy
import numpy as np
import pytest
from mathutils import Matrix

from tetraquads import storage
from tetraquads.core import camera
from tetraquads.core import quadric as q
from tetraquads.core.raycast import raycast
from tetraquads.core.tetraquad import constant_tetraquad
from tetraquads.shaders import viewport

pytestmark = pytest.mark.gpu

SIZE = 64


@pytest.fixture
def sphere_tq():
    return constant_tetraquad(q.sphere((0.0, 0.0, 0.0), 0.6), n=4, jitter=0.15)


def render_view(V, P, items):
    from tetraquads.shaders.offscreen import render_offscreen

    return render_offscreen(items, V, P, SIZE, SIZE)


def test_handler_and_app_handlers_are_registered():
    names = {fn.__name__ for fn in bpy.app.handlers.load_post}
    assert "_on_load_post" in names
    assert viewport._on_undo_redo in bpy.app.handlers.undo_post
    assert viewport._on_depsgraph_update in bpy.app.handlers.depsgraph_update_post
    assert viewport._handle is not None


def test_visible_objects_drawn_with_their_world_matrices(gpu_ready, sphere_tq):
    a = storage.create_tetraquad_object(bpy.context.scene, sphere_tq, "A", Matrix.Translation((-0.8, 0, 0)))
    b = bpy.data.objects.new("B", a.data)  # linked duplicate
    b.matrix_world = Matrix.Translation((0.8, 0, 0.2)) @ Matrix.Diagonal((0.7, 0.7, 0.7, 1.0))
    bpy.context.scene.collection.objects.link(b)
    hidden = bpy.data.objects.new("Hidden", a.data)
    bpy.context.scene.collection.objects.link(hidden)
    hidden.hide_set(True)
    plain = bpy.data.objects.new("Plain", bpy.data.meshes.new("Plain"))
    bpy.context.scene.collection.objects.link(plain)
    bpy.context.view_layer.update()

    items = viewport.visible_items(bpy.context)
    assert len(items) == 2  # A and B; not the hidden one nor the plain mesh
    assert items[0][0] is items[1][0]  # one upload for the shared mesh
    assert viewport.gpu_memory_bytes(a) == items[0][0].nbytes > 0
    assert viewport.gpu_memory_bytes(plain) == 0

    V = camera.look_at((0.0, -4.0, 1.0), (0, 0, 0))
    P = camera.perspective(np.radians(45), 1.0, 1.0, 8.0)
    _, depth = render_view(V, P, items)
    ref_a = raycast(sphere_tq, V, P, SIZE, SIZE, model_matrix=np.array(a.matrix_world))
    ref_b = raycast(sphere_tq, V, P, SIZE, SIZE, model_matrix=np.array(b.matrix_world))
    ref = np.minimum(ref_a.depth, ref_b.depth)
    assert np.mean((depth < 1) != (ref < 1)) < 0.005
    both = (depth < 1) & (ref < 1)
    assert np.median(np.abs(depth[both] - ref[both])) < 1e-5


def test_collection_instances_drawn_with_the_instance_matrix(gpu_ready, sphere_tq):
    parts = bpy.data.collections.new("Parts")  # not linked to the scene: seen only through the instance
    a = storage.create_tetraquad_object(parts, sphere_tq, "A", Matrix.Translation((0.3, 0.0, 0.0)))
    empty = bpy.data.objects.new("Instance", None)
    empty.instance_type = "COLLECTION"
    empty.instance_collection = parts
    empty.matrix_world = Matrix.Translation((-0.5, 0.2, 0.1)) @ Matrix.Rotation(0.4, 4, "Z")
    bpy.context.scene.collection.objects.link(empty)
    bpy.context.view_layer.update()

    items = viewport.visible_items(bpy.context)
    assert len(items) == 1
    model = np.array(empty.matrix_world) @ np.array(a.matrix_world)
    assert np.allclose(np.array(items[0][1]), model, atol=1e-6)
    V = camera.look_at((0.0, -4.0, 1.0), (0, 0, 0))
    P = camera.perspective(np.radians(45), 1.0, 1.0, 8.0)
    _, depth = render_view(V, P, items)
    ref = raycast(sphere_tq, V, P, SIZE, SIZE, model_matrix=model)
    assert np.mean((depth < 1) != ref.hit) < 0.005
    both = (depth < 1) & ref.hit
    assert both.sum() > 100 and np.median(np.abs(depth[both] - ref.depth[both])) < 1e-5

    empty.hide_set(True)  # hiding the instancer hides its instances
    bpy.context.view_layer.update()
    assert viewport.visible_items(bpy.context) == []


def test_cache_rebuilt_on_data_change_and_freed_on_delete(gpu_ready, sphere_tq):
    obj = storage.create_tetraquad_object(bpy.context.scene, sphere_tq, "T")
    bpy.context.view_layer.update()
    first = viewport.visible_items(bpy.context)[0][0]
    again = viewport.visible_items(bpy.context)[0][0]
    assert again is first  # cached

    bigger = constant_tetraquad(q.sphere((0.0, 0.0, 0.0), 0.8), n=5)
    storage.tetraquad_to_mesh(bigger, mesh=obj.data)
    obj.data.update()
    bpy.context.view_layer.update()
    rebuilt = viewport.visible_items(bpy.context)[0][0]
    assert rebuilt is not first and rebuilt.n_tets == bigger.n_tets
    assert first.nbytes == 0  # the old upload was freed

    key = int(obj.data.session_uid)
    mesh = obj.data
    bpy.data.objects.remove(obj)
    bpy.data.meshes.remove(mesh)
    bpy.context.view_layer.update()
    assert key not in viewport._cache


def test_display_settings_and_moves_keep_the_upload(gpu_ready, sphere_tq):
    """Blender reports a geometry update for every add-on property change: the
    fingerprint check keeps the upload (and the new settings are drawn)."""
    obj = storage.create_tetraquad_object(bpy.context.scene, sphere_tq, "T")
    bpy.context.view_layer.update()
    first = viewport.visible_items(bpy.context)[0][0]
    for name, value in [("color", (0.2, 0.5, 0.9, 1.0)), ("newton_iterations", 6), ("shading", "NORMAL"),
                        ("show_wireframe", True)]:
        setattr(obj.tetraquad_display, name, value)
        bpy.context.view_layer.update()
        assert viewport._dirty  # Blender did report an update of the data ...
        data, _, settings = viewport.visible_items(bpy.context)[0]
        assert data is first and data.nbytes > 0  # ... and the upload was kept
        assert getattr(settings, name) == (pytest.approx(value) if name == "color" else value)
    obj.location = (0.5, 0.0, 0.0)
    bpy.context.view_layer.update()
    assert viewport.visible_items(bpy.context)[0][0] is first


def test_undo_keeps_unchanged_uploads_and_rebuilds_changed_ones(gpu_ready, sphere_tq):
    """A real undo stack: undoing a display change keeps the upload; undoing a geometry
    change uploads the restored data."""
    obj = storage.create_tetraquad_object(bpy.context.scene, sphere_tq, "T")
    bpy.context.view_layer.update()
    first = viewport.visible_items(bpy.context)[0][0]
    window = bpy.context.window_manager.windows[0]
    with bpy.context.temp_override(window=window, screen=window.screen):
        bpy.ops.ed.undo_push(message="start")  # background mode: start the undo stack
        bpy.data.objects["T"].tetraquad_display.color = (0.1, 0.9, 0.1, 1.0)
        bpy.ops.ed.undo_push(message="colour")
        assert bpy.ops.ed.undo() == {"FINISHED"}
        assert tuple(bpy.data.objects["T"].tetraquad_display.color)[1] != pytest.approx(0.9)
        assert viewport.visible_items(bpy.context)[0][0] is first

        bigger = constant_tetraquad(q.sphere((0.0, 0.0, 0.0), 0.8), n=5)
        storage.tetraquad_to_mesh(bigger, mesh=bpy.data.objects["T"].data)
        bpy.data.objects["T"].data.update()
        bpy.ops.ed.undo_push(message="geometry")
        bpy.context.view_layer.update()
        assert viewport.visible_items(bpy.context)[0][0].n_tets == bigger.n_tets
        assert bpy.ops.ed.undo() == {"FINISHED"}
        restored = viewport.visible_items(bpy.context)[0][0]
        assert restored.n_tets == sphere_tq.n_tets and restored.nbytes > 0
        assert bpy.ops.ed.redo() == {"FINISHED"}
        assert viewport.visible_items(bpy.context)[0][0].n_tets == bigger.n_tets


def test_broken_data_reported_once_and_retried_when_it_changes(gpu_ready, sphere_tq, capsys):
    obj = storage.create_tetraquad_object(bpy.context.scene, sphere_tq, "Broken")
    obj.data.vertices[0].co = (float("nan"), 0.0, 0.0)
    bpy.context.view_layer.update()
    assert viewport.visible_items(bpy.context) == []
    for _ in range(3):  # redraws and display changes of the same broken data: silent
        obj.tetraquad_display.newton_iterations += 1
        bpy.context.view_layer.update()
        assert viewport.visible_items(bpy.context) == []
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "cannot draw" in ln]
    assert len(lines) == 1 and "'Broken'" in lines[0] and "NaN" in lines[0]
    storage.tetraquad_to_mesh(sphere_tq, mesh=obj.data)  # repaired
    obj.data.update()
    bpy.context.view_layer.update()
    items = viewport.visible_items(bpy.context)
    assert len(items) == 1 and items[0][0].n_tets == sphere_tq.n_tets


def test_undo_checks_the_data_load_and_unregister_free_everything(gpu_ready, sphere_tq):
    obj = storage.create_tetraquad_object(bpy.context.scene, sphere_tq, "T")
    bpy.context.view_layer.update()
    data = viewport.visible_items(bpy.context)[0][0]
    viewport._on_undo_redo(bpy.context.scene)
    assert viewport.visible_items(bpy.context)[0][0] is data  # same data: kept
    other = constant_tetraquad(q.sphere((0.0, 0.0, 0.0), 0.8), n=5)
    storage.tetraquad_to_mesh(other, mesh=obj.data)  # as if an undo step restored other data
    viewport._on_undo_redo(bpy.context.scene)
    rebuilt = viewport.visible_items(bpy.context)[0][0]
    assert rebuilt is not data and data.nbytes == 0 and rebuilt.n_tets == other.n_tets
    bpy.ops.wm.read_homefile(use_empty=True)  # load_post
    assert viewport._cache == {}
    storage.create_tetraquad_object(bpy.context.scene, sphere_tq, "T")
    items = viewport.visible_items(bpy.context)
    from tetraquads.shaders import draw, offscreen, program

    offscreen.render_offscreen(items, np.eye(4), camera.perspective(0.8, 1.0, 0.1, 10.0), 16, 16)
    assert draw._hit_targets and program._cache  # render targets and programs cached
    viewport.unregister()
    try:
        assert viewport._cache == {} and viewport._handle is None
        assert draw._hit_targets == {} and draw._flush_target == [] and program._cache == {}
        assert viewport._on_depsgraph_update not in bpy.app.handlers.depsgraph_update_post
    finally:
        viewport.register()
    assert viewport._handle is not None


def test_display_settings_from_object(sphere_tq):
    from tetraquads.shaders.settings import DisplaySettings

    obj = storage.create_tetraquad_object(bpy.context.scene, sphere_tq, "T")
    obj.tetraquad_display.shading = "NORMAL"
    obj.tetraquad_display.newton_iterations = 7
    obj.tetraquad_display.color = (0.1, 0.2, 0.3, 1.0)
    s = DisplaySettings.from_object(obj)
    assert s.shading == "NORMAL" and s.newton_iterations == 7
    assert s.color == pytest.approx((0.1, 0.2, 0.3, 1.0))
    assert DisplaySettings.from_object(object()) == DisplaySettings()
