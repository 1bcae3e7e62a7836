"""TetraQuad → GPU data for the ray caster (vertex pulling from RGBA32F textures).

Layout (all textures 2D, at most :data:`TEXTURE_WIDTH` texels wide, element i at texel
(i mod width, i div width)):

- ``positions``: one texel per vertex (x, y, z, 0)            16 bytes / vertex
- ``quadrics``: three texels per vertex, the packed (a..j, 0, 0) 48 bytes / vertex
- ``tets``: one texel per drawn tetrahedron, its 4 vertex indices as floats (exact
  below 2²⁴ vertices), in upload order                          16 bytes / tet
- ``bernstein``: five texels per drawn tetrahedron, the 20 entries of C's Bernstein
  form over it (core.projection.packed_bernstein), upload order 80 bytes / tet
- ``lambda_map``: three texels per drawn tetrahedron, row k = (∇λ_k+1, v0_k): the rows
  of the inverse edge matrix (p ↦ λ_1..3 = E⁻¹ (p − v0), inverted in float64) and
  the first vertex, upload order                                48 bytes / tet
- ``order`` (R32F): the current draw order, upload ids           4 bytes / tet
- ``cover``: a batch of the convex hull around the uploaded vertices (a few hundred
  triangles), the geometry of the screen passes (shaders/draw.py)

Re-sorting for a new view re-uploads ``order`` only.

Everything is stored in a local frame centred on the object's bounding box
(``frame`` maps it to object space; the quadrics are translated exactly in float64,
Q' = Tᵀ Q T): the cubic's coefficients are then computed in float32 without the
cancellation that large coordinates cause (measured on the bunny scan: 43 lost pixels
of 13,430 at 400×300 in place, 6 in the local frame).

Only tetrahedra that may hold a piece of the surface are uploaded
(:func:`core.projection.may_contain_surface`, exact: the others cannot produce a pixel),
and only the vertices they use.  The tet-edge line batch of the wireframe overlay is
built on first request.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..core.errors import TetraQuadError
from ..core.quadric import pack
from ..core.tetraquad import TET_EDGES, inverse_edges
from ..core.quadric import transform as quadric_transform
from ..core.projection import (
    FacingAway, RayStarts, bernstein_range, covering_hull, first_entries_positive, gradient_hull_of, packed_bernstein,
)
from .program import cover_batch

#: Width of the data textures: a power of two (the shaders use shifts and masks;
#: llvmpipe's maximum size is 16384).
TEXTURE_WIDTH_LOG2 = 10
TEXTURE_WIDTH = 1 << TEXTURE_WIDTH_LOG2
#: Margin of the cover (core.projection.covering_hull) around the uploaded vertices,
#: relative to the largest side of their box.
COVER_MARGIN = 1e-4
#: Largest vertex count whose indices survive the float storage exactly.
MAX_VERTICES = 1 << 24


def texture_layout(n: int, width: int = TEXTURE_WIDTH) -> tuple[int, int]:
    """(width, height) of a 2D texture holding n texels, width fixed (a power of two)."""
    n = max(int(n), 1)
    return width, -(-n // width)


def _texture(texels: NDArray[np.float32]):
    """An RGBA32F texture of (n, 4) texels, or R32F of (n,) values; and its bytes."""
    import gpu

    texels = np.asarray(texels, dtype=np.float32)
    n = len(texels)
    w, h = texture_layout(n)
    limit = gpu.capabilities.max_texture_size_get()
    if h > limit:
        raise TetraQuadError(f"TetraQuad too large for the GPU ray caster: {n} texels need {h} texture rows (at most {limit})")
    data = np.zeros((h * w,) + texels.shape[1:], dtype=np.float32)
    data[:n] = texels
    buf = gpu.types.Buffer("FLOAT", data.size, data.ravel())
    fmt = "RGBA32F" if texels.ndim == 2 else "R32F"
    return gpu.types.GPUTexture((w, h), format=fmt, data=buf), data.nbytes


def lambda_map(
    vertices: NDArray[np.float64], tets: NDArray[np.int64], inverse: NDArray[np.float64] | None = None
) -> NDArray[np.float32]:
    """(M, 3, 4) per tetrahedron the rows (∇λ_k, v0_k), k = 1..3, of its barycentric map
    λ_1..3 = E⁻¹ (p − v0) with E = [v1 − v0, v2 − v0, v3 − v0] (λ_0 = 1 − the others),
    inverted in float64 (the ``lambda_map`` texture: the shaders' chords and gradients
    without a float32 inverse per pixel); ``inverse``: E⁻¹ when already computed
    (core.tetraquad.inverse_edges)."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(tets)
    out = np.empty((len(t), 3, 4), dtype=np.float32)
    out[:, :, :3] = inverse_edges(v, t) if inverse is None else inverse
    out[:, :, 3] = v[t[:, 0]]
    return out


