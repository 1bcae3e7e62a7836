"""TetraQuad ⇄ Blender mesh object.

A TetraQuad lives in an ordinary mesh datablock, in the object's local space:

* mesh vertices = the tet vertices in object space (float32 positions, for display,
  bounds, selection and editing: Blender's own view of the object);
* one 4-corner face per tetrahedron, its corners the tet's 4 vertex indices in order
  (so ``tets[k] = corner_vert[loop_start[k] : loop_start[k] + 4]``);
* a POINT ``FLOAT4X4`` attribute ``tq_quadric`` with each vertex's 4×4 quadric Q_i
  (float32, relative to the origin below; visible in the Spreadsheet);
* a lossless float64 side channel: the mesh custom properties ``_tq_vertices`` (N·3) and
  ``_tq_quadrics`` (N·10, the packing of ``core.quadric``), relative to the origin, and
  ``_tq_origin`` (3, absent for origin 0: core.tetraquad's origin, in object space).
  Names starting with ``_`` are hidden from the custom-properties panel.  Reading takes,
  per vertex, the float64 value where its float32 rounding still equals the mesh
  (position = origin + vertex, and ``tq_quadric``), and the mesh's float32 value where
  the user has edited it; so an untouched object round-trips exactly (also through
  saving and reopening the ``.blend``, undo, and linked duplicates, which share the
  mesh and draw it each through its own object's matrix).  The origin belongs to the
  data, not to the object's transform: the float32 object matrix would round an origin
  10¹¹ away to steps of 8192, while the viewport draws every upload in a float64 local
  frame (shaders/prepare.py) moved by the exact origin;
* ``tq_metadata``: a JSON object (build parameters, residual, source object...).

Every transfer goes through ``foreach_set``/``foreach_get`` with numpy buffers, so a
million tets convert in about a second.
"""

from __future__ import annotations

from typing import Any

import bpy
import numpy as np
from numpy.typing import NDArray

from .core import quadric as _q
from .core.errors import TetraQuadError
from .core.io import load_metadata_json, metadata_json
from .core.tetraquad import TetraQuad

QUADRIC_ATTRIBUTE = "tq_quadric"
EXACT_VERTICES_KEY = "_tq_vertices"
EXACT_QUADRICS_KEY = "_tq_quadrics"
#: the TetraQuad's origin (3 float64, object space); absent means 0
ORIGIN_KEY = "_tq_origin"
METADATA_KEY = "tq_metadata"
#: the surface samples the fit used (float32 x y z, object space relative to the origin):
#: what *crop* measures against
SAMPLES_KEY = "_tq_samples"
#: metadata key naming the object a TetraQuad was built from
SOURCE_KEY = "source_object"


# ---------------------------------------------------------------------------------------
# recognition and metadata


def _mesh_of(obj: Any) -> bpy.types.Mesh | None:
    if isinstance(obj, bpy.types.Mesh):
        return obj
    if isinstance(obj, bpy.types.Object) and obj.type == "MESH":
        return obj.data
    return None


def is_tetraquad(obj: Any) -> bool:
    """True for a mesh object (or mesh) carrying a POINT FLOAT4X4 ``tq_quadric`` attribute."""
    mesh = _mesh_of(obj)
    if mesh is None:
        return False
    attr = mesh.attributes.get(QUADRIC_ATTRIBUTE)
    return attr is not None and attr.data_type == "FLOAT4X4" and attr.domain == "POINT"


def get_metadata(obj: Any) -> dict[str, Any]:
    """The TetraQuad's metadata dict (empty when absent or unreadable)."""
    mesh = _mesh_of(obj)
    if mesh is None:
        return {}
    raw = mesh.get(METADATA_KEY)
    if not isinstance(raw, str):
        return {}
    try:
        return load_metadata_json(raw)
    except ValueError:  # not JSON, not an object, or nested too deeply
        return {}


def set_metadata(obj: Any, metadata: dict[str, Any]) -> None:
    """Replace the metadata (a JSON-serialisable dict) stored on the object's mesh."""
    mesh = _mesh_of(obj)
    if mesh is None:
        raise TetraQuadError(f"{getattr(obj, 'name', obj)!s} is not a mesh object")
    mesh[METADATA_KEY] = metadata_json(metadata)


