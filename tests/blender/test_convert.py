"""tetraquad.convert_to_mesh through bpy.ops: the zero set as a new mesh object."""

from __future__ import annotations

import bpy
import numpy as np
import pytest
from mathutils import Matrix

from tetraquads import storage
from tetraquads.core import quadric
from tetraquads.core.tetraquad import constant_tetraquad

CENTER = np.array([0.2, -0.1, 0.05])
RADII = np.array([0.8, 0.5, 0.6])


def ellipsoid_object(name="Egg", matrix=None):
    tq = constant_tetraquad(quadric.ellipsoid(CENTER, RADII), n=6, jitter=0.15)
    obj = storage.create_tetraquad_object(bpy.context, tq, name, matrix_world=matrix)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    return obj, tq


def world_vertices(obj) -> np.ndarray:
    co = np.empty(3 * len(obj.data.vertices), dtype=np.float32)
    obj.data.vertices.foreach_get("co", co)
    m = np.array(obj.matrix_world, dtype=np.float64)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def test_convert_creates_the_zero_set_with_the_same_transform():
    m = Matrix.Translation((3.0, -1.0, 2.0)) @ Matrix.Rotation(0.7, 4, "X") @ Matrix.Scale(1.5, 4)
    src, tq = ellipsoid_object(matrix=m)
    before = storage.object_to_tetraquad(src)
    assert bpy.ops.tetraquad.convert_to_mesh() == {"FINISHED"}
    out = bpy.context.active_object
    assert out is not src and out.name == "Egg_surface" and out.type == "MESH"
    assert not storage.is_tetraquad(out)
    assert np.allclose(np.array(out.matrix_world), np.array(src.matrix_world))
    assert out.users_collection[:] == src.users_collection[:]
    mesh = out.data
    assert len(mesh.polygons) > 200 and all(p.loop_total == 3 for p in mesh.polygons)
    assert all(p.use_smooth for p in mesh.polygons)
    # vertices lie on the ellipsoid in object space (constant quadric: exact zero set)
    co = np.empty(3 * len(mesh.vertices), dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    local = co.reshape(-1, 3).astype(np.float64)
    assert np.abs(np.sum(((local - CENTER) / RADII) ** 2, axis=1) - 1.0).max() < 1e-5
    # and in world space they are the transformed ellipsoid
    mw = np.array(m)
    inv = np.linalg.inv(mw)
    back = world_vertices(out) @ inv[:3, :3].T + inv[:3, 3]
    assert np.allclose(back, local, atol=1e-5)
    # watertight: every edge is shared by exactly two triangles
    assert len(mesh.edges) * 2 == 3 * len(mesh.polygons)
    # the source is untouched
    after = storage.object_to_tetraquad(src)
    assert np.array_equal(after.vertices, before.vertices) and np.array_equal(after.quadrics, before.quadrics)


def test_subdivisions_refine_the_mesh():
    ellipsoid_object()
    bpy.ops.tetraquad.convert_to_mesh(subdivisions=1)
    coarse = len(bpy.context.active_object.data.polygons)
    bpy.context.view_layer.objects.active = bpy.data.objects["Egg"]
    bpy.ops.tetraquad.convert_to_mesh(subdivisions=3)
    fine = len(bpy.context.active_object.data.polygons)
    # both are refined where the surface curves; the finer marching level starts from more
    assert fine > 1.2 * coarse


def test_crop_drops_the_surface_far_from_the_stored_samples():
    src, tq = ellipsoid_object()
    with pytest.raises(RuntimeError, match="keeps no fit samples to crop against"):
        bpy.ops.tetraquad.convert_to_mesh(crop=True)
    rng = np.random.default_rng(5)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    storage.set_samples(src, CENTER + RADII * d[d[:, 0] > 0])  # one half of the ellipsoid
    np.testing.assert_allclose(storage.get_samples(src), CENTER + RADII * d[d[:, 0] > 0], atol=1e-6)
    bpy.context.view_layer.objects.active = src
    assert bpy.ops.tetraquad.convert_to_mesh() == {"FINISHED"}
    whole = len(bpy.context.active_object.data.polygons)
    bpy.context.view_layer.objects.active = src
    assert bpy.ops.tetraquad.convert_to_mesh(crop=True) == {"FINISHED"}
    mesh = bpy.context.active_object.data
    assert 0.3 * whole < len(mesh.polygons) < 0.8 * whole
    co = np.empty(3 * len(mesh.vertices), dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    assert (co.reshape(-1, 3)[:, 0] > CENTER[0] - 0.3).all()  # the other half is gone
    assert len(mesh.edges) * 2 > 3 * len(mesh.polygons)  # open: boundary edges
    # the TetraQuad keeps its samples through a rebuild of its mesh only when given again
    storage.tetraquad_to_mesh(tq, mesh=src.data)
    assert storage.get_samples(src) is None


def test_convert_polls():
    bpy.context.view_layer.objects.active = None
    assert not bpy.ops.tetraquad.convert_to_mesh.poll()
    with pytest.raises(RuntimeError, match="No active object"):
        bpy.ops.tetraquad.convert_to_mesh()
    bpy.ops.mesh.primitive_cube_add()
    assert not bpy.ops.tetraquad.convert_to_mesh.poll()
    with pytest.raises(RuntimeError, match="not a TetraQuad"):
        bpy.ops.tetraquad.convert_to_mesh()
    empty = bpy.data.objects.new("Empty", None)
    bpy.context.collection.objects.link(empty)
    bpy.context.view_layer.objects.active = empty
    assert not bpy.ops.tetraquad.convert_to_mesh.poll()


def test_empty_zero_set_fails_and_leaves_the_scene():
    tq = constant_tetraquad(quadric.sphere((0.0, 0.0, 0.0), 10.0), n=2)  # C < 0 everywhere
    obj = storage.create_tetraquad_object(bpy.context, tq, "Inside")
    bpy.context.view_layer.objects.active = obj
    objects, meshes = sorted(bpy.data.objects.keys()), sorted(bpy.data.meshes.keys())
    with pytest.raises(RuntimeError) as info:
        bpy.ops.tetraquad.convert_to_mesh()
    msg = str(info.value).strip()
    assert msg.startswith("Error: 'Inside'") and "empty" in msg and "\n" not in msg
    assert sorted(bpy.data.objects.keys()) == objects and sorted(bpy.data.meshes.keys()) == meshes


def test_broken_tetraquad_fails_with_one_line():
    obj, _ = ellipsoid_object("Broken")
    obj.data.vertices[0].co = (float("nan"), 0.0, 0.0)
    objects = sorted(bpy.data.objects.keys())
    with pytest.raises(RuntimeError, match="'Broken': vertices contain NaN"):
        bpy.ops.tetraquad.convert_to_mesh()
    assert sorted(bpy.data.objects.keys()) == objects


def test_convert_registers_for_undo():
    assert {"REGISTER", "UNDO"} <= bpy.types.TETRAQUAD_OT_convert_to_mesh.bl_options