class GPUTetraQuad:
    """GPU textures of one TetraQuad.

    Attributes: ``n_tets`` (all), ``n_drawn`` (uploaded), ``n_vertices`` (uploaded),
    ``nbytes`` (bytes of GPU memory held), ``bytes_per_tet`` (over all tets),
    ``uploaded_ids`` (original index of each uploaded tet: the shaders' tet ids index
    it), ``tet_ids`` (original index of each uploaded tet, in the current draw order).

    The ``order`` texture is kept sorted roughly front to back for the latest view
    direction (:meth:`sort_for_view`, re-sorted when the direction leaves its bucket),
    for early depth rejection in the root pass; :meth:`cull_for_eye` then moves the
    tets facing away from the eye behind the others (``n_front`` come first).
    """

    def __init__(self, tq, cull: bool = True) -> None:
        import gpu  # noqa: F401  (raises in background mode before ensure_gpu)

        if tq.n_vertices >= MAX_VERTICES:
            raise TetraQuadError(f"too many vertices for the GPU ray caster: {tq.n_vertices} (at most {MAX_VERTICES - 1})")
        origin = 0.5 * (tq.vertices.min(axis=0) + tq.vertices.max(axis=0))
        #: local frame → object space (a translation)
        self.frame = np.eye(4)
        self.frame[:3, 3] = origin
        vertices = tq.vertices - origin
        quadrics = quadric_transform(tq.quadrics, np.linalg.inv(self.frame))
        low, high = bernstein_range(vertices, tq.tets, quadrics)
        keep = ((low <= 0.0) & (high >= 0.0)) if cull else np.ones(tq.n_tets, bool)
        tets = tq.tets[keep]
        used, local = np.unique(tets, return_inverse=True)
        local = local.reshape(tets.shape)
        self.n_tets = tq.n_tets
        self.n_drawn = int(len(tets))
        self.n_vertices = int(len(used))
        self._edges_src = (vertices[used], local)
        self._local = local
        self._centroids = vertices[tets].mean(axis=1) if len(tets) else np.zeros((0, 3))
        self.uploaded_ids = np.flatnonzero(keep)
        self.tet_ids = self.uploaded_ids
        self._bucket = None
        #: bounding box of the uploaded vertices (local frame)
        self.bounds = (vertices[used].min(axis=0), vertices[used].max(axis=0)) if len(used) else (np.zeros(3), np.zeros(3))
        self._edges = None
        self._ubo = None  # the uniform buffer of the latest draw, kept alive with the data
        self.nbytes = 0
        self.positions = self.quadrics = self.tets = self.bernstein = self.order = self.cover = None
        self.lambda_map = None
        self.cull_ok = False
        self._starts = None
        self._near_key = None
        self._near_order = None
        self.near_ids = np.zeros(0, dtype=np.int64)
        self.n_near = 0
        self._order = np.arange(self.n_drawn)
        self._view_key = None
        self.n_front = self.n_drawn
        if self.n_drawn == 0:
            return
        pos = np.zeros((len(used), 4), dtype=np.float32)
        pos[:, :3] = vertices[used]
        q = np.zeros((len(used), 12), dtype=np.float32)
        q[:, :10] = pack(quadrics[used])
        self.positions, b0 = _texture(pos)
        self.quadrics, b1 = _texture(q.reshape(-1, 4))
        self.tets, b2 = _texture(local.astype(np.float32))
        packed = packed_bernstein(vertices, tets, quadrics)
        inverse = inverse_edges(vertices, tets)
        self.bernstein, b3 = _texture(packed.reshape(-1, 4))
        self.order, b4 = _texture(np.arange(self.n_drawn, dtype=np.float32))
        self.lambda_map, b5 = _texture(lambda_map(vertices, tets, inverse).reshape(-1, 4))
        #: back-facing culling (shaders/draw.py): rays enter the domain with C > 0
        #: (core.projection.first_entries_positive), and per drawn tet the hull of ∇C
        #: and the bounding sphere (CPU side)
        self.cull_ok = first_entries_positive(vertices, tq.tets, quadrics)
        if self.cull_ok:
            #: where rays may start with the culling still sound (near plane in the box)
            self._starts = RayStarts(*self.bounds, vertices, tq.tets[low <= 0.0])
        #: the cover of the screen passes (shaders/draw.py): a convex mesh around the
        #: uploaded vertices, a hair outside them (far above float32 rounding)
        lo, hi = self.bounds
        cover_v, cover_f = covering_hull(vertices[used], COVER_MARGIN * max(float((hi - lo).max()), 1e-30))
        self.cover = cover_batch(cover_v, cover_f)
        self._cover_bytes = 16 * len(cover_v) + 12 * len(cover_f)
        radii = np.linalg.norm(vertices[tets] - self._centroids[:, None], axis=2).max(axis=1)
        self._facing_away = FacingAway(self._centroids, radii, gradient_hull_of(packed, inverse))
        self.nbytes = b0 + b1 + b2 + b3 + b4 + b5 + self._cover_bytes

    def sort_for_view(self, forward: NDArray[np.float64]) -> None:
        """Order the drawn tets front to back along ``forward`` (object-space viewing
        direction), re-uploading the tet texture only when the direction moves to
        another of the 26 buckets (rounded unit vector)."""
        if self.n_drawn == 0:
            return
        f = np.asarray(forward, dtype=np.float64)
        f = f / max(float(np.linalg.norm(f)), 1e-300)
        bucket = tuple(int(x) for x in np.rint(f * 1.5))
        if bucket == self._bucket:
            return
        self._bucket = bucket
        self._order = np.argsort(self._centroids @ np.asarray(bucket, dtype=np.float64), kind="stable")
        self._view_key = None
        self._upload_order(self._order)
        self.n_front = self.n_drawn

    def _upload_order(self, order: NDArray[np.int64]) -> None:
        texture, _ = _texture(order.astype(np.float32))
        self.order = texture
        self.tet_ids = self.uploaded_ids[order]

    def cull_for_eye(self, eye: NDArray[np.float64] | None) -> int:
        """Move the tets facing away from ``eye`` (object space (x, y, z, 1), or the ray
        direction (d, 0); :class:`core.projection.FacingAway`) behind the others in the
        ``tets`` texture, keeping the front-to-back order, and return how many come
        first (``n_front``): the root pass draws only those.  ``None``: no culling."""
        if self.n_drawn == 0:
            return 0
        if eye is None:
            key = None
        else:
            key = (self._bucket, tuple(np.round(np.asarray(eye, dtype=np.float64), 9)))
        if key == self._view_key:
            return self.n_front
        if eye is None:
            order, n_front = self._order, self.n_drawn
        else:
            away = self._facing_away(eye)[self._order]
            order = np.concatenate([self._order[~away], self._order[away]])
            n_front = int((~away).sum())
        self._upload_order(order)
        self._view_key = key
        self.n_front = n_front
        return n_front

    def culling_sound_from(self, near_corners: NDArray[np.float64] | None) -> bool:
        """Whether the back-facing culling is sound for rays starting on the near-plane
        polygon ``near_corners`` (K, 3) in the local frame (None: the near plane misses
        the box): ``cull_ok`` and, for a near plane in the box,
        :meth:`core.projection.RayStarts.plane_is_safe`."""
        if not self.cull_ok:
            return False
        if near_corners is None:
            return True
        return self._starts is not None and self._starts.plane_is_safe(near_corners)

    def near_tets(self, mvp: NDArray[np.float64]) -> int:
        """Upload, as ``near_order`` (R32F, upload ids), the drawn tets that may cross the
        near plane for the local-frame ``mvp`` (a vertex with clip z < −w or w ≤ 0, as
        tetra_common.glsl ``project_tet`` decides in float32, here in float64 with a
        relative margin far above float32 rounding, so the list holds every tet the
        shaders call near); returns their number (``n_near``).  The near-plane draws
        of shaders/draw.py take only those."""
        if self.n_drawn == 0:
            return 0
        m = np.asarray(mvp, dtype=np.float64)
        key = m.tobytes()
        if key == self._near_key:
            return self.n_near
        verts, local = self._edges_src
        z = verts @ m[2, :3] + m[2, 3]
        w = verts @ m[3, :3] + m[3, 3]
        tol = 1e-4 * (np.abs(z) + np.abs(w))
        vertex_near = (z + w < tol) | (w <= tol)
        near = vertex_near[local].any(axis=1)
        ids = np.flatnonzero(near)
        #: upload ids of the drawn tets that may cross the near plane (near_order)
        self.near_ids = ids
        self.n_near = len(ids)
        self._near_order = _texture(ids.astype(np.float32))[0] if len(ids) else None
        self._near_key = key
        return self.n_near

    @property
    def near_order(self):
        """The texture of :meth:`near_tets` (None when no tet crosses)."""
        return self._near_order

    @property
    def bytes_per_tet(self) -> float:
        return self.nbytes / max(self.n_tets, 1)

    def edge_batch(self, shader):
        """LINES batch of the unique edges of the drawn tetrahedra (built once)."""
        if self._edges is None and self.n_drawn:
            from gpu_extras.batch import batch_for_shader

            verts, local = self._edges_src
            pairs = np.unique(np.sort(local[:, TET_EDGES].reshape(-1, 2), axis=1), axis=0)
            self._edges = batch_for_shader(
                shader, "LINES", {"pos": verts.astype(np.float32)}, indices=pairs.astype(np.int32)
            )
            self._edges_bytes = int(verts.size * 4 + pairs.size * 4)
            self.nbytes += self._edges_bytes
        return self._edges

    def free(self) -> None:
        """Drop the GPU resources (Blender frees them with the Python objects)."""
        self.positions = self.quadrics = self.tets = self.bernstein = self.order = self.cover = None
        self.lambda_map = None
        self._edges = self._ubo = self._near_order = None
        self._near_key = None
        self.nbytes = 0
        self.n_drawn = 0
        self._bucket = None


def upload(tq, cull: bool = True) -> GPUTetraQuad:
    """Upload a TetraQuad (textures); needs a GPU context (ensure_gpu in background)."""
    return GPUTetraQuad(tq, cull=cull)
