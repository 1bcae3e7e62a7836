"""Offscreen pictures of TetraQuads, for the screenshot operator and the command line.

:func:`render_offscreen` runs the one draw function (shaders/draw.py) into a float
colour + DEPTH_COMPONENT32F framebuffer and reads back straight-alpha RGBA and window
depth, row 0 = top (core.camera's image convention).  :func:`render_tetraquad` renders a
TetraQuad value, :func:`render_objects` the TetraQuad objects of a scene with the
viewport's uploads (shaders/viewport.py), :func:`scene_depth` the window depth of the
rest of a scene for compositing, and :func:`write_png` / :func:`read_png` move the
pixels to and from image files through Blender's image API.
"""

from __future__ import annotations

import os
from typing import Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.camera import frame_bounds
from ..core.errors import TetraQuadError
from .draw import DEFAULT_OPTIONS, DrawOptions, Item, draw
from .settings import DisplaySettings

#: Object types whose evaluated mesh takes part in :func:`scene_depth`.
SCENE_GEOMETRY_TYPES = {"MESH", "CURVE", "SURFACE", "META", "FONT"}


# ---------------------------------------------------------------------------------------
# targets and read back


def _read(fb, width: int, height: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    color = fb.read_color(0, 0, width, height, 4, 0, "FLOAT")
    color.dimensions = width * height * 4
    rgba = np.array(color, dtype=np.float32).reshape(height, width, 4)[::-1]
    depth = fb.read_depth(0, 0, width, height)
    depth.dimensions = width * height
    z = np.array(depth, dtype=np.float32).reshape(height, width)[::-1]
    return np.ascontiguousarray(rgba), np.ascontiguousarray(z)


class OffscreenTarget:
    """A float RGBA + DEPTH_COMPONENT32F framebuffer of a given size (reusable)."""

    def __init__(self, width: int, height: int) -> None:
        import gpu

        self.width, self.height = int(width), int(height)
        self.color = gpu.types.GPUTexture((self.width, self.height), format="RGBA32F")
        self.depth = gpu.types.GPUTexture((self.width, self.height), format="DEPTH_COMPONENT32F")
        self.framebuffer = gpu.types.GPUFrameBuffer(depth_slot=self.depth, color_slots=(self.color,))

    def read(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        with self.framebuffer.bind():
            return _read(self.framebuffer, self.width, self.height)


# ---------------------------------------------------------------------------------------
# rendering


def render_offscreen(
    items: Iterable[Item], view: ArrayLike, projection: ArrayLike, width: int, height: int, *, before=None,
    views=None, options: DrawOptions = DEFAULT_OPTIONS,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Render items offscreen → (rgba (H,W,4) float32 straight alpha on a transparent
    background, depth (H,W) float32 window depth, 1.0 where empty), row 0 = top.

    ``before(view, projection)``, when given, draws other geometry first (depth-tested
    against it); ``views`` and ``options`` go to draw() (shaders/views.ViewState, a
    fresh one by default; DrawOptions).  Initialises the GPU in background mode.
    """
    import gpu

    from .gpu_init import ensure_gpu

    ensure_gpu()
    target = OffscreenTarget(width, height)
    fb = target.framebuffer
    with fb.bind():
        gpu.state.viewport_set(0, 0, target.width, target.height)
        fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
        if before is not None:
            before(view, projection)
        draw(items, view, projection, (target.width, target.height), to_framebuffer_space=False, views=views,
             options=options)
        return _read(fb, target.width, target.height)


def render_tetraquad(
    tq, view: ArrayLike, projection: ArrayLike, width: int, height: int,
    settings: DisplaySettings | None = None, model_matrix: ArrayLike | None = None,
    options: DrawOptions = DEFAULT_OPTIONS,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Upload one TetraQuad and render it offscreen (see :func:`render_offscreen`)."""
    from .gpu_data import upload
    from .gpu_init import ensure_gpu

    ensure_gpu()
    data = upload(tq)
    try:
        M = np.eye(4) if model_matrix is None else model_matrix
        return render_offscreen([(data, M, settings or DisplaySettings())], view, projection, width, height,
                                options=options)
    finally:
        data.free()


# ---------------------------------------------------------------------------------------
# scene objects


def world_bounds(objects: Iterable) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Axis-aligned world bounds of the objects' bounding boxes (in float64: the exact
    vertices of a TetraQuad object, storage.object_bounds, whose float32 ``bound_box``
    rounds an object far from the origin)."""
    from .. import storage

    corners = []
    for obj in objects:
        lo, hi = storage.object_bounds(obj)
        box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        M = np.array(obj.matrix_world, dtype=np.float64)
        corners.append(box @ M[:3, :3].T + M[:3, 3])
    if not corners:
        raise TetraQuadError("no TetraQuad objects to frame")
    pts = np.concatenate(corners)
    return pts.min(axis=0), pts.max(axis=0)


def frame_objects(objects: Sequence, aspect: float) -> tuple[NDArray, NDArray]:
    """(view, projection) of the automatic framing of the objects (core.camera.frame_bounds)."""
    lo, hi = world_bounds(objects)
    return frame_bounds(lo, hi, aspect=aspect)


def render_objects(
    objects: Sequence, view: NDArray, projection: NDArray, width: int, height: int
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Ray cast the TetraQuad objects (each with its world matrix and display settings)
    offscreen; returns (rgba (H,W,4), window depth (H,W)), row 0 = top.  The uploads are
    the viewport's (:func:`shaders.viewport.cached_data`: made once, kept while the data
    is unchanged), except for objects in edit mode, uploaded for this image only."""
    from .. import storage
    from .gpu_data import upload
    from .gpu_init import ensure_gpu
    from .viewport import cached_data

    ensure_gpu()
    uploads = []
    try:
        items = []
        for obj in objects:
            if obj.data.is_editmode:  # the cache holds the data from before edit mode
                gpu_tq = upload(storage.object_to_tetraquad(obj))
                uploads.append(gpu_tq)
            else:
                gpu_tq = cached_data(obj, raise_errors=True)
            if gpu_tq is None:
                raise TetraQuadError(f"'{obj.name}' holds no TetraQuad")
            items.append((gpu_tq, np.array(obj.matrix_world, dtype=np.float64), DisplaySettings.from_object(obj)))
        return render_offscreen(items, view, projection, width, height)
    finally:
        for gpu_tq in uploads:
            gpu_tq.free()


def scene_depth(context, exclude: Iterable, view: NDArray, projection: NDArray, width: int,
                height: int) -> NDArray[np.float32]:
    """Window depth (H, W), row 0 = top, of the visible renderable objects other than
    ``exclude``, rasterised offscreen with the same matrices as the TetraQuads."""
    import gpu
    from gpu_extras.batch import batch_for_shader
    from mathutils import Matrix

    skip = {o.name for o in exclude}
    depsgraph = context.evaluated_depsgraph_get()
    triangles = []
    for obj in context.scene.objects:
        if obj.name in skip or obj.type not in SCENE_GEOMETRY_TYPES or obj.hide_render:
            continue
        if not obj.visible_get(view_layer=context.view_layer):
            continue
        ob_eval = obj.evaluated_get(depsgraph)
        try:
            mesh = ob_eval.to_mesh()
        except RuntimeError:
            continue
        try:
            if mesh is None or len(mesh.polygons) == 0:
                continue
            mesh.calc_loop_triangles()
            co = np.empty(3 * len(mesh.vertices), dtype=np.float32)
            mesh.vertices.foreach_get("co", co)
            tri = np.empty(3 * len(mesh.loop_triangles), dtype=np.int32)
            mesh.loop_triangles.foreach_get("vertices", tri)
            M = np.array(ob_eval.matrix_world, dtype=np.float64)
            world = co.reshape(-1, 3).astype(np.float64) @ M[:3, :3].T + M[:3, 3]
            triangles.append(world[tri].astype(np.float32))
        finally:
            ob_eval.to_mesh_clear()
    depth = np.ones((height, width), dtype=np.float32)
    if not triangles:
        return depth
    positions = np.concatenate(triangles)
    shader = gpu.shader.from_builtin("UNIFORM_COLOR")
    batch = batch_for_shader(shader, "TRIS", {"pos": positions})
    offscreen = gpu.types.GPUOffScreen(width, height)
    try:
        with offscreen.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
            gpu.state.depth_test_set("LESS_EQUAL")
            gpu.state.depth_mask_set(True)
            gpu.state.face_culling_set("NONE")
            with gpu.matrix.push_pop(), gpu.matrix.push_pop_projection():
                gpu.matrix.load_matrix(Matrix(np.asarray(view, dtype=np.float64).tolist()))
                gpu.matrix.load_projection_matrix(Matrix(np.asarray(projection, dtype=np.float64).tolist()))
                shader.uniform_float("color", (1.0, 1.0, 1.0, 1.0))
                batch.draw(shader)
            buf = fb.read_depth(0, 0, width, height)
            depth = np.array(buf.to_list(), dtype=np.float32).reshape(height, width)[::-1]
            gpu.state.depth_test_set("NONE")
            gpu.state.depth_mask_set(False)
    finally:
        offscreen.free()
    return np.ascontiguousarray(depth)


def composite_over(
    tq_rgba: NDArray, tq_depth: NDArray, scene_rgba: NDArray, depth_of_scene: NDArray
) -> NDArray[np.float32]:
    """TetraQuad pixels in front of the scene (window depth test), alpha-composited over
    the scene image; elsewhere the scene image."""
    tq_rgba = np.asarray(tq_rgba, dtype=np.float32)
    scene_rgba = np.asarray(scene_rgba, dtype=np.float32)
    front = (np.asarray(tq_depth) < 1.0) & (np.asarray(tq_depth) <= np.asarray(depth_of_scene))
    a = np.where(front, tq_rgba[..., 3], 0.0)[..., None]
    out_a = a + scene_rgba[..., 3:4] * (1.0 - a)
    premult = tq_rgba[..., :3] * a + scene_rgba[..., :3] * scene_rgba[..., 3:4] * (1.0 - a)
    rgb = np.divide(premult, out_a, out=np.zeros_like(premult), where=out_a > 1e-8)
    return np.concatenate([rgb, out_a], axis=-1).astype(np.float32)


# ---------------------------------------------------------------------------------------
# image files


def write_png(path: str | os.PathLike, rgba: NDArray) -> None:
    """Write an (H, W, 4) float image (row 0 = top, values in [0, 1]) as an 8-bit RGBA PNG,
    read back to check it is complete (``Image.save`` does not report a short write):
    OSError (ENOSPC on a full disk) when it is not."""
    import bpy

    from ..core.outputs import check_written, verify_png, writer_failure

    rgba = np.clip(np.asarray(rgba, dtype=np.float32), 0.0, 1.0)
    height, width = rgba.shape[:2]
    image = bpy.data.images.new("tetraquad_screenshot", width=width, height=height, alpha=True, float_buffer=False)
    try:
        image.alpha_mode = "STRAIGHT"
        image.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).ravel())
        image.filepath_raw = str(path)
        image.file_format = "PNG"
        try:
            image.save()
        except RuntimeError as exc:
            raise writer_failure(path, f"Blender could not save it ({' '.join(str(exc).split())})") from None
    finally:
        bpy.data.images.remove(image)
    check_written(path, verify_png(path, width, height))


def read_png(path: str | os.PathLike) -> NDArray[np.float32]:
    """(H, W, 4) float32 pixels of an image file, row 0 = top."""
    import bpy

    image = bpy.data.images.load(str(path), check_existing=False)
    try:
        width, height = image.size
        channels = image.channels
        px = np.empty(width * height * channels, dtype=np.float32)
        image.pixels.foreach_get(px)
    finally:
        bpy.data.images.remove(image)
    px = px.reshape(height, width, channels)[::-1]
    if channels == 3:
        px = np.concatenate([px, np.ones_like(px[..., :1])], axis=-1)
    return np.ascontiguousarray(px)
