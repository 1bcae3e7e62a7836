"""Viewport drawing of TetraQuad objects: a ``SpaceView3D`` ``POST_VIEW`` draw handler.

Every visible TetraQuad object is ray cast with its world matrix through the shared
:func:`shaders.draw.draw`, depth-tested against the scene (so it occludes and is occluded
by ordinary objects).  GPU data is cached per mesh datablock (keyed by its
``session_uid``; linked duplicates share one upload and draw with their own matrices)
and rebuilt when the data changes (``depsgraph_update_post`` geometry updates,
``undo_post``/``redo_post``, and a persistent ``load_post``); entries whose mesh is gone
are freed, and everything is freed on unregister.  No ``bpy`` object is held between
draws: objects are looked up afresh on every draw.  Nothing here touches ``gpu`` at
register time or in background mode (the handler is never called there).
"""

from __future__ import annotations

import bpy
from bpy.app.handlers import persistent

_handle = None
#: mesh session_uid → GPUTetraQuad
_cache: dict[int, object] = {}
#: mesh session_uids whose data changed since their upload
_dirty: set[int] = set()
#: mesh session_uids whose last upload failed (not retried until the data changes)
_failed: dict[int, str] = {}


def _mesh_key(obj) -> int | None:
    data = getattr(obj, "data", None)
    return None if data is None else int(data.session_uid)


def gpu_memory_bytes(obj) -> int:
    """Bytes of GPU memory held for this object's TetraQuad (0 when not uploaded)."""
    key = _mesh_key(obj)
    entry = _cache.get(key) if key is not None else None
    return int(getattr(entry, "nbytes", 0) or 0)


def cached_data(obj):
    """The GPUTetraQuad drawn for ``obj``, uploading it if needed (needs a GPU context)."""
    from .. import storage
    from .gpu_data import upload

    key = _mesh_key(obj)
    if key is None:
        return None
    entry = _cache.get(key)
    stale = entry is None or key in _dirty
    if stale and obj.data.is_editmode:
        return entry  # edit-mode data is read when leaving edit mode
    if stale:
        if key in _failed and key not in _dirty:
            return None
        _dirty.discard(key)
        if entry is not None:
            entry.free()
            _cache.pop(key, None)
        try:
            entry = upload(storage.object_to_tetraquad(obj))
        except Exception as exc:  # one line per broken mesh, not one per redraw
            _failed[key] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            print(f"TetraQuads: cannot draw '{obj.name}': {_failed[key]}")
            return None
        _failed.pop(key, None)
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

            draw(items, rv3d.view_matrix, rv3d.window_matrix, (region.width, region.height), to_framebuffer_space=True)
    except Exception as exc:  # never break the viewport
        print(f"TetraQuads: viewport draw failed: {exc}")


def free_all() -> None:
    """Free every cached upload."""
    for entry in _cache.values():
        entry.free()
    _cache.clear()
    _dirty.clear()
    _failed.clear()


def _purge_deleted() -> None:
    if not _cache and not _failed:
        return
    alive = {int(m.session_uid) for m in bpy.data.meshes}
    for key in [k for k in _cache if k not in alive]:
        _cache.pop(key).free()
    for key in [k for k in _failed if k not in alive]:
        _failed.pop(key)


@persistent
def _on_depsgraph_update(scene, depsgraph) -> None:
    for update in depsgraph.updates:
        id_ = update.id
        if isinstance(id_, bpy.types.Mesh):
            _dirty.add(int(id_.original.session_uid))
            _failed.pop(int(id_.original.session_uid), None)
        elif isinstance(id_, bpy.types.Object) and update.is_updated_geometry and id_.type == "MESH":
            key = int(id_.original.data.session_uid)
            _dirty.add(key)
            _failed.pop(key, None)
    _purge_deleted()


@persistent
def _on_undo_redo(*_args) -> None:
    free_all()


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
    from . import draw, program

    draw.release_targets()
    program.clear_cache()
    _tag_redraw()