def set_samples(obj: Any, samples: Any) -> None:
    """Keep the surface samples a TetraQuad was fitted to (object space) with its mesh,
    for cropping its zero set later; None or an empty array removes them."""
    mesh = _mesh_of(obj)
    if mesh is None:
        return
    if samples is None or len(samples) == 0:
        if SAMPLES_KEY in mesh:
            del mesh[SAMPLES_KEY]
        return
    local = np.asarray(samples, dtype=np.float64).reshape(-1, 3) - _origin(mesh)
    mesh[SAMPLES_KEY] = np.ascontiguousarray(local, dtype=np.float32).reshape(-1)


def get_samples(obj: Any) -> NDArray[np.float64] | None:
    """The samples stored by :func:`set_samples` as (S, 3) float64 (object space), or None."""
    mesh = _mesh_of(obj)
    a = None if mesh is None else _float_channel(mesh, SAMPLES_KEY)
    return a.reshape(-1, 3) + _origin(mesh) if a is not None and a.size and a.size % 3 == 0 else None


def source_object_name(obj: Any) -> str | None:
    """Name of the object this TetraQuad was built from (metadata ``source_object``), or None."""
    name = get_metadata(obj).get(SOURCE_KEY)
    return name if isinstance(name, str) and name else None


# ---------------------------------------------------------------------------------------
# TetraQuad → mesh


def tetraquad_to_mesh(tq: TetraQuad, name: str = "TetraQuad", mesh: bpy.types.Mesh | None = None) -> bpy.types.Mesh:
    """Store ``tq`` in ``mesh`` (cleared first) or in a new mesh called ``name``."""
    n, m = tq.n_vertices, tq.n_tets
    if mesh is None:
        mesh = bpy.data.meshes.new(name)
    else:
        mesh.clear_geometry()
        for key in (EXACT_VERTICES_KEY, EXACT_QUADRICS_KEY, ORIGIN_KEY, METADATA_KEY, SAMPLES_KEY):
            if key in mesh:
                del mesh[key]
    vertices = np.ascontiguousarray(tq.vertices, dtype=np.float64)
    mesh.vertices.add(n)
    mesh.vertices.foreach_set("co", tq.positions().astype(np.float32).ravel())
    mesh.loops.add(4 * m)
    mesh.polygons.add(m)
    mesh.loops.foreach_set("vertex_index", tq.tets.astype(np.int32).ravel())
    mesh.polygons.foreach_set("loop_start", np.arange(0, 4 * m, 4, dtype=np.int32))
    mesh.update(calc_edges=True)

    old = mesh.attributes.get(QUADRIC_ATTRIBUTE)
    if old is not None:
        mesh.attributes.remove(old)
    attr = mesh.attributes.new(QUADRIC_ATTRIBUTE, "FLOAT4X4", "POINT")
    attr.data.foreach_set("value", tq.quadrics.astype(np.float32).ravel())
    mesh[EXACT_VERTICES_KEY] = vertices.ravel()
    mesh[EXACT_QUADRICS_KEY] = np.ascontiguousarray(tq.packed_quadrics(), dtype=np.float64).ravel()
    if tq.has_origin:
        mesh[ORIGIN_KEY] = np.asarray(tq.origin, dtype=np.float64)
    mesh[METADATA_KEY] = metadata_json(tq.metadata)
    return mesh


def create_tetraquad_object(
    context_or_collection: Any,
    tq: TetraQuad,
    name: str = "TetraQuad",
    matrix_world: Any = None,
) -> bpy.types.Object:
    """A new object holding ``tq``, linked to the given collection (or the context's
    collection, or the scene's master collection).  Its mesh is shown as bounds and
    never rendered; the TetraQuad itself is drawn by the viewport handler."""
    collection = _collection_of(context_or_collection)
    mesh = tetraquad_to_mesh(tq, name)
    obj = bpy.data.objects.new(name, mesh)
    obj.display_type = "BOUNDS"
    obj.hide_render = True
    if matrix_world is not None:
        obj.matrix_world = _as_matrix(matrix_world)
    collection.objects.link(obj)
    return obj


