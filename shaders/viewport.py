"""Viewport drawing of TetraQuad objects: a ``SpaceView3D`` ``POST_VIEW`` draw handler.

Every visible TetraQuad object is ray cast with its world matrix through the shared
:func:`shaders.draw.draw`, depth-tested against the scene (so it occludes and is occluded
by ordinary objects).  GPU data is cached per mesh datablock (keyed by its
``session_uid``; linked duplicates share one upload and draw with their own matrices)
with the mesh's :func:`storage.geometry_fingerprint`; each 3D view region keeps its own
per-view state (shaders/views.ViewState: draw orders, culling, near-plane lists), so
views looking from different sides never re-sort each other's.  Whatever may have changed the
data (``depsgraph_update_post`` geometry updates, ``undo_post``/``redo_post``) marks the
entry for a check: the next draw compares the fingerprint and uploads again only when
the data really changed (Blender reports a geometry update for every change of an
add-on property, so a display setting or an undo step elsewhere would otherwise re-read
and re-upload the whole TetraQuad, seconds per million tets).  A persistent
``load_post`` frees everything, entries whose mesh is gone are freed, and everything is
freed on unregister.  No ``bpy`` object is held between
draws: objects are looked up afresh on every draw.  Nothing here touches ``gpu`` at
register time or in background mode (the handler is never called there).
"""

from __future__ import annotations

import bpy
from bpy.app.handlers import persistent

_handle = None
#: mesh session_uid → GPUTetraQuad
_cache: dict[int, object] = {}
#: mesh session_uid → storage.geometry_fingerprint of the data uploaded (or that failed)
_fingerprints: dict[int, bytes] = {}
#: mesh session_uids whose data may have changed since their upload (checked on draw)
_dirty: set[int] = set()
#: mesh session_uids whose last upload failed (not retried until the data changes)
_failed: dict[int, str] = {}
#: 3D view region (RegionView3D pointer) → its shaders.views.ViewState
_views: dict[int, object] = {}


def _mesh_key(obj) -> int | None:
    data = getattr(obj, "data", None)
    return None if data is None else int(data.session_uid)


def gpu_memory_bytes(obj) -> int:
    """Bytes of GPU memory held for this object's TetraQuad: its upload and the draw
    orders of the views that draw it (0 when not uploaded)."""
    key = _mesh_key(obj)
    entry = _cache.get(key) if key is not None else None
    if entry is None:
        return 0
    return int(entry.nbytes) + sum(views.nbytes_of(entry) for views in _views.values())


def view_state(rv3d):
    """The per-view state of a 3D view region (made on its first draw)."""
    from .views import ViewState

    key = int(rv3d.as_pointer())
    views = _views.get(key)
    if views is None:
        views = _views[key] = ViewState()
    return views


def cached_data(obj, *, raise_errors: bool = False):
    """The GPUTetraQuad drawn for ``obj``, uploading it if needed (needs a GPU context).
    None where its data cannot be drawn, or with ``raise_errors`` a TetraQuadError of
    one line (screenshots share the cache)."""
    from .. import storage

    key = _mesh_key(obj)
    if key is None:
        return None
    entry = _cache.get(key)
    if key in _dirty or (entry is None and key not in _failed):
        if obj.data.is_editmode:
            return entry  # edit-mode data is read when leaving edit mode
        _dirty.discard(key)
        fingerprint = storage.geometry_fingerprint(obj)
        if _fingerprints.get(key) != fingerprint:  # else unchanged (or failing as before)
            entry = _upload(obj, key, fingerprint)
    if entry is None and raise_errors and key in _failed:
        from ..core.errors import TetraQuadError

        raise TetraQuadError(_failed[key])
    return entry


def _upload(obj, key: int, fingerprint: bytes):
    """Read and upload ``obj``'s TetraQuad (whose data has ``fingerprint``) into the
    cache, replacing the entry of ``key``; None, with one line printed, when that fails."""
    from .. import storage
    from .gpu_data import upload

    old = _cache.pop(key, None)
    if old is not None:
        old.free()
        for views in _views.values():
            views.forget(keep=_cache.values())
    _failed.pop(key, None)
    _fingerprints[key] = fingerprint
    try:
        entry = upload(storage.object_to_tetraquad(obj))
    except Exception as exc:  # one line per broken mesh, not one per redraw
        _failed[key] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"TetraQuads: cannot draw '{obj.name}': {_failed[key]}")
        return None
    _cache[key] = entry
    return entry


