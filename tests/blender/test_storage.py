"""storage: TetraQuad ⇄ Blender mesh object, exact through save / reopen."""

from __future__ import annotations

import bpy
import numpy as np
import pytest
from mathutils import Matrix

from tetraquads import storage
from tetraquads.core.errors import TetraQuadError
from tetraquads.core.tetraquad import TetraQuad, tet_grid


def random_tetraquad(rng, n: int = 3, metadata=None) -> TetraQuad:
    """A jittered tet grid with random symmetric float64 quadrics: values that float32
    cannot hold, so only an exact channel can return them."""
    v, t = tet_grid((-1.1, -0.7, -0.3), (0.9, 1.3, 2.1), n, jitter=0.2, seed=3)
    v = v + rng.uniform(-1e-9, 1e-9, v.shape)  # bits below float32 precision
    a = rng.normal(size=(len(v), 4, 4))
    q = a + np.swapaxes(a, 1, 2)
    q[0] *= 1e-30  # tiny and huge magnitudes too
    q[1] *= 1e30
    return TetraQuad(v, t, q, metadata or {"residual": 0.125, "params": {"method": "LOCAL"}})


def read_attribute(mesh, name, prop, width, dtype=np.float32):
    out = np.empty(len(mesh.attributes[name].data) * width, dtype=dtype)
    mesh.attributes[name].data.foreach_get(prop, out)
    return out.reshape(-1, width)


def test_round_trip_is_exact(rng):
    tq = random_tetraquad(rng)
    assert not np.array_equal(tq.vertices.astype(np.float32).astype(np.float64), tq.vertices)
    obj = storage.create_tetraquad_object(bpy.context, tq, "TQ")
    assert storage.is_tetraquad(obj)
    back = storage.object_to_tetraquad(obj)
    assert np.array_equal(back.vertices, tq.vertices)
    assert np.array_equal(back.tets, tq.tets)
    assert np.array_equal(back.quadrics, tq.quadrics)
    assert back.metadata == tq.metadata
    assert back.vertices.dtype == np.float64 and back.quadrics.dtype == np.float64


