"""bpy.ops.tetraquad.build / rebuild in background mode (synchronous execute), the child
process job the UI uses, undo, and every bad input.

Shapes are made here (an icosphere, a box with an Array modifier, a point cloud on a
sphere); build settings are small (few samples, coarse resolution) so each build takes
a second or two.  Geometry is checked against the analytic shape: the extracted zero set
of the fitted TetraQuad must lie near the sphere the input approximates.
"""

from __future__ import annotations

import time

import bpy
import numpy as np
import pytest
from mathutils import Euler, Matrix

from tetraquads import storage
from tetraquads.core.extract import extract_zero_set
from tetraquads.operators import build as build_op

FAST = dict(samples=2000, resolution=0.15, refinement_steps=0, method="LOCAL", seed=3)


def fast_settings(obj, **overrides):
    for key, value in {**FAST, **overrides}.items():
        setattr(obj.tetraquad_build, key, value)


def ico_sphere(name="Ico", radius=1.0, location=(0.0, 0.0, 0.0), collection=None):
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=radius, location=location)
    obj = bpy.context.active_object
    obj.name = name
    if collection is not None:
        for c in list(obj.users_collection):
            c.objects.unlink(obj)
        collection.objects.link(obj)
        bpy.context.view_layer.objects.active = obj
    fast_settings(obj)
    return obj


def mesh_object(name, vertices, faces=()):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(map(float, v)) for v in vertices], [], [tuple(map(int, f)) for f in faces])
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    fast_settings(obj)
    return obj


def zero_set_radii(obj):
    tq = storage.object_to_tetraquad(obj)
    verts, faces = extract_zero_set(tq)
    assert len(faces) > 100
    return np.linalg.norm(verts, axis=1), tq


def tetraquad_names():
    return sorted(o.name for o in bpy.data.objects if storage.is_tetraquad(o))


# ---------------------------------------------------------------------------------------
# build


def test_build_creates_object_next_to_source_with_stats(capfd):
    coll = bpy.data.collections.new("Scans")
    bpy.context.scene.collection.children.link(coll)
    src = ico_sphere("Ico", radius=1.0, collection=coll)
    src.matrix_world = Matrix.Translation((2.0, -1.0, 0.5)) @ Euler((0.3, 0.2, 1.0)).to_matrix().to_4x4() @ Matrix.Scale(1.5, 4)
    capfd.readouterr()
    assert bpy.ops.tetraquad.build() == {"FINISHED"}
    out = capfd.readouterr().out
    obj = bpy.data.objects["Ico_TetraQuad"]
    assert storage.is_tetraquad(obj)
    assert [c.name for c in obj.users_collection] == ["Scans"]
    assert np.allclose(np.array(obj.matrix_world), np.array(src.matrix_world), atol=1e-6)
    assert bpy.context.active_object == obj and obj.select_get() and not src.select_get()
    # object space: the zero set is the unit sphere the icosphere approximates
    radii, tq = zero_set_radii(obj)
    assert abs(np.median(radii) - 1.0) < 0.02 and radii.min() > 0.9 and radii.max() < 1.08
    # inside / outside, near the surface where the band of tetrahedra is
    inside, outside = tq.field(np.array([[0.95, 0.0, 0.0], [1.05, 0.0, 0.0]]))
    assert inside < 0 < outside
    meta = storage.get_metadata(obj)
    assert meta["source_object"] == "Ico"
    assert isinstance(meta["residual"], float) and meta["residual"] >= 0
    assert isinstance(meta["build_seconds"], float) and meta["build_seconds"] > 0
    assert meta["build_settings"]["samples"] == FAST["samples"]
    # the report names tets, vertices, residual and seconds
    report = next(line for line in out.splitlines() if "Built 'Ico_TetraQuad'" in line)
    assert f"{len(obj.data.polygons)} tets" in report and f"{len(obj.data.vertices)} vertices" in report
    assert "residual" in report and report.rstrip().endswith(" s")
    # the build settings travel with the TetraQuad (so rebuild uses them)
    assert obj.tetraquad_build.samples == FAST["samples"]
    assert bpy.context.window_manager.tetraquad_progress == -1.0


