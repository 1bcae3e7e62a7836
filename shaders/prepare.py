"""A TetraQuad prepared for the GPU ray caster: everything the renderer computes on the
CPU once per upload, as plain numpy arrays (no ``gpu``: testable without a GPU).

- the local frame: everything is stored relative to the centre of the object's box
  (``frame`` maps it to object space: the TetraQuad's origin plus the centre of its
  local box; the quadrics are translated in float64 by that centre only,
  core.quadric.translate), so the cubic's coefficients are formed in float32 without
  the cancellation large coordinates cause, and an origin 10¹² away never meets them;
- only the tetrahedra that may hold a piece of the surface (core.bernstein: all
  Bernstein coefficients of one strict sign means no zero there; drawn or not, the image
  is the same) and the vertices they use;
- the texels of the data textures (shaders/layout.py): ``positions`` (x, y, z, G_x)
  per vertex, ``quadrics`` (the packed a..j, G_y, G_z in three texels) per vertex, with
  G the vertex's node of the smooth gradient (core.normals.SmoothGradient) in the slots
  the position and the packing leave free; ``tets`` (4 vertex indices as floats, exact
  below 2²⁴ vertices), ``bernstein`` (the 20 entries of C's Bernstein form, five
  texels), ``lambda_map`` (the barycentric map, three texels) and ``tet_edges`` (the
  indices of its six edge nodes in ``gradient_nodes`` as floats, three texels per two
  tets: tet 2j in texel 3j and the xy of 3j + 1, tet 2j + 1 in the zw of 3j + 1 and in
  3j + 2) per drawn tetrahedron, ``gradient_nodes`` (x, y, z, 0) the smooth gradient's
  nodes on the drawn tets' edges;
- the back-facing culling of the drawn tets (shaders/culling.py), the cover of the
  full-screen passes (core.hull.covering_hull), front-to-back orders and the tets that
  may cross a near plane, and the wireframe's edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..core.bernstein import bernstein_range, gradient_hull_of, packed_bernstein
from ..core.errors import TetraQuadError
from ..core.hull import covering_hull
from ..core.normals import SmoothGradient, surface_weights
from ..core.quadric import pack, translate
from ..core.tetraquad import TET_EDGES, inverse_edges
from ..core.topology import first_entries_positive
from .culling import BackfaceCulling, FacingAway, RayStarts
from .layout import MAX_VERTICES

#: Margin of the cover around the drawn vertices, relative to the largest side of their
#: box (far above float32 rounding).
COVER_MARGIN = 1e-4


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


@dataclass(eq=False)
class PreparedTetraQuad:
    """The CPU side of one upload (module doc).  ``uploaded_ids``: the original index of
    each drawn tet (the shaders' tet ids index it); ``vertices`` and ``tets``: the drawn
    tets over the vertices they use, local frame; texel arrays are None when nothing
    is drawn."""

    frame: NDArray[np.float64]
    n_tets: int
    uploaded_ids: NDArray[np.int64]
    vertices: NDArray[np.float64]
    tets: NDArray[np.int64]
    bounds: tuple[NDArray[np.float64], NDArray[np.float64]]
    centroids: NDArray[np.float64]
    positions: NDArray[np.float32] | None = None
    quadrics: NDArray[np.float32] | None = None
    tet_texels: NDArray[np.float32] | None = None
    bernstein: NDArray[np.float32] | None = None
    lambda_map: NDArray[np.float32] | None = None
    gradient_nodes: NDArray[np.float32] | None = None
    tet_edges: NDArray[np.float32] | None = None
    cover: tuple[NDArray[np.float64], NDArray[np.int64]] | None = None
    culling: BackfaceCulling | None = None
    n_drawn: int = field(init=False)
    n_vertices: int = field(init=False)

    def __post_init__(self) -> None:
        self.n_drawn, self.n_vertices = int(len(self.tets)), int(len(self.vertices))

    @property
    def cull_ok(self) -> bool:
        """Whether the back-facing culling is sound for eyes outside the box."""
        return self.culling is not None and self.culling.sound

    @staticmethod
    def bucket(forward: NDArray[np.float64]) -> tuple[int, int, int]:
        """The one of 26 directions (a rounded unit vector) a viewing direction falls in."""
        f = np.asarray(forward, dtype=np.float64)
        f = f / max(float(np.linalg.norm(f)), 1e-300)
        return tuple(int(x) for x in np.rint(f * 1.5))

    def front_to_back(self, bucket: tuple[int, int, int]) -> NDArray[np.int64]:
        """The drawn tets (upload ids) ordered front to back along ``bucket``
        (:meth:`bucket`): early depth rejection in the root pass."""
        return np.argsort(self.centroids @ np.asarray(bucket, dtype=np.float64), kind="stable")

    def near_tets(self, mvp: NDArray[np.float64]) -> NDArray[np.int64]:
        """Upload ids of the drawn tets that may cross the near plane for the local-frame
        ``mvp`` (a vertex with clip z < −w or w ≤ 0, as tetra_common.glsl ``project_tet``
        decides in float32, here in float64 with a relative margin far above float32
        rounding, so the list holds every tet the shaders call near)."""
        m = np.asarray(mvp, dtype=np.float64)
        z = self.vertices @ m[2, :3] + m[2, 3]
        w = self.vertices @ m[3, :3] + m[3, 3]
        tol = 1e-4 * (np.abs(z) + np.abs(w))
        vertex_near = (z + w < tol) | (w <= tol)
        return np.flatnonzero(vertex_near[self.tets].any(axis=1))

    def edges(self) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
        """The wireframe: vertex positions and the unique edges of the drawn tets."""
        pairs = np.unique(np.sort(self.tets[:, TET_EDGES].reshape(-1, 2), axis=1), axis=0)
        return self.vertices.astype(np.float32), pairs.astype(np.int32)


def smooth_gradient_texels(smooth: SmoothGradient) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The ``gradient_nodes`` texels (x, y, z, 0 per edge node) and the ``tet_edges``
    texels (each tet's six edge nodes' indices in ``gradient_nodes`` as floats, three
    texels per two tets, module doc) of a smooth gradient (the shaders'
    ``smooth_gradient``, tetra_frag.glsl); the vertices' nodes go into ``positions`` and
    ``quadrics`` (:func:`prepare`)."""
    n_e, n_t = len(smooth.edge_values), len(smooth.tet_edges)
    if n_e >= MAX_VERTICES:
        raise TetraQuadError(f"too many edges for the GPU ray caster: {n_e} (at most {MAX_VERTICES - 1})")
    nodes = np.zeros((n_e, 4), dtype=np.float32)
    nodes[:, :3] = smooth.edge_values
    edges = np.zeros((n_t + n_t % 2, 6), dtype=np.float32)
    edges[:n_t] = smooth.tet_edges
    return nodes, edges.reshape(-1, 4)


def prepare(tq, cull: bool = True) -> PreparedTetraQuad:
    """Prepare a TetraQuad for upload (module doc); ``cull=False`` keeps every tet."""
    if tq.n_vertices >= MAX_VERTICES:
        raise TetraQuadError(f"too many vertices for the GPU ray caster: {tq.n_vertices} (at most {MAX_VERTICES - 1})")
    centre = tq.origin + 0.5 * (tq.vertices.min(axis=0) + tq.vertices.max(axis=0))
    shift = centre - tq.origin  # exactly what centre adds to the origin (Sterbenz), so frame = origin + shift
    frame = np.eye(4)
    frame[:3, 3] = centre
    vertices = tq.vertices - shift
    quadrics = translate(tq.quadrics, shift)
    low, high = bernstein_range(vertices, tq.tets, quadrics)
    keep = ((low <= 0.0) & (high >= 0.0)) if cull else np.ones(tq.n_tets, bool)
    tets = tq.tets[keep]
    used, local = np.unique(tets, return_inverse=True)
    local = local.reshape(tets.shape)
    drawn_vertices = vertices[used]
    bounds = (drawn_vertices.min(axis=0), drawn_vertices.max(axis=0)) if len(used) else (np.zeros(3), np.zeros(3))
    centroids = vertices[tets].mean(axis=1) if len(tets) else np.zeros((0, 3))
    prepared = PreparedTetraQuad(frame, tq.n_tets, np.flatnonzero(keep), drawn_vertices, local, bounds, centroids)
    if len(tets) == 0:
        return prepared
    positions = np.zeros((len(used), 4), dtype=np.float32)
    positions[:, :3] = drawn_vertices
    q = np.zeros((len(used), 12), dtype=np.float32)
    q[:, :10] = pack(quadrics[used])
    packed = packed_bernstein(vertices, tets, quadrics)
    inverse = inverse_edges(vertices, tets)
    smooth = SmoothGradient.from_bernstein(local, len(used), packed, inverse, surface_weights(low[keep], high[keep]))
    positions[:, 3] = smooth.vertex_values[:, 0]
    q[:, 10:] = smooth.vertex_values[:, 1:]
    prepared.positions = positions
    prepared.quadrics = q.reshape(-1, 4)
    prepared.tet_texels = local.astype(np.float32)
    prepared.bernstein = packed.reshape(-1, 4).astype(np.float32)
    prepared.lambda_map = lambda_map(vertices, tets, inverse).reshape(-1, 4)
    prepared.gradient_nodes, prepared.tet_edges = smooth_gradient_texels(smooth)
    lo, hi = bounds
    prepared.cover = covering_hull(drawn_vertices, COVER_MARGIN * max(float((hi - lo).max()), 1e-30))
    sound = first_entries_positive(vertices, tq.tets, quadrics)
    radii = np.linalg.norm(vertices[tets] - centroids[:, None], axis=2).max(axis=1)
    facing = FacingAway(centroids, radii, gradient_hull_of(packed, inverse))
    starts = RayStarts(*bounds, vertices, tq.tets[low <= 0.0]) if sound else None
    prepared.culling = BackfaceCulling(sound, facing, starts)
    return prepared