def test_mesh_layout_is_native(rng):
    """Vertices = tet vertices, one 4-corner face per tet, FLOAT4X4 POINT quadrics."""
    tq = random_tetraquad(rng)
    obj = storage.create_tetraquad_object(bpy.context, tq, "TQ")
    mesh = obj.data
    assert len(mesh.vertices) == tq.n_vertices and len(mesh.polygons) == tq.n_tets
    corners = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corners)
    assert np.array_equal(corners.reshape(-1, 4), tq.tets)
    assert all(p.loop_total == 4 for p in mesh.polygons)
    co = np.empty(3 * len(mesh.vertices), dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    assert np.array_equal(co.reshape(-1, 3), tq.vertices.astype(np.float32))
    attr = mesh.attributes[storage.QUADRIC_ATTRIBUTE]
    assert (attr.data_type, attr.domain) == ("FLOAT4X4", "POINT")
    q32 = read_attribute(mesh, storage.QUADRIC_ATTRIBUTE, "value", 16)
    assert np.array_equal(q32.reshape(-1, 4, 4), tq.quadrics.astype(np.float32))
    assert obj.display_type in {"BOUNDS", "WIRE"} and obj.hide_render
    assert obj.name in bpy.context.collection.objects


def test_round_trip_survives_save_and_reopen(rng, tmp_path):
    tq = random_tetraquad(rng)
    m = Matrix.Translation((1.0, 2.0, 3.0)) @ Matrix.Rotation(0.3, 4, "Z")
    obj = storage.create_tetraquad_object(bpy.context, tq, "Saved", matrix_world=m)
    storage.set_metadata(obj, {**tq.metadata, "source_object": "Bunny"})
    path = tmp_path / "tq.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    assert "Saved" not in bpy.data.objects
    bpy.ops.wm.open_mainfile(filepath=str(path))
    obj = bpy.data.objects["Saved"]
    back = storage.object_to_tetraquad(obj)
    assert np.array_equal(back.vertices, tq.vertices)
    assert np.array_equal(back.tets, tq.tets)
    assert np.array_equal(back.quadrics, tq.quadrics)
    assert storage.source_object_name(obj) == "Bunny"
    assert np.allclose(np.array(obj.matrix_world), np.array(m), atol=1e-6)


def test_edited_vertex_reads_the_edit_and_keeps_the_rest_exact(rng):
    tq = random_tetraquad(rng)
    obj = storage.create_tetraquad_object(bpy.context, tq, "TQ")
    moved = np.array(obj.data.vertices[5].co, dtype=np.float32) + np.float32(1e-3)
    obj.data.vertices[5].co = moved.tolist()
    back = storage.object_to_tetraquad(obj)
    assert np.array_equal(back.vertices[5], moved.astype(np.float64))
    keep = np.arange(tq.n_vertices) != 5
    assert np.array_equal(back.vertices[keep], tq.vertices[keep])
    assert np.array_equal(back.quadrics, tq.quadrics)


def test_edited_quadric_attribute_is_read(rng):
    tq = random_tetraquad(rng)
    obj = storage.create_tetraquad_object(bpy.context, tq, "TQ")
    q = np.eye(4, dtype=np.float32)
    obj.data.attributes[storage.QUADRIC_ATTRIBUTE].data[2].value = q.tolist()
    back = storage.object_to_tetraquad(obj)
    assert np.array_equal(back.quadrics[2], np.eye(4))
    assert np.array_equal(back.quadrics[3], tq.quadrics[3])


def test_store_into_existing_mesh_replaces_it(rng):
    first = random_tetraquad(rng, n=3)
    second = random_tetraquad(rng, n=2, metadata={"residual": 1.0})
    mesh = storage.tetraquad_to_mesh(first, "M")
    same = storage.tetraquad_to_mesh(second, mesh=mesh)
    assert same == mesh
    assert len(mesh.polygons) == second.n_tets
    assert [a.name for a in mesh.attributes].count(storage.QUADRIC_ATTRIBUTE) == 1
    back = storage.object_to_tetraquad(mesh)
    assert np.array_equal(back.quadrics, second.quadrics)
    assert back.metadata == {"residual": 1.0}


def test_create_in_collection_with_matrix(rng):
    coll = bpy.data.collections.new("Holder")
    bpy.context.scene.collection.children.link(coll)
    obj = storage.create_tetraquad_object(coll, random_tetraquad(rng), "InColl", matrix_world=np.diag([2.0, 2.0, 2.0, 1.0]))
    assert obj.users_collection[:] == (coll,)
    assert obj.matrix_world[0][0] == pytest.approx(2.0)


def test_metadata_helpers(rng):
    obj = storage.create_tetraquad_object(bpy.context, random_tetraquad(rng), "TQ")
    storage.set_metadata(obj, {"residual": np.float64(0.5), "counts": np.arange(3)})
    assert storage.get_metadata(obj) == {"residual": 0.5, "counts": [0, 1, 2]}
    assert storage.source_object_name(obj) is None
    storage.set_metadata(obj, {"source_object": "Suzanne"})
    assert storage.source_object_name(obj) == "Suzanne"
    obj.data[storage.METADATA_KEY] = "{not json"
    assert storage.get_metadata(obj) == {}


def test_corner_read_matches_the_loops(rng):
    """The block read of ``.corner_vert`` gives the loops' vertex_index, and the reader
    falls back to the loops where the attribute is absent."""
    tq = random_tetraquad(rng)
    mesh = storage.create_tetraquad_object(bpy.context, tq, "TQ").data
    loops = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", loops)
    assert np.array_equal(storage._corner_vertices(mesh), loops)

    class NoCornerAttribute:  # a mesh without the attribute (older layouts)
        def __init__(self, mesh):
            self.loops, self.attributes = mesh.loops, {}

    assert np.array_equal(storage._corner_vertices(NoCornerAttribute(mesh)), loops)


def test_geometry_fingerprint_follows_the_data_only(rng):
    """Equal for equal data (also on another mesh), different after any change of what
    a TetraQuad is read from, unchanged by metadata and object settings."""
    tq = random_tetraquad(rng)
    obj = storage.create_tetraquad_object(bpy.context, tq, "TQ")
    mesh = obj.data
    fp = storage.geometry_fingerprint(obj)
    assert len(fp) == 16 and storage.geometry_fingerprint(mesh) == fp
    assert storage.geometry_fingerprint(storage.tetraquad_to_mesh(tq, "Copy")) == fp
    storage.set_metadata(obj, {"note": "other"})
    obj.location = (1.0, 2.0, 3.0)
    obj.tetraquad_display.color = (0.1, 0.2, 0.3, 1.0)
    assert storage.geometry_fingerprint(obj) == fp

    def changed(edit) -> bytes:
        copy = storage.tetraquad_to_mesh(tq, "Edited")
        edit(copy)
        out = storage.geometry_fingerprint(copy)
        bpy.data.meshes.remove(copy)
        return out

    def move_vertex(m):
        m.vertices[3].co.x += 1e-3

    def edit_quadric(m):
        value = np.empty(16 * len(m.vertices), dtype=np.float32)
        m.attributes[storage.QUADRIC_ATTRIBUTE].data.foreach_get("value", value)
        value[16 * 5 + 15] += 0.5
        m.attributes[storage.QUADRIC_ATTRIBUTE].data.foreach_set("value", value)

    def swap_corners(m):
        corners = storage._corner_vertices(m)
        corners[[0, 1]] = corners[[1, 0]]
        m.loops.foreach_set("vertex_index", corners)

    def exact_bits(m):  # below float32: only the side channel changes
        exact = np.array(m[storage.EXACT_VERTICES_KEY])
        exact[0] = np.nextafter(exact[0], np.inf)
        m[storage.EXACT_VERTICES_KEY] = exact

    def drop_channel(m):
        del m[storage.EXACT_QUADRICS_KEY]

    prints = {name: changed(fn) for name, fn in [
        ("vertex", move_vertex), ("quadric", edit_quadric), ("corners", swap_corners),
        ("exact", exact_bits), ("channel", drop_channel)]}
    assert all(v != fp for v in prints.values()), prints
    assert len(set(prints.values())) == len(prints)


def test_not_a_tetraquad():
    bpy.ops.mesh.primitive_cube_add()
    cube = bpy.context.active_object
    assert not storage.is_tetraquad(cube)
    assert not storage.is_tetraquad(None)
    empty = bpy.data.objects.new("Empty", None)
    assert not storage.is_tetraquad(empty)
    with pytest.raises(TetraQuadError, match="not a TetraQuad") as info:
        storage.object_to_tetraquad(cube)
    assert "\n" not in str(info.value)


def test_faces_that_are_not_tets_are_rejected():
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1)  # triangles
    obj = bpy.context.active_object
    obj.data.attributes.new(storage.QUADRIC_ATTRIBUTE, "FLOAT4X4", "POINT")
    assert storage.is_tetraquad(obj)
    with pytest.raises(TetraQuadError, match="4 corners"):
        storage.object_to_tetraquad(obj)


def test_invalid_stored_tetraquad_gives_one_line(rng):
    tq = random_tetraquad(rng)
    obj = storage.create_tetraquad_object(bpy.context, tq, "Broken")
    obj.data.vertices[0].co = (float("nan"), 0.0, 0.0)
    with pytest.raises(TetraQuadError, match="Broken.*NaN") as info:
        storage.object_to_tetraquad(obj)
    assert "\n" not in str(info.value)


def test_edit_mode_changes_are_read(rng):
    tq = random_tetraquad(rng)
    obj = storage.create_tetraquad_object(bpy.context, tq, "Editing")
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        import bmesh

        bm = bmesh.from_edit_mesh(obj.data)
        bm.verts.ensure_lookup_table()
        bm.verts[7].co.x += 1e-3
        bmesh.update_edit_mesh(obj.data)
        back = storage.object_to_tetraquad(obj)
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    assert back.vertices[7, 0] == pytest.approx(tq.vertices[7, 0] + 1e-3, abs=1e-6)
    assert np.array_equal(back.vertices[8:], tq.vertices[8:])
    assert np.array_equal(back.quadrics, tq.quadrics)