def _collection_of(target: Any) -> bpy.types.Collection:
    if isinstance(target, bpy.types.Collection):
        return target
    if isinstance(target, bpy.types.Scene):
        return target.collection
    if target is None:
        target = bpy.context
    coll = getattr(target, "collection", None)
    if isinstance(coll, bpy.types.Collection):
        return coll
    scene = getattr(target, "scene", None) or bpy.context.scene
    return scene.collection


def _as_matrix(m: Any):
    from mathutils import Matrix

    if isinstance(m, Matrix):
        return m.copy()
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (4, 4):
        raise TetraQuadError(f"matrix_world must be 4x4, got shape {a.shape}")
    return Matrix(a.tolist())


# ---------------------------------------------------------------------------------------
# mesh → TetraQuad


def object_to_tetraquad(obj: Any) -> TetraQuad:
    """Read the TetraQuad stored in a mesh object (or mesh), in its local space.

    Raises TetraQuadError (one line) when the object holds no valid TetraQuad.
    """
    mesh = _mesh_of(obj)
    label = getattr(obj, "name", "object")
    if mesh is None or not is_tetraquad(mesh):
        raise TetraQuadError(f"'{label}' is not a TetraQuad object (no '{QUADRIC_ATTRIBUTE}' point attribute)")
    if mesh.is_editmode:
        # edit-mode changes live in the BMesh, whose attributes are not readable through
        # the mesh: sync them, then read a temporary copy
        if isinstance(obj, bpy.types.Object):
            obj.update_from_editmode()
        copy = mesh.copy()
        try:
            return _read_mesh(copy, label)
        finally:
            bpy.data.meshes.remove(copy)
    return _read_mesh(mesh, label)


def _corner_vertices(mesh: bpy.types.Mesh) -> NDArray[np.int32]:
    """The vertex of every face corner, in corner order: Blender's ``.corner_vert``
    attribute read as one block (far faster than the loops' ``vertex_index``, which it
    falls back to where the attribute is absent)."""
    out = np.empty(len(mesh.loops), dtype=np.int32)
    attr = mesh.attributes.get(".corner_vert")
    if attr is not None and attr.domain == "CORNER" and attr.data_type == "INT":
        attr.data.foreach_get("value", out)
    else:
        mesh.loops.foreach_get("vertex_index", out)
    return out


def _mesh_arrays(mesh: bpy.types.Mesh) -> tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.float32], NDArray[np.float32]]:
    """What a TetraQuad mesh stores per face and vertex, as read from Blender: the faces'
    first corners (M,), every corner's vertex (4M for a valid TetraQuad), the positions
    (N, 3) and the ``tq_quadric`` values (N, 4, 4), float32."""
    n, m = len(mesh.vertices), len(mesh.polygons)
    loop_start = np.empty(m, dtype=np.int32)
    mesh.polygons.foreach_get("loop_start", loop_start)
    corner_vert = _corner_vertices(mesh)
    co32 = np.empty(3 * n, dtype=np.float32)
    mesh.vertices.foreach_get("co", co32)
    q32 = np.empty(16 * n, dtype=np.float32)
    attr = mesh.attributes.get(QUADRIC_ATTRIBUTE)
    if attr is not None:
        attr.data.foreach_get("value", q32)
    return loop_start, corner_vert, co32.reshape(n, 3), q32.reshape(n, 4, 4)


def geometry_fingerprint(obj: Any) -> bytes:
    """A 16-byte digest (BLAKE2b) of everything a TetraQuad is read from (faces, corners,
    positions, quadrics, the float64 side channels): equal digests, equal TetraQuads.
    A fraction of the cost of reading and uploading them again, so the viewport keeps
    its upload when an update touched something else (a display setting, an undo step)."""
    import hashlib

    mesh = _mesh_of(obj)
    h = hashlib.blake2b(digest_size=16)
    if mesh is None:
        return h.digest()
    for a in _mesh_arrays(mesh):
        h.update(np.int64(a.size).tobytes())
        h.update(a.tobytes())
    for key in (EXACT_VERTICES_KEY, EXACT_QUADRICS_KEY, ORIGIN_KEY):
        raw = mesh.get(key)
        try:
            data = bytes(memoryview(raw)) if raw is not None else b"-"
        except TypeError:
            data = repr(raw).encode()
        h.update(np.int64(len(data)).tobytes())
        h.update(data)
    return h.digest()