def test_build_uses_the_evaluated_mesh():
    src = ico_sphere("Arrayed", radius=0.5)
    mod = src.modifiers.new("Array", "ARRAY")
    mod.count = 2
    mod.relative_offset_displace = (2.0, 0.0, 0.0)  # a second sphere 2 sizes (2.0) along x
    fast_settings(src, resolution=0.1)
    assert bpy.ops.tetraquad.build() == {"FINISHED"}
    verts, _faces = extract_zero_set(storage.object_to_tetraquad(bpy.data.objects["Arrayed_TetraQuad"]))
    first = verts[:, 0] < 1.0
    assert first.any() and (~first).any(), "both copies of the Array modifier are built"
    r1 = np.linalg.norm(verts[first], axis=1)
    r2 = np.linalg.norm(verts[~first] - [2.0, 0.0, 0.0], axis=1)
    assert abs(np.median(r1) - 0.5) < 0.03 and abs(np.median(r2) - 0.5) < 0.03


def test_build_from_point_cloud_with_normals():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(4000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    obj = mesh_object("Cloud", 0.8 * p)
    attr = obj.data.attributes.new(build_op.NORMAL_ATTRIBUTE, "FLOAT_VECTOR", "POINT")
    attr.data.foreach_set("vector", p.astype(np.float32).ravel())
    assert bpy.ops.tetraquad.build() == {"FINISHED"}
    radii, _tq = zero_set_radii(bpy.data.objects["Cloud_TetraQuad"])
    assert abs(np.median(radii) - 0.8) < 0.03


def test_point_cloud_without_normals_builds_with_a_warning(capfd):
    rng = np.random.default_rng(1)
    p = rng.normal(size=(3000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    mesh_object("Bare", 0.8 * p)
    capfd.readouterr()
    assert bpy.ops.tetraquad.build() == {"FINISHED"}
    out = capfd.readouterr().out
    assert any(line.startswith("Warning:") and "normals" in line for line in out.splitlines()), out
    radii, _tq = zero_set_radii(bpy.data.objects["Bare_TetraQuad"])
    assert abs(np.median(radii) - 0.8) < 0.03


def test_read_source_point_cloud_and_mesh():
    cloud = mesh_object("P", [(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    g = build_op.read_source(bpy.context, cloud)
    assert g.is_point_cloud and g.normals is None and g.vertices.shape == (3, 3)
    quad = mesh_object("Q", [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [(0, 1, 2, 3)])
    g = build_op.read_source(bpy.context, quad)
    assert not g.is_point_cloud and g.faces.shape == (2, 3)  # the quad, triangulated
    assert set(g.faces.ravel()) == {0, 1, 2, 3}
    # a Blender point-cloud object, with normals in the tq_normal attribute
    pc = add_point_cloud_object()
    n = len(pc.data.points)
    co = np.array([tuple(p.co) for p in pc.data.points])
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    pc.data.attributes.new(build_op.NORMAL_ATTRIBUTE, "FLOAT_VECTOR", "POINT").data.foreach_set("vector", normals.ravel())
    assert build_op.source_problem(pc) is None
    g = build_op.read_source(bpy.context, pc)
    assert g.is_point_cloud and g.vertices.shape == (n, 3)
    np.testing.assert_allclose(g.vertices, co, atol=1e-6)
    np.testing.assert_allclose(g.normals, normals)


def add_point_cloud_object():
    """A point-cloud object holding Blender's random points: ``pointcloud_random_add``
    (Blender 4.3+), or 4.2's ``pointcloud_add`` behind its experimental flag."""
    try:
        bpy.ops.object.pointcloud_random_add.get_rna_type()
    except KeyError:
        bpy.context.preferences.experimental.use_new_point_cloud_type = True
        bpy.ops.object.pointcloud_add()
    else:
        bpy.ops.object.pointcloud_random_add()
    return bpy.context.active_object


def test_undo_returns_to_before_the_build():
    ico_sphere("Ico")
    window = bpy.context.window_manager.windows[0]
    with bpy.context.temp_override(window=window, screen=window.screen):
        bpy.ops.ed.undo_push(message="before build")  # background mode: start the undo stack
        assert bpy.ops.tetraquad.build("EXEC_DEFAULT", True) == {"FINISHED"}  # as the UI calls it
        assert "Ico_TetraQuad" in bpy.data.objects
        assert bpy.ops.ed.undo() == {"FINISHED"}
        assert "Ico_TetraQuad" not in bpy.data.objects
        assert "Ico" in bpy.data.objects and bpy.data.objects["Ico"].select_get()
        assert bpy.ops.ed.redo() == {"FINISHED"}
        assert storage.is_tetraquad(bpy.data.objects["Ico_TetraQuad"])


# ---------------------------------------------------------------------------------------
# bad input: one line, CANCELLED (RuntimeError from bpy.ops), nothing created


def assert_fails(match):
    before = sorted(o.name for o in bpy.data.objects)
    meshes = len(bpy.data.meshes)
    with pytest.raises(RuntimeError, match=match) as info:
        bpy.ops.tetraquad.build()
    message = str(info.value).strip().splitlines()[0]
    assert len(message) < 300
    assert sorted(o.name for o in bpy.data.objects) == before and len(bpy.data.meshes) == meshes


def test_poll_reasons():
    assert bpy.context.active_object is None
    assert not bpy.ops.tetraquad.build.poll()
    assert_fails("No active object")
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.view_layer.objects.active = cam
    assert_fails("'Cam' is a camera, not a mesh")
    ico_sphere("Ico")
    assert bpy.ops.tetraquad.build() == {"FINISHED"}
    assert bpy.context.active_object.name == "Ico_TetraQuad"
    assert_fails("already a TetraQuad")


def test_invoke_in_background_builds_synchronously_and_one_build_at_a_time():
    ico_sphere("Ico")
    wm = bpy.context.window_manager
    wm.tetraquad_progress = 0.4  # a build is running
    assert_fails("already running")
    wm.tetraquad_progress = -1.0
    assert bpy.ops.tetraquad.build("INVOKE_DEFAULT") == {"FINISHED"}
    assert storage.is_tetraquad(bpy.data.objects["Ico_TetraQuad"])
    assert wm.tetraquad_progress == -1.0 and wm.tetraquad_progress_text == ""


def test_empty_mesh():
    mesh_object("Empty", [])
    assert_fails("'Empty' has no vertices")
    assert bpy.context.window_manager.tetraquad_progress == -1.0


def test_one_triangle():
    mesh_object("Tri", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)])
    assert_fails("(?i)triangle|flat|too few|volume")


def test_flat_mesh():
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=12, y_subdivisions=12, size=2.0)
    fast_settings(bpy.context.active_object)
    assert_fails("(?i)flat")


def test_over_budget_names_the_budget():
    src = ico_sphere("Ico")
    fast_settings(src, resolution=0.01, max_tets=1000)
    t0 = time.perf_counter()
    assert_fails("(?i)budget|max.tets|1,?000")
    assert time.perf_counter() - t0 < 30


# ---------------------------------------------------------------------------------------
# rebuild


def test_rebuild_replaces_data_in_place():
    src = ico_sphere("Ico", location=(1.0, 2.0, 3.0))
    assert bpy.ops.tetraquad.build() == {"FINISHED"}
    obj = bpy.data.objects["Ico_TetraQuad"]
    mesh_name = obj.data.name
    tets_before = len(obj.data.polygons)
    obj.location = (5.0, 5.0, 5.0)  # the user moved it: kept
    obj.tetraquad_build.resolution = 0.09
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.tetraquad.rebuild() == {"FINISHED"}
    assert tetraquad_names() == ["Ico_TetraQuad"]
    obj = bpy.data.objects["Ico_TetraQuad"]
    assert obj.data.name == mesh_name and tuple(obj.location) == (5.0, 5.0, 5.0)
    assert len(obj.data.polygons) > tets_before, "finer resolution, more tets"
    meta = storage.get_metadata(obj)
    assert meta["source_object"] == "Ico" and meta["build_settings"]["resolution"] == pytest.approx(0.09)
    radii, _ = zero_set_radii(obj)
    assert abs(np.median(radii) - 1.0) < 0.02
    assert src.name == "Ico"


def test_rebuild_poll_reasons():
    assert not bpy.ops.tetraquad.rebuild.poll()
    src = ico_sphere("Ico")
    bpy.context.view_layer.objects.active = src
    with pytest.raises(RuntimeError, match="not a TetraQuad"):
        bpy.ops.tetraquad.rebuild()
    assert bpy.ops.tetraquad.build() == {"FINISHED"}
    bpy.data.objects.remove(src)
    bpy.context.view_layer.objects.active = bpy.data.objects["Ico_TetraQuad"]
    with pytest.raises(RuntimeError, match="'Ico' of 'Ico_TetraQuad' no longer exists"):
        bpy.ops.tetraquad.rebuild()


# ---------------------------------------------------------------------------------------
# the child process the UI build runs in (modal timers do not run in background mode)


def wait(job, timeout=120.0):
    t0 = time.perf_counter()
    seen = []
    while job.poll() is None:
        assert time.perf_counter() - t0 < timeout, "build job did not finish"
        progress = job.progress()
        if progress is not None:
            seen.append(progress)
        time.sleep(0.05)
    return seen


def test_child_process_job_matches_the_synchronous_build():
    src = ico_sphere("Ico")
    settings = build_op.build_settings(src)
    job = build_op.BuildJob(build_op.read_source(bpy.context, src), settings)
    folder = job.folder
    try:
        assert job.input.is_file()
        seen = wait(job)
        assert job.poll() == 0, job.errors.read_text()
        assert seen and all(0.0 <= f <= 1.0 and stage for f, stage in seen)
        assert job.progress() == (1.0, "finish")
        result = job.result()
    finally:
        job.cleanup()
    assert not folder.exists()
    # the same build as the synchronous path (the child runs on one thread fewer, whose
    # BLAS sums may round differently, so compare what the fit achieves, not the arrays)
    assert bpy.ops.tetraquad.build() == {"FINISHED"}
    inline = storage.object_to_tetraquad(bpy.data.objects["Ico_TetraQuad"])
    child = result.tetraquad
    assert 0.7 < child.n_tets / inline.n_tets < 1.4
    radii = np.linalg.norm(extract_zero_set(child)[0], axis=1)
    assert abs(np.median(radii) - 1.0) < 0.02 and radii.min() > 0.9 and radii.max() < 1.08
    assert child.metadata["build_params"]["samples"] == FAST["samples"]
    assert child.metadata["build_params"]["method"] == "local"
    assert np.isfinite(result.residual["rms_value_rel"]) and result.seconds > 0


def test_child_process_failure_is_one_line_and_kill_cleans_up():
    flat = mesh_object("Flat", [(x, y, 0.0) for x in range(5) for y in range(5)],
                       [(5 * i + j, 5 * i + j + 1, 5 * (i + 1) + j + 1) for i in range(4) for j in range(4)])
    job = build_op.BuildJob(build_op.read_source(bpy.context, flat), build_op.build_settings(flat))
    try:
        wait(job)
        assert job.poll() == 2
        with pytest.raises(build_op.TetraQuadError, match="(?i)flat") as info:
            job.result()
        assert "\n" not in str(info.value) and not str(info.value).startswith("error")
    finally:
        job.cleanup()
    # Esc: the running child is killed and its folder removed
    src = ico_sphere("Ico")
    fast_settings(src, samples=200_000, resolution=0.03)
    job = build_op.BuildJob(build_op.read_source(bpy.context, src), build_op.build_settings(src))
    process, folder = job.process, job.folder
    time.sleep(0.3)
    assert process.poll() is None
    job.cleanup()
    assert process.poll() is not None and not folder.exists()
