"""The one draw function of TetraQuads, shared by the viewport handler and screenshots.

``draw(items, view, projection, viewport_size)`` ray casts each item (its GPU data, its
model matrix, its display settings) into the currently bound framebuffer, depth-tested
(LESS_EQUAL) and writing depth, so TetraQuads and ordinary geometry occlude each other.
``render_offscreen`` wraps it in a float colour + DEPTH_COMPONENT32F framebuffer and reads
back straight-alpha RGBA and window depth (row 0 = top, like core.camera's images).

Cost model on Mesa llvmpipe (measured, bench/render.py): llvmpipe runs the straight-line
code of the fragment shader for every fragment it shades — a discard or an if skips
nothing, even when a whole block of pixels takes it; only a loop stops once no pixel of
the block is still in it — but it skips whole blocks that fail an early depth test,
which it only does for shaders that do not write gl_FragDepth; and it pays per triangle
for every varying.  A band of tetrahedra has ~20 layers per covered pixel.  Hence the
early-depth scheme (:func:`_draw_early_depth`): a short root-test pass without
gl_FragDepth over the tetrahedra's own faces (back faces culled by the rasteriser: the
front faces of a convex cell tile its projection once, so there is no per-view
classification, 4 vertex invocations per tet and 4 smooth varyings) keeps, per pixel,
the nearest tet whose chord has a root (tets are disjoint along a ray, so it holds the
first hit), testing the chord on the tet's Bernstein form of C (20 numbers per tet,
gpu_data); tets facing away are culled there, and one pass over the object's convex
cover solves each covered pixel once.  Also the compile-time shader variants, the exact
Bernstein culling of tets that cannot hold the surface, and, when the object's box
crosses the near plane (the eye inside or just in front of the object), a root-test
draw of the back faces of only the tets crossing it (a back face stands for a ray that
starts inside the tet; their front faces, clipped by the rasteriser, are entries like
any other).  The seed's projected-tetrahedra vertex stage
(tetra_vert.glsl, its CPU twin core/projection.py) draws the single-pass path
(``EARLY_DEPTH = False``, with its own near pass) and the debug view;
``FACE_ROOT = False`` runs the root test over its triangles instead (bench/render.py
``--seed-root``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.camera import inverse, ray_direction_matrix
from . import program
from .settings import SHADINGS, DisplaySettings
from .gpu_data import GPUTetraQuad, upload

#: Draw tetrahedra roughly front to back (early depth rejection in the root pass).
FRONT_TO_BACK = True
#: Root-test pass with early depth, full solve only for the nearest tet with a root
#: (:func:`_draw_early_depth`); False: one pass writing gl_FragDepth.
EARLY_DEPTH = True
#: Skip, in the root pass, tets where C only rises along the view rays (their roots
#: are exits, never first hits), when every ray enters the domain with C > 0 before its
#: first root (core.projection.first_entries_positive) and, when the near plane
#: crosses the box, starts where C > 0 or outside the domain on the outer side of the
#: surface (core.projection.RayStarts; GPUTetraQuad.culling_sound_from).
BACKFACE_CULLING = True
#: Root pass over the tetrahedra's own faces with the Bernstein form
#: (program.root_shader); False: over the seed's projected triangles.
FACE_ROOT = True
#: On a software rasteriser (llvmpipe: vertex work and triangle setup on the calling
#: thread, rasterisation on worker threads), the root pass of at least
#: SPLIT_ROOT_MIN_TETS tets is drawn in ROOT_PASS_PARTS parts with a flush between them,
#: so the workers rasterise the first part while the second is set up (measured: 2-9 %
#: off the frame on 25k-32k drawn tets, nothing on 7k; images bit for bit the same).
#: GPUs get one draw (a framebuffer switch would break their render pass).
ROOT_PASS_PARTS = 2
SPLIT_ROOT_MIN_TETS = 10_000


Item = tuple  # (GPUTetraQuad, model_matrix 4×4, DisplaySettings)


def _as_np(m: Any) -> NDArray[np.float64]:
    return np.array([list(row) for row in m], dtype=np.float64) if not isinstance(m, np.ndarray) else np.asarray(m, dtype=np.float64)


def _mathutils(m: NDArray[np.float64]):
    from mathutils import Matrix

    return Matrix(m.tolist())


def _pack_params(
    model_view: NDArray, mvp: NDArray, settings: DisplaySettings, viewport: Sequence[float], to_fb: bool,
    perspective: bool, debug: bool = False,
) -> NDArray[np.float32]:
    """TetraParams (shaders/program.PARAMS_STRUCT) as std140 float32 (mat4 column-major);
    ``eye`` = :func:`eye_point`, ``ray_dir`` = core.camera.ray_direction_matrix."""
    normal = np.eye(4)
    normal[:3, :3] = inverse(model_view)[:3, :3].T  # model_view is affine
    shading = program.SHADING_IDS["DEBUG" if debug else settings.shading if settings.shading in SHADINGS else "PHONG"]
    mode = np.array(
        [shading, program.NORMAL_IDS.get(settings.normal_mode, 0), max(int(settings.bisection_iterations), 0),
         max(int(settings.newton_iterations), 0)],
        dtype=np.int32,
    )
    flags = np.array([int(to_fb), int(perspective), 0, 0], dtype=np.int32)
    floats = np.concatenate([
        model_view.T.ravel(), inverse(mvp).T.ravel(), normal.T.ravel(),
        np.asarray(settings.color, dtype=np.float64).ravel()[:4], np.asarray(viewport, dtype=np.float64)[:4],
    ]).astype(np.float32)
    eye = eye_point(model_view, perspective).astype(np.float32)
    ray_dir = np.eye(4)
    ray_dir[:3, :3] = ray_direction_matrix(mvp)
    out = np.concatenate([floats, mode.view(np.float32), flags.view(np.float32), eye, ray_dir.T.ravel().astype(np.float32)])
    assert out.size == program.PARAMS_FLOATS
    return out


def object_eye(model_view: NDArray, perspective: bool) -> NDArray[np.float64]:
    """Object-space eye (x, y, z, 1), or for orthographic views the ray direction (d, 0)."""
    inv_mv = inverse(model_view)
    return inv_mv[:, 3].copy() if perspective else np.append(inv_mv[:3, :3] @ [0.0, 0.0, -1.0], 0.0)


def eye_point(model_view: NDArray, perspective: bool) -> NDArray[np.float64]:
    """The eye as a homogeneous object-space point: (x, y, z, 1), or for orthographic
    views the point at infinity behind the viewer, (−d, 0) (d the ray direction)."""
    e = object_eye(model_view, perspective)
    return e if perspective else np.append(-e[:3], 0.0)


def mirrored(mvp: NDArray, model_view: NDArray, perspective: bool) -> bool:
    """True when a face wound counter-clockwise seen from the eye's side projects
    clockwise on the screen (a mirroring model matrix or projection): the root pass's
    back-face culling then flips its front-face rule.  Decided on a small triangle
    unprojected from a counter-clockwise window triangle."""
    inv = inverse(mvp)
    pts = np.array([[0.0, 0.0, 0.0, 1.0], [0.1, 0.0, 0.0, 1.0], [0.0, 0.1, 0.0, 1.0]]) @ inv.T
    a, b, c = pts[:, :3] / pts[:, 3:]
    e = eye_point(model_view, perspective)
    toward_eye = e[:3] - e[3] * a
    # the orientation of (b - a, c - a, toward_eye): a 3×3 determinant, written out
    # (np.cross is slow on single vectors, np.linalg.det goes through threaded LAPACK)
    (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) = b - a, c - a, toward_eye
    return bool(x0 * (y1 * z2 - z1 * y2) - y0 * (x1 * z2 - z1 * x2) + z0 * (x1 * y2 - y1 * x2) < 0.0)


def crosses_near_plane(bounds: tuple[NDArray, NDArray], mvp: NDArray) -> bool:
    """True when some point of the box (object space) lies in front of the near plane
    (clip z < −w) or behind the eye: then some tetrahedron may cross the near plane.
    z + w is affine in the position, so the box corners decide."""
    lo, hi = bounds
    corners = np.array([[(hi if (i >> k) & 1 else lo)[k] for k in range(3)] + [1.0] for i in range(8)])
    clip = corners @ mvp.T
    return bool(((clip[:, 2] + clip[:, 3] < 0) | (clip[:, 3] <= 0)).any())


def near_polygon(mvp: NDArray) -> NDArray[np.float64]:
    """(4, 3) the corners of the viewport's near-plane rectangle (NDC z = −1) in the
    space ``mvp`` maps from: where the view rays start."""
    ndc = np.array([[x, y, -1.0, 1.0] for x, y in ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0))])
    h = ndc @ inverse(mvp).T
    return h[:, :3] / h[:, 3:]


def _is_perspective(projection: NDArray) -> bool:
    return abs(projection[3, 3]) < 0.5


def draw(
    items: Iterable[Item],
    view_matrix: ArrayLike,
    projection_matrix: ArrayLike,
    viewport_size: Sequence[int],
    to_framebuffer_space: bool = True,
    *,
    _debug: bool = False,
) -> None:
    """Ray cast every item into the bound framebuffer; restores gpu.state afterwards.

    items: (GPUTetraQuad, model matrix, DisplaySettings) triples; matrices 4×4 (numpy or
    mathutils), column-vector convention of core.camera.
    """
    import gpu

    V = _as_np(view_matrix)
    P = _as_np(projection_matrix)
    items = [it for it in items if it[0] is not None and it[0].n_drawn > 0]
    if not items:
        return
    batch = program.corner_batch(max(it[0].n_drawn for it in items))
    vp = gpu.state.viewport_get()
    viewport = (float(vp[0]), float(vp[1]), float(vp[2] or viewport_size[0]), float(vp[3] or viewport_size[1]))
    depth_test = gpu.state.depth_test_get()
    depth_mask = gpu.state.depth_mask_get()
    blend = gpu.state.blend_get()
    try:
        gpu.state.depth_test_set("LESS_EQUAL")
        gpu.state.depth_mask_set(True)
        gpu.state.face_culling_set("NONE")
        gpu.state.blend_set("NONE")
        wire = []
        for data, model, settings in items:
            M = _as_np(model) @ data.frame  # the data's local frame → world
            MV = V @ M
            MVP = P @ MV
            if FRONT_TO_BACK:
                data.sort_for_view(inverse(MV)[:3, :3] @ np.array([0.0, 0.0, -1.0]))  # MV is affine
            near = crosses_near_plane(data.bounds, MVP)
            shading = "DEBUG" if _debug else settings.shading if settings.shading in SHADINGS else "PHONG"
            exact = settings.normal_mode != "BLENDED" or shading == "FIELD"
            if _debug or not EARLY_DEPTH:
                ubo = gpu.types.GPUUniformBuf(
                    gpu.types.Buffer("FLOAT", program.PARAMS_FLOATS,
                                     _pack_params(MV, MVP, settings, viewport, to_framebuffer_space, _is_perspective(P), _debug))
                )
                data._ubo = ubo  # keep alive until the draw is flushed
                _draw_tets(data, MVP, ubo, program.tetra_shader(False, shading, exact, to_framebuffer_space, "DIRECT"), batch)
                if near and data.near_tets(MVP):
                    _draw_tets(data, MVP, ubo, program.tetra_shader(True, shading, exact, to_framebuffer_space, "DIRECT"), batch,
                               data.n_near, order=data.near_order)
            else:
                _draw_early_depth(data, MV, MVP, settings, viewport, near, shading, exact, to_framebuffer_space, batch, _is_perspective(P))
            if settings.show_wireframe and not _debug:
                wire.append((data, MV, settings))
        if wire:
            _draw_wireframe(wire, P, to_framebuffer_space)
    finally:
        gpu.state.depth_test_set(depth_test)
        gpu.state.depth_mask_set(depth_mask)
        gpu.state.blend_set(blend)


def _draw_tets(
    data: GPUTetraQuad, MVP: NDArray, ubo, shader, batch, count: int | None = None, per_tet: int = 12, parts: int = 1,
    order=None,
) -> None:
    """Draw the first ``count`` tets of the draw order (all by default; ``order``: of
    that R32F texture of upload ids instead of ``data.order``) with ``shader``, in
    ``parts`` consecutive ranges with a flush of the queued work between them."""
    n = data.n_drawn if count is None else count
    if n <= 0:
        return  # (an element count of 0 would draw the whole batch)
    ends = np.linspace(0, n, max(int(parts), 1) + 1).astype(int)
    for i, (a, b) in enumerate(zip(ends[:-1], ends[1:])):
        if i:
            _flush()
        _bind_tet_shader(shader, data, MVP, ubo, order)
        batch.draw_range(shader, elem_start=per_tet * int(a), elem_count=per_tet * int(b - a))


_flush_target: list = []


def _flush() -> None:
    """Hand the queued draws to the GPU (to llvmpipe's rasteriser threads) without
    waiting: a clear of a 1×1 framebuffer, bound and unbound (the gpu module has no
    flush of its own)."""
    import gpu

    if not _flush_target:
        tex = gpu.types.GPUTexture((1, 1), format="R32F")
        _flush_target.append((tex, gpu.types.GPUFrameBuffer(color_slots=(tex,))))
    fb = _flush_target[0][1]
    with fb.bind():
        fb.clear(color=(0.0, 0.0, 0.0, 0.0))


def _root_parts(n_root: int) -> int:
    """ROOT_PASS_PARTS on a software OpenGL rasteriser for large root passes, else 1."""
    import gpu

    if n_root < SPLIT_ROOT_MIN_TETS:
        return 1
    software = gpu.platform.backend_type_get() == "OPENGL" and gpu.platform.device_type_get() == "SOFTWARE"
    return ROOT_PASS_PARTS if software else 1


_hit_targets: dict[tuple[int, int], "HitTarget"] = {}


def release_targets() -> None:
    """Drop the cached render targets (root-pass targets per viewport size, the flush
    target); they are made again on the next draw."""
    _hit_targets.clear()
    _flush_target.clear()


class HitTarget:
    """Targets of the early-depth scheme, the size of the viewport, reused across frames:
    ``ids`` (R32F, the tetrahedron of each pixel's first hit, −1 for none), ``hits``
    (RGBA32F: rgb = colour of the first hit, a = its window depth, 1 for none) and one
    DEPTH_COMPONENT32F buffer shared by their framebuffers."""

    def __init__(self, width: int, height: int) -> None:
        import gpu

        self.size = (int(width), int(height))
        self.ids = gpu.types.GPUTexture(self.size, format="R32F")
        self.color = gpu.types.GPUTexture(self.size, format="RGBA32F")
        self.depth = gpu.types.GPUTexture(self.size, format="DEPTH_COMPONENT32F")
        self.ids_framebuffer = gpu.types.GPUFrameBuffer(depth_slot=self.depth, color_slots=(self.ids,))
        self.framebuffer = gpu.types.GPUFrameBuffer(depth_slot=self.depth, color_slots=(self.color,))

    @classmethod
    def get(cls, width: int, height: int) -> "HitTarget":
        key = (int(width), int(height))
        target = _hit_targets.get(key)
        if target is None:
            while len(_hit_targets) >= 4:  # a few viewports' sizes, oldest dropped
                _hit_targets.pop(next(iter(_hit_targets)))
            target = _hit_targets[key] = cls(*key)
        return target


def _bind_tet_shader(shader, data: GPUTetraQuad, MVP: NDArray, ubo, order=None) -> None:
    shader.bind()
    shader.uniform_float("mvp", _mathutils(MVP))
    shader.uniform_block("params", ubo)
    shader.uniform_sampler("positions", data.positions)
    shader.uniform_sampler("quadrics", data.quadrics)
    shader.uniform_sampler("tets", data.tets)
    shader.uniform_sampler("order", data.order if order is None else order)
    shader.uniform_sampler("bernstein", data.bernstein)
    shader.uniform_sampler("lambda_map", data.lambda_map)


def _cover(data: GPUTetraQuad, MVP: NDArray, near: bool):
    """The cover of this frame's screen passes: the data's convex hull
    (core.projection.covering_hull), or, when the object crosses the near plane (the eye
    may be inside the hull), a quad over the whole viewport, unprojected to object space
    (homogeneous) through this frame's MVP."""
    if not near:
        return data.cover
    ndc = np.array([[x, y, 0.0, 1.0] for x, y in program.SCREEN_QUAD_NDC])
    return program.cover_batch(ndc @ inverse(MVP).T)


def _draw_cover(shader, cover, near: bool) -> None:
    """Draw ``cover`` (:func:`_cover`) with the bound ``shader``: the hull with its back
    faces culled (with the eye outside a convex mesh, either side tiles its projection
    once), the near-plane quad as it is."""
    import gpu

    if near:
        cover.draw(shader)
        return
    gpu.state.face_culling_set("BACK")
    try:
        cover.draw(shader)
    finally:
        gpu.state.face_culling_set("NONE")


def _draw_early_depth(data, MV, MVP, settings, viewport, near, shading, exact, to_fb, batch, perspective) -> None:
    """Root test and resolve passes into a :class:`HitTarget`, then the composite into
    the bound framebuffer.

    1. ROOT: the root test only (program.root_shader: the tets' faces, back faces
       culled, the chord's cubic from the tet's Bernstein form), no gl_FragDepth (so
       llvmpipe tests depth before the shader), depth test LESS_EQUAL writing the
       rasterised entry depth and the tet's id: the target ends with the nearest tet
       whose chord has a root.  Tets are disjoint along the ray, so that tet holds the
       first hit.  Tets facing away from the eye are not drawn here
       (:meth:`GPUTetraQuad.cull_for_eye`) when every ray enters the domain with C > 0
       before its first root (core.projection.first_entries_positive) and, with the
       near plane in the box, starts where that holds too
       (:meth:`GPUTetraQuad.culling_sound_from`): there C only rises along the rays,
       so their roots are never first hits.  Large root passes are drawn in parts on
       software rasterisers (:data:`ROOT_PASS_PARTS`).
       The rasteriser clips faces at the near plane, so the front faces of tets
       crossing it are entries as well.  The rays that start inside a tet meet none
       of its front faces: when the box crosses the near plane, a second draw
       (``root_shader(near_faces=True)``) takes the back faces of only the tets that
       may cross it (:meth:`GPUTetraQuad.near_tets`); one whose ray starts inside the
       tet stands for the chord near plane → exit and writes depth 0 (gl_FragDepth,
       so this small draw tests depth late).  (After the seed's projected triangles,
       which leave those tets out, the draw takes both sides of their faces.)
    2. RESOLVE: one pass over the object's cover (:func:`_draw_cover`) at the far
       plane, depth test GREATER (pixels without a tet are rejected before shading):
       the pixel's ray from the near plane clipped by that tet, the root and the
       shading; colour and hit depth (or "no hit") go to the colour target.  Each pixel
       is solved once, with no second vertex stage.
    3. composite: a pass over the same cover writes colour and gl_FragDepth of the
       hits into the bound framebuffer, depth-tested against the scene (only pixels
       the root pass kept count).
    """
    import gpu

    w, h = int(viewport[2]), int(viewport[3])
    target = HitTarget.get(w, h)
    params = _pack_params(MV, MVP, settings, (0.0, 0.0, w, h), False, perspective)
    ubo = gpu.types.GPUUniformBuf(gpu.types.Buffer("FLOAT", program.PARAMS_FLOATS, params))
    cull = BACKFACE_CULLING and data.culling_sound_from(near_polygon(MVP) if near else None)
    cover = _cover(data, MVP, near)  # one per frame, for the resolve and the composite
    n_root = data.cull_for_eye(object_eye(MV, perspective) if cull else None)
    data._ubo = ubo
    with target.ids_framebuffer.bind():
        gpu.state.viewport_set(0, 0, w, h)
        target.ids_framebuffer.clear(color=(-1.0, 0.0, 0.0, 0.0), depth=1.0)
        gpu.state.depth_test_set("LESS_EQUAL")
        gpu.state.depth_mask_set(True)
        if FACE_ROOT:
            gpu.state.face_culling_set("BACK")
            gpu.state.front_facing_set(mirrored(MVP, MV, perspective))
            try:
                _draw_tets(data, MVP, ubo, program.root_shader(), program.face_batch(data.n_drawn), n_root, per_tet=12,
                           parts=_root_parts(n_root))
            finally:
                gpu.state.face_culling_set("NONE")
                gpu.state.front_facing_set(False)
        else:
            _draw_tets(data, MVP, ubo, program.tetra_shader(False, shading, False, False, "ROOT"), batch, n_root)
        if near and data.near_tets(MVP):
            # the back faces of the tets crossing the near plane, after the others
            # (gl_FragDepth: late depth test, but few tets); both sides after the seed's
            # triangles, which leave these tets out
            gpu.state.face_culling_set("FRONT" if FACE_ROOT else "NONE")
            gpu.state.front_facing_set(mirrored(MVP, MV, perspective))
            try:
                _draw_tets(data, MVP, ubo, program.root_shader(near_faces=True), program.face_batch(data.n_drawn),
                           data.n_near, order=data.near_order)
            finally:
                gpu.state.face_culling_set("NONE")
                gpu.state.front_facing_set(False)
    with target.framebuffer.bind():
        gpu.state.viewport_set(0, 0, w, h)
        gpu.state.depth_test_set("GREATER")
        gpu.state.depth_mask_set(False)
        shader = program.resolve_shader(shading, exact)
        _bind_tet_shader(shader, data, MVP, ubo)
        shader.uniform_sampler("ids", target.ids)
        _draw_cover(shader, cover, near)
    gpu.state.viewport_set(*(int(x) for x in viewport))
    gpu.state.depth_test_set("LESS_EQUAL")
    gpu.state.depth_mask_set(True)
    shader = program.composite_shader(to_fb)
    shader.bind()
    shader.uniform_float("mvp", _mathutils(MVP))
    shader.uniform_float("offset", (float(viewport[0]), float(viewport[1])))
    shader.uniform_float("alpha", float(np.asarray(settings.color, dtype=np.float64).ravel()[3]))
    shader.uniform_sampler("hits", target.color)
    shader.uniform_sampler("ids", target.ids)
    shader.uniform_int("check_ids", 1)
    _draw_cover(shader, cover, near)


def _draw_wireframe(wire, P: NDArray, to_fb: bool) -> None:
    import gpu

    shader = gpu.shader.from_builtin("UNIFORM_COLOR")
    gpu.state.blend_set("ALPHA")
    gpu.state.depth_mask_set(False)
    with gpu.matrix.push_pop(), gpu.matrix.push_pop_projection():
        gpu.matrix.load_projection_matrix(_mathutils(P))
        for data, MV, settings in wire:
            batch = data.edge_batch(shader)
            if batch is None:
                continue
            gpu.matrix.load_matrix(_mathutils(MV))
            shader.bind()
            shader.uniform_float("color", tuple(settings.wire_color))
            batch.draw(shader)


# ---------------------------------------------------------------------------------------
# offscreen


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


def render_offscreen(
    items: Iterable[Item],
    view: ArrayLike,
    projection: ArrayLike,
    width: int,
    height: int,
    *,
    before=None,
    _debug: bool = False,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Render items offscreen → (rgba (H,W,4) float32 straight alpha on a transparent
    background, depth (H,W) float32 window depth, 1.0 where empty), row 0 = top.

    ``before(view, projection)``, when given, draws other geometry first (depth-tested
    against it).  Initialises the GPU in background mode.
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
        draw(items, view, projection, (target.width, target.height), to_framebuffer_space=False, _debug=_debug)
        return _read(fb, target.width, target.height)


def render_tetraquad(
    tq, view: ArrayLike, projection: ArrayLike, width: int, height: int,
    settings: DisplaySettings | None = None, model_matrix: ArrayLike | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Upload one TetraQuad and render it offscreen (see :func:`render_offscreen`)."""
    from .gpu_init import ensure_gpu

    ensure_gpu()
    data = upload(tq)
    try:
        M = np.eye(4) if model_matrix is None else model_matrix
        return render_offscreen([(data, M, settings or DisplaySettings())], view, projection, width, height)
    finally:
        data.free()