def _read_mesh(mesh: bpy.types.Mesh, label: str) -> TetraQuad:
    n, m = len(mesh.vertices), len(mesh.polygons)
    if n == 0 or m == 0:
        raise TetraQuadError(f"'{label}' is an empty TetraQuad ({n} vertices, {m} tets)")

    loop_start, corner_vert, co32, q32 = _mesh_arrays(mesh)
    # a face's corners run from its loop_start to the next face's (Blender's face offsets)
    loop_total = np.diff(np.append(loop_start, len(corner_vert)))
    if (loop_total != 4).any():
        raise TetraQuadError(
            f"'{label}': {int((loop_total != 4).sum())} faces do not have 4 corners (each face must be one tetrahedron)"
        )
    tets = corner_vert[loop_start[:, None] + np.arange(4, dtype=np.int32)].astype(np.int64)

    origin = _origin(mesh)
    vertices = _local_vertices(mesh, co32, origin)
    quadrics = q32.astype(np.float64)
    exact_q = _exact_channel(mesh, EXACT_QUADRICS_KEY, 10 * n)
    if exact_q is not None:
        exact_q = _q.unpack(exact_q.reshape(n, 10))
        same = (exact_q.astype(np.float32) == q32).all(axis=(1, 2))
        quadrics[same] = exact_q[same]
    if not _symmetric(quadrics):  # a hand-edited attribute: use its symmetric part
        quadrics = 0.5 * (quadrics + np.swapaxes(quadrics, 1, 2))
    try:
        return TetraQuad(vertices, tets, quadrics, get_metadata(mesh), origin)
    except TetraQuadError as exc:
        raise TetraQuadError(f"'{label}': {exc}") from None


def _origin(mesh: bpy.types.Mesh) -> NDArray[np.float64]:
    """The stored origin (3,) float64; zeros when absent or unreadable."""
    o = _exact_channel(mesh, ORIGIN_KEY, 3)
    return o if o is not None and np.isfinite(o).all() else np.zeros(3)


def _local_vertices(mesh: bpy.types.Mesh, co32: NDArray[np.float32], origin: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) float64 vertices relative to ``origin``: the exact side channel where
    origin + it still rounds to the mesh's float32 position, the edited position minus
    the origin elsewhere."""
    n = len(co32)
    vertices = co32.astype(np.float64) - origin
    exact_v = _exact_channel(mesh, EXACT_VERTICES_KEY, 3 * n)
    if exact_v is not None:
        exact_v = exact_v.reshape(n, 3)
        same = ((exact_v + origin).astype(np.float32) == co32).all(axis=1)
        vertices[same] = exact_v[same]
    return vertices


def object_bounds(obj: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(min, max) of a TetraQuad object's vertices in object space, in float64 from the
    exact side channels (the float32 ``bound_box`` rounds an object 10¹¹ away to steps
    of 8192); an object in edit mode, or a mesh without them, gives ``bound_box``."""
    mesh = _mesh_of(obj)
    if mesh is None or mesh.is_editmode or len(mesh.vertices) == 0 or EXACT_VERTICES_KEY not in mesh:
        box = np.array([tuple(c) for c in obj.bound_box], dtype=np.float64)
        return box.min(axis=0), box.max(axis=0)
    co32 = np.empty(3 * len(mesh.vertices), dtype=np.float32)
    mesh.vertices.foreach_get("co", co32)
    origin = _origin(mesh)
    local = _local_vertices(mesh, co32.reshape(-1, 3), origin)
    return local.min(axis=0) + origin, local.max(axis=0) + origin


def _symmetric(q: NDArray[np.float64]) -> bool:
    return bool(np.array_equal(q, np.swapaxes(q, 1, 2)))


def _float_channel(mesh: bpy.types.Mesh, key: str) -> NDArray[np.float64] | None:
    """The custom property ``key`` as a flat float64 array (None if absent or not numbers)."""
    raw = mesh.get(key)
    if raw is None:
        return None
    try:
        return np.asarray(raw, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return None


def _exact_channel(mesh: bpy.types.Mesh, key: str, size: int) -> NDArray[np.float64] | None:
    """The float64 side channel ``key`` if present and of the expected length."""
    a = _float_channel(mesh, key)
    return a if a is not None and a.shape == (size,) else None