def visible_items(context) -> list[tuple]:
    """(GPUTetraQuad, world matrix, DisplaySettings) for every visible TetraQuad: each
    visible object, and each instance of one (collection instances, geometry-node
    instances), through the evaluated depsgraph's ``object_instances``."""
    from .. import storage
    from .draw import DisplaySettings

    view_layer = context.view_layer
    space = context.space_data if getattr(context, "space_data", None) and context.space_data.type == "VIEW_3D" else None
    depsgraph = context.evaluated_depsgraph_get()
    items = []
    for instance in depsgraph.object_instances:
        evaluated = instance.instance_object if instance.is_instance else instance.object
        obj = evaluated.original
        if obj.type != "MESH" or not storage.is_tetraquad(obj):
            continue
        if not instance.is_instance:
            visible = obj.visible_get(view_layer=view_layer, viewport=space) if space else obj.visible_get()
            if not visible:
                continue
        data = cached_data(obj)
        if data is None:
            continue
        items.append((data, instance.matrix_world.copy(), DisplaySettings.from_object(obj)))
    return items


def _draw_callback() -> None:
    context = bpy.context
    rv3d = getattr(context, "region_data", None)
    region = getattr(context, "region", None)
    if rv3d is None or region is None:
        return
    try:
        items = visible_items(context)
        if items:
            from .draw import draw

            draw(items, rv3d.view_matrix, rv3d.window_matrix, (region.width, region.height), to_framebuffer_space=True,
                 views=view_state(rv3d))
    except Exception as exc:  # never break the viewport
        print(f"TetraQuads: viewport draw failed: {exc}")


def free_all() -> None:
    """Free every cached upload."""
    for entry in _cache.values():
        entry.free()
    _cache.clear()
    _fingerprints.clear()
    _dirty.clear()
    _failed.clear()
    _views.clear()


def _purge_deleted() -> None:
    if not _cache and not _failed:
        return
    alive = {int(m.session_uid) for m in bpy.data.meshes}
    for key in [k for k in _cache if k not in alive]:
        _cache.pop(key).free()
    for views in _views.values():
        views.forget(keep=_cache.values())
    for table in (_failed, _fingerprints):
        for key in [k for k in table if k not in alive]:
            table.pop(key)
    _dirty.intersection_update(alive)


@persistent
def _on_depsgraph_update(scene, depsgraph) -> None:
    for update in depsgraph.updates:
        id_ = update.id
        if isinstance(id_, bpy.types.Mesh):
            _dirty.add(int(id_.original.session_uid))
        elif isinstance(id_, bpy.types.Object) and update.is_updated_geometry and id_.type == "MESH":
            _dirty.add(int(id_.original.data.session_uid))
    _purge_deleted()


@persistent
def _on_undo_redo(*_args) -> None:
    """Undo and redo may have restored other data into any mesh: check every entry on
    its next draw (uploads of unchanged data are kept)."""
    _dirty.update(_cache)
    _dirty.update(_failed)
    _purge_deleted()


@persistent
def _on_load_post(*_args) -> None:
    free_all()


_HANDLERS = (
    ("depsgraph_update_post", _on_depsgraph_update),
    ("undo_post", _on_undo_redo),
    ("redo_post", _on_undo_redo),
    ("load_post", _on_load_post),
)


def _tag_redraw() -> None:
    wm = getattr(bpy.context, "window_manager", None)
    for window in getattr(wm, "windows", ()):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


def register() -> None:
    global _handle
    if _handle is None:
        _handle = bpy.types.SpaceView3D.draw_handler_add(_draw_callback, (), "WINDOW", "POST_VIEW")
    for name, fn in _HANDLERS:
        lst = getattr(bpy.app.handlers, name)
        if fn not in lst:
            lst.append(fn)
    _tag_redraw()


def unregister() -> None:
    global _handle
    if _handle is not None:
        bpy.types.SpaceView3D.draw_handler_remove(_handle, "WINDOW")
        _handle = None
    for name, fn in _HANDLERS:
        lst = getattr(bpy.app.handlers, name)
        while fn in lst:
            lst.remove(fn)
    free_all()
    from . import batches, draw, program

    draw.release_targets()
    program.clear_cache()
    batches.clear_cache()
    _tag_redraw()
