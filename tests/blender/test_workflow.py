"""The user's workflow end to end, through bpy.ops only: import a scanned point cloud
that has no normals, build TetraQuads from it, convert to a mesh, export the .npz and
import it back identically, render a screenshot, save and reopen the .blend."""

from __future__ import annotations

import bpy
import numpy as np
import pytest

from tetraquads import storage
from tetraquads.core.io import load_npz


def _ellipsoid_scan(n: int, radii, centre, seed: int = 7) -> np.ndarray:
    """Points on an ellipsoid surface (what a scanner gives: positions only)."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.asarray(centre) + u * np.asarray(radii)


def _names() -> set[str]:
    return {o.name for o in bpy.data.objects}


def test_scan_to_tetraquad_to_mesh_export_and_screenshot(tmp_path, gpu_ready, capfd):
    radii, centre = np.array([1.2, 0.8, 0.6]), np.array([3.0, -2.0, 1.0])
    scan = tmp_path / "scan.xyz"
    np.savetxt(scan, _ellipsoid_scan(6000, radii, centre))

    capfd.readouterr()
    assert bpy.ops.tetraquad.import_file(filepath=str(scan)) == {"FINISHED"}
    assert "normals" in capfd.readouterr().out  # the estimated-normals warning
    cloud = bpy.context.active_object
    assert cloud.type == "MESH" and len(cloud.data.polygons) == 0
    assert "tq_normal" in cloud.data.attributes

    cloud.tetraquad_build.resolution = 0.04
    assert bpy.ops.tetraquad.build() == {"FINISHED"}
    tq_obj = bpy.context.active_object
    assert storage.is_tetraquad(tq_obj) and tq_obj.name == f"{cloud.name}_TetraQuad"
    tq = storage.object_to_tetraquad(tq_obj)
    # the zero set is the scanned ellipsoid (world = object space here)
    probe = centre + np.array([[radii[0], 0, 0], [0, radii[1], 0], [0, 0, -radii[2]]])
    assert np.abs(tq.field(probe)).max() < 0.02
    inside = tq.field(centre + 0.93 * (probe - centre))
    assert (inside < 0).all()

    assert bpy.ops.tetraquad.convert_to_mesh() == {"FINISHED"}
    surface = bpy.context.active_object
    assert surface.type == "MESH" and not storage.is_tetraquad(surface)
    v = np.array([surface.matrix_world @ x.co for x in surface.data.vertices])
    r = np.linalg.norm((v - centre) / radii, axis=1)
    assert len(v) > 500 and np.abs(r - 1.0).max() < 0.05

    out = tmp_path / "result.npz"
    bpy.context.view_layer.objects.active = tq_obj
    assert bpy.ops.tetraquad.export_npz(filepath=str(out)) == {"FINISHED"}
    before = _names()
    assert bpy.ops.tetraquad.import_file(filepath=str(out)) == {"FINISHED"}
    again = bpy.data.objects[(_names() - before).pop()]
    back = storage.object_to_tetraquad(again)
    assert np.array_equal(back.vertices, tq.vertices) and np.array_equal(back.tets, tq.tets)
    assert np.array_equal(back.quadrics, tq.quadrics)
    assert np.array_equal(load_npz(out).tetraquad.quadrics, tq.quadrics)

    shot = tmp_path / "shot.png"
    assert bpy.ops.tetraquad.render_screenshot(filepath=str(shot), width=96, height=72, use_scene_camera=False) == {"FINISHED"}
    img = bpy.data.images.load(str(shot))
    px = np.array(img.pixels[:]).reshape(72, 96, 4)
    assert 0.05 < (px[..., 3] > 0.5).mean() < 0.9  # the surface, on a transparent background

    name = tq_obj.name
    blend = tmp_path / "work.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    reopened = storage.object_to_tetraquad(bpy.data.objects[name])
    assert np.array_equal(reopened.quadrics, tq.quadrics)


def test_failed_import_leaves_the_scene_as_it_was(tmp_path):
    bpy.ops.mesh.primitive_cube_add()
    before = (_names(), {m.name for m in bpy.data.meshes})
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(RuntimeError) as err:
        bpy.ops.tetraquad.import_file(filepath=str(bad))
    message = str(err.value).strip()
    assert "broken.npz" in message and len(message.splitlines()) == 1
    assert (_names(), {m.name for m in bpy.data.meshes}) == before


def _undo_context():
    window = bpy.context.window_manager.windows[0]
    return bpy.context.temp_override(window=window, screen=window.screen)


def test_undo_of_import_and_convert(tmp_path):
    from tetraquads.core import quadric as q
    from tetraquads.core.io import save_npz
    from tetraquads.core.tetraquad import constant_tetraquad

    path = tmp_path / "ball.npz"
    save_npz(path, constant_tetraquad(q.sphere((0, 0, 0), 0.5), n=3))
    with _undo_context():
        bpy.ops.ed.undo_push(message="start")  # background mode: start the undo stack
        assert bpy.ops.tetraquad.import_file("EXEC_DEFAULT", True, filepath=str(path)) == {"FINISHED"}
        assert "ball" in bpy.data.objects
        assert bpy.ops.tetraquad.convert_to_mesh("EXEC_DEFAULT", True) == {"FINISHED"}
        after_convert = _names()
        assert len(after_convert) == 2
        assert bpy.ops.ed.undo() == {"FINISHED"}
        assert _names() == {"ball"}
        assert bpy.ops.ed.undo() == {"FINISHED"}
        assert _names() == set()
        assert bpy.ops.ed.redo() == {"FINISHED"}
        assert bpy.ops.ed.redo() == {"FINISHED"}
        assert _names() == after_convert
        assert storage.is_tetraquad(bpy.data.objects["ball"])
