"""The one draw function of TetraQuads, shared by the viewport handler and screenshots.

``draw(items, view, projection, viewport_size)`` ray casts each item (its GPU data, its
model matrix, its display settings) into the currently bound framebuffer, depth-tested
(LESS_EQUAL) and writing depth, so TetraQuads and ordinary geometry occlude each other.
Offscreen pictures wrap it (shaders/offscreen.py).

Three passes per item (:func:`_draw_item`):

1. *root test* (program.root_shader) over the tetrahedra's own faces, back faces culled
   by the rasteriser (the front faces of a convex cell tile its projection once, 4
   vertex invocations per tet), no gl_FragDepth (so the depth test runs before the
   shader): per fragment the chord through the tet is tested for a root on the tet's
   Bernstein form of C, and the depth test keeps the nearest tet whose chord has one
   (tets are disjoint along a ray, so it holds the first hit);
2. *resolve* (program.resolve_shader), once per covered pixel over the object's convex
   cover: the pixel's ray clipped by that tet, the root nearest the viewer and its
   shading, into a hit target;
3. *composite* (program.composite_shader): colour and gl_FragDepth of the hits into the
   bound framebuffer, depth-tested against the scene.

The root pass skips the tets facing away from the eye when that is sound
(shaders/culling.py), and draws tets roughly front to back (early depth rejection);
both are per view (shaders/views.py).  When the object's box crosses the near plane,
the rasteriser clips the faces there, so the front faces of the tets it cuts are entries
like any other; the rays that start inside a tet meet none of its front faces, so a
second root-test draw takes the back faces of only the tets that may cross the near
plane (a back face stands for a ray starting inside the tet).  These choices follow the
cost of a software rasteriser (Mesa llvmpipe runs a fragment shader's straight-line code
for every fragment it shades, skips blocks failing an early depth test only for shaders
that do not write gl_FragDepth, and pays per triangle for every varying); they are as
right for GPUs.

:class:`DrawOptions` are the draw's explicit variants: the culling forced off or on,
the root pass's parts, and programs or passes replaced for measurements (bench/).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.camera import eye_point, inverse, is_perspective, object_eye
from . import batches, program
from .gpu_data import GPUTetraQuad
from .layout import PARAMS_FLOATS, normal_of, pack_params, shading_of
from .settings import DisplaySettings
from .views import TetView, ViewState

Item = tuple  # (GPUTetraQuad, model_matrix 4×4, DisplaySettings)

#: On a software rasteriser (llvmpipe: vertex work and triangle setup on the calling
#: thread, rasterisation on worker threads), the root pass of at least
#: SPLIT_ROOT_MIN_TETS tets is drawn in ROOT_PASS_PARTS parts with a flush between them,
#: so the workers rasterise the first part while the second is set up (images bit for
#: bit the same).  GPUs get one draw (a framebuffer switch would break their render pass).
ROOT_PASS_PARTS = 2
SPLIT_ROOT_MIN_TETS = 10_000


@dataclass(frozen=True)
class DrawOptions:
    """Explicit variants of :func:`draw` (the defaults are the product's).

    backface_culling: "AUTO" (skip the tets facing away from the eye where that is sound,
                      shaders/culling.py), "OFF", or "FORCE" (even where it is not: shows
                      what the soundness test prevents).
    root_parts:       parts of the root pass (None: :data:`ROOT_PASS_PARTS` for large
                      passes on software rasterisers, else 1).
    root_pass:        False leaves the root pass out: the resolve and the composite read
                      the ids the previous frame of the same size left (a measurement of
                      everything but the root test).
    root_shader, resolve_shader: programs replacing program.root_shader() and
                      program.resolve_shader() (stand-ins with the same resources).
    on_pass:          called with "root", "resolve", "composite" before each pass and
                      "end" after the last, per item (timing each pass).
    """

    backface_culling: str = "AUTO"
    root_parts: int | None = None
    root_pass: bool = True
    root_shader: Any = None
    resolve_shader: Any = None
    on_pass: Callable[[str], None] | None = None

    def __post_init__(self) -> None:
        if self.backface_culling not in ("AUTO", "OFF", "FORCE"):
            raise ValueError(f"backface_culling must be AUTO, OFF or FORCE, got {self.backface_culling!r}")


DEFAULT_OPTIONS = DrawOptions()


def _as_np(m: Any) -> NDArray[np.float64]:
    return np.array([list(row) for row in m], dtype=np.float64) if not isinstance(m, np.ndarray) else np.asarray(m, dtype=np.float64)


def _mathutils(m: NDArray[np.float64]):
    from mathutils import Matrix

    return Matrix(m.tolist())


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


def draw(
    items: Iterable[Item],
    view_matrix: ArrayLike,
    projection_matrix: ArrayLike,
    viewport_size: Sequence[int],
    to_framebuffer_space: bool = True,
    *,
    views: ViewState | None = None,
    options: DrawOptions = DEFAULT_OPTIONS,
) -> None:
    """Ray cast every item into the bound framebuffer; restores gpu.state afterwards.

    items: (GPUTetraQuad, model matrix, DisplaySettings) triples; matrices 4×4 (numpy or
    mathutils), column-vector convention of core.camera.  ``views``: the per-view state
    of the view being drawn (a fresh one when None: a one-off picture).
    """
    import gpu

    V = _as_np(view_matrix)
    P = _as_np(projection_matrix)
    items = [it for it in items if it[0] is not None and it[0].n_drawn > 0]
    if not items:
        return
    views = ViewState() if views is None else views
    views.begin_frame()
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
            MV = V @ _as_np(model) @ data.frame  # the data's local frame → eye
            _draw_item(data, views.of(data), MV, P @ MV, settings, viewport, to_framebuffer_space,
                       is_perspective(P), options)
            if settings.show_wireframe:
                wire.append((data, MV, settings))
        if wire:
            _draw_wireframe(wire, P)
    finally:
        gpu.state.depth_test_set(depth_test)
        gpu.state.depth_mask_set(depth_mask)
        gpu.state.blend_set(blend)


def _draw_tets(data: GPUTetraQuad, order, MVP: NDArray, ubo, shader, batch, count: int, parts: int = 1) -> None:
    """Draw the first ``count`` tets of the draw order ``order`` (R32F texture of upload
    ids) with ``shader``, 12 indices per tet, in ``parts`` consecutive ranges with a
    flush of the queued work between them."""
    if count <= 0:
        return  # (an element count of 0 would draw the whole batch)
    ends = np.linspace(0, count, max(int(parts), 1) + 1).astype(int)
    for i, (a, b) in enumerate(zip(ends[:-1], ends[1:])):
        if i:
            _flush()
        _bind_tet_shader(shader, data, order, MVP, ubo)
        batch.draw_range(shader, elem_start=12 * int(a), elem_count=12 * int(b - a))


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


def _root_parts(n_root: int, options: DrawOptions) -> int:
    """The root pass's parts: the options', else ROOT_PASS_PARTS on a software OpenGL
    rasteriser for large root passes, else 1."""
    import gpu

    if options.root_parts is not None:
        return max(int(options.root_parts), 1)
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
    """Scratch targets of the passes, the size of the viewport, reused across frames and
    views (each draw overwrites them): ``ids`` (R32F, the tetrahedron of each pixel's
    first hit, −1 for none), ``color`` (RGBA32F: rgb = colour of the first hit, a = its
    window depth, 1 for none) and one DEPTH_COMPONENT32F buffer shared by their
    framebuffers."""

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


def _bind_tet_shader(shader, data: GPUTetraQuad, order, MVP: NDArray, ubo) -> None:
    shader.bind()
    shader.uniform_float("mvp", _mathutils(MVP))
    shader.uniform_block("params", ubo)
    shader.uniform_sampler("positions", data.positions)
    shader.uniform_sampler("quadrics", data.quadrics)
    shader.uniform_sampler("tets", data.tets)
    shader.uniform_sampler("order", order)
    shader.uniform_sampler("bernstein", data.bernstein)
    shader.uniform_sampler("lambda_map", data.lambda_map)


def _draw_cover(shader, cover, near: bool) -> None:
    """Draw ``cover`` with the bound ``shader``: the hull with its back faces culled
    (with the eye outside a convex mesh, either side tiles its projection once), the
    near-plane quad (batches.screen_cover) as it is."""
    import gpu

    if near:
        cover.draw(shader)
        return
    gpu.state.face_culling_set("BACK")
    try:
        cover.draw(shader)
    finally:
        gpu.state.face_culling_set("NONE")


def _culls(data: GPUTetraQuad, MVP: NDArray, near: bool, options: DrawOptions) -> bool:
    """Whether this frame's root pass skips the tets facing away from the eye."""
    if options.backface_culling == "OFF" or data.prepared.culling is None:
        return False
    if options.backface_culling == "FORCE":
        return True
    return data.culling_sound_from(near_polygon(MVP) if near else None)


def _draw_item(data: GPUTetraQuad, tv: TetView, MV: NDArray, MVP: NDArray, settings: DisplaySettings,
               viewport: tuple[float, float, float, float], to_fb: bool, perspective: bool,
               options: DrawOptions) -> None:
    """Root test and resolve passes into a :class:`HitTarget`, then the composite into
    the bound framebuffer (module doc).  The near-plane draw of the root pass writes
    depth 0 where a back face stands for a ray starting inside its tet (gl_FragDepth:
    a late depth test, but only for the few tets crossing the near plane)."""
    import gpu

    step = options.on_pass or (lambda name: None)
    w, h = int(viewport[2]), int(viewport[3])
    target = HitTarget.get(w, h)
    near = crosses_near_plane(data.bounds, MVP)
    shading = shading_of(settings)
    tv.sort(inverse(MV)[:3, :3] @ np.array([0.0, 0.0, -1.0]))  # MV is affine
    n_root = tv.cull(object_eye(MV, perspective) if _culls(data, MVP, near, options) else None)
    params = pack_params(MV, MVP, settings, (0.0, 0.0, w, h), False, perspective)
    ubo = gpu.types.GPUUniformBuf(gpu.types.Buffer("FLOAT", PARAMS_FLOATS, params))
    tv.ubo = ubo  # alive until the GPU has used it
    cover = batches.screen_cover(MVP) if near else data.cover
    if options.root_pass:
        step("root")
        with target.ids_framebuffer.bind():
            gpu.state.viewport_set(0, 0, w, h)
            target.ids_framebuffer.clear(color=(-1.0, 0.0, 0.0, 0.0), depth=1.0)
            gpu.state.depth_test_set("LESS_EQUAL")
            gpu.state.depth_mask_set(True)
            faces = batches.face_batch(data.n_drawn)
            gpu.state.front_facing_set(mirrored(MVP, MV, perspective))
            try:
                gpu.state.face_culling_set("BACK")
                _draw_tets(data, tv.order, MVP, ubo, options.root_shader or program.root_shader(), faces, n_root,
                           parts=_root_parts(n_root, options))
                if near and tv.near(MVP):
                    # the back faces of the tets crossing the near plane, after the others
                    gpu.state.face_culling_set("FRONT")
                    _draw_tets(data, tv.near_order, MVP, ubo, program.root_shader(near_faces=True), faces, tv.n_near)
            finally:
                gpu.state.face_culling_set("NONE")
                gpu.state.front_facing_set(False)
    step("resolve")
    with target.framebuffer.bind():
        gpu.state.viewport_set(0, 0, w, h)
        gpu.state.depth_test_set("GREATER")
        gpu.state.depth_mask_set(False)
        shader = options.resolve_shader or program.resolve_shader(shading, normal_of(settings))
        _bind_tet_shader(shader, data, tv.order, MVP, ubo)
        shader.uniform_sampler("ids", target.ids)
        shader.uniform_sampler("gradient_nodes", data.gradient_nodes)
        shader.uniform_sampler("tet_edges", data.tet_edges)
        _draw_cover(shader, cover, near)
    step("composite")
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
    step("end")


def _draw_wireframe(wire, P: NDArray) -> None:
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
