"""Projected tetrahedra: the seed's geometry stage (brief §2.2), the CPU twin of
``shaders/tetra_vert.glsl``.

Each tetrahedron is projected to the screen and split into the triangles of its
projection (Shirley–Tuchman):

1. The affine dependence λ of the four projected points ŝ_i = (x, y, 1) (Σ λ_i ŝ_i = 0,
   λ_i = ± the doubled area of the other three, :func:`affine_dependence`) decides the
   combinatorics; the seed's angular sort and strict crossing tests dropped projections
   with a vertex on an edge of (or onto another vertex of) the others' triangle — tets
   with an edge or face parallel to the view ray — although they cover a non-zero area.
   The vertices are then listed as v1 v2 v3 v4 (``order``; rings start at the lowest
   vertex, counter-clockwise).
2. Two λ positive and two negative: the projection is a quadrilateral whose diagonals
   v1v3 and v2v4 (equal signs) cross at c, at parameters t = λ3 / (λ1 + λ3) and
   u = λ4 / (λ2 + λ4), both in (0, 1): **four triangles** (c, v1, v2), (c, v2, v3),
   (c, v3, v4), (c, v4, v1).  c lifts onto both 3D edges; the nearer lift is c_in, the
   farther c_out, and Q_in / Q_out interpolate the edge-end quadrics there.
3. Otherwise the vertex of largest |λ|, v3, projects into (or onto the boundary of) the
   triangle v1 v2 v4, with barycentric coordinates −λ_i / λ3 ≥ 0: **three triangles**
   (v3, v1, v2), (v3, v2, v4), (v3, v4, v1) (the fourth of the 12 corners is a
   degenerate triangle; on the boundary one of the three has zero area).
   v3's partner is the point of face v1 v2 v4 behind (or in front of) it, with those
   barycentric coordinates; the nearer of the two is c_in.  The case is THREE_FRONT when
   v3 is the nearer one, THREE_BACK otherwise.
4. Projections of zero hull area (Σ|λ| / 4 ≤ :data:`AREA_EPSILON`: all four vertices on
   one line, e.g. four vertices coplanar with the eye) are DEGENERATE and dropped.
   Tetrahedra with a vertex in front of the near plane (or behind the eye) cannot be
   projected: they are NEAR and are ray cast with fragment-side ray/tet clipping instead
   (the pixel's ray from the near to the far plane clipped by the tet's barycentric
   coordinates).
5. At the silhouette corners p_in = p_out = the vertex, Q_in = Q_out = its quadric.

Correction to the seed: screen-space parameters are not 3D parameters under
perspective.  The lift of a screen point onto a 3D edge or face uses perspective-correct
weights (screen barycentrics divided by clip w, renormalised), so c_in and c_out lie
exactly on the pixel's ray.

Every corner is expressed as two weight vectors over the tetrahedron's own four
vertices, ``w_in`` and ``w_out`` (each sums to 1): p_in = Σ w_in[i] v_i,
Q_in = Σ w_in[i] Q_i, and likewise for the out side.  The rasterised position of a corner
is the clip position of p_in.

Also here: :func:`may_contain_surface`, the exact Bernstein–Bézier test that culls
tetrahedra whose cubic C cannot vanish (drawn or not, the image is the same).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from math import factorial
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quadric as _q
from .tetraquad import inverse_edges

#: Case ids (shared with the vertex stage, see ``shaders/tetra_common.glsl``).
DEGENERATE = 0
FOUR = 1
THREE_FRONT = 2
THREE_BACK = 3
NEAR = 4
CASE_NAMES = {DEGENERATE: "DEGENERATE", FOUR: "FOUR", THREE_FRONT: "THREE_FRONT", THREE_BACK: "THREE_BACK", NEAR: "NEAR"}

#: Projected area (NDC units², of the projected vertices' hull) below which a
#: projection counts as degenerate.
AREA_EPSILON = 1e-12
#: Corners of one tetrahedron in the vertex stage: 4 triangles × 3.
CORNERS = 12


@dataclass
class Projection:
    """Classification of M projected tetrahedra.

    case     (M,) int        one of DEGENERATE, FOUR, THREE_FRONT, THREE_BACK, NEAR
    order    (M, 4) int      local vertex indices sorted as v1 v2 v3 v4
    w_in     (M, 12, 4)      weights of p_in / Q_in over the tet's vertices, per corner
    w_out    (M, 12, 4)      weights of p_out / Q_out
    corner_ok (M, 12) bool   False for corners of dropped triangles (degenerate slot,
                             DEGENERATE and NEAR tets)
    """

    case: NDArray[np.int64]
    order: NDArray[np.int64]
    w_in: NDArray[np.float64]
    w_out: NDArray[np.float64]
    corner_ok: NDArray[np.bool_]

    def triangles(self, m: int) -> list[tuple[tuple[NDArray, NDArray], ...]]:
        """Triangle list of tetrahedron m: each triangle is three (w_in, w_out) corners."""
        out = []
        for tri in range(4):
            k = slice(3 * tri, 3 * tri + 3)
            if self.corner_ok[m, k].all():
                out.append(tuple(zip(self.w_in[m, k], self.w_out[m, k])))
        return out


def clip_positions(vertices: ArrayLike, tets: ArrayLike, mvp: ArrayLike) -> NDArray[np.float64]:
    """(M, 4, 4) clip-space positions of each tet's vertices: mvp @ v̂."""
    v = np.asarray(vertices, dtype=np.float64)[np.asarray(tets)]
    return _q.homogeneous(v) @ np.asarray(mvp, dtype=np.float64).T


def _cross2(a: NDArray, b: NDArray) -> NDArray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def affine_dependence(s: NDArray[np.float64]) -> NDArray[np.float64]:
    """(M, 4) λ with Σ_i λ_i ŝ_i = 0 for four screen points s (M, 4, 2), ŝ = (x, y, 1).

    λ_i = (−1)^i det[ŝ_j ŝ_k ŝ_l] ({j, k, l} the other three, ascending), so Σ λ_i = 0
    and |λ_i| / 2 is the area of the triangle of the other three.  The signs give the
    projection's combinatorics (the Radon partition of the four points): two positive
    and two negative → the segments joining equal signs cross (a quadrilateral hull);
    otherwise the vertex of largest |λ| lies in the triangle of the others (inside or on
    its boundary), with barycentric coordinates −λ_i / λ_k.  Zeros (a vertex on an edge
    of the others' triangle, coincident projections) need no special case."""

    def orient(a: int, b: int, c: int) -> NDArray:
        return _cross2(s[:, b] - s[:, a], s[:, c] - s[:, a])

    return np.stack([orient(1, 2, 3), -orient(0, 2, 3), orient(0, 1, 3), -orient(0, 1, 2)], axis=1)


def _canonical_ring(ring: NDArray[np.int64], s: NDArray[np.float64]) -> NDArray[np.int64]:
    """Rotate each ring (M, n) of vertex ids to start at its lowest vertex (min y, then
    min x) and run counter-clockwise (reversed when its first three turn clockwise)."""
    M, n = ring.shape
    rows = np.arange(M)[:, None]
    p = s[rows, ring]  # (M, n, 2)
    first = np.lexsort((p[..., 0], p[..., 1]), axis=-1)[:, 0]
    ring = ring[rows, (first[:, None] + np.arange(n)) % n]
    p = s[rows, ring]
    cw = _cross2(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]) < 0
    return np.where(cw[:, None], ring[:, (0, *range(n - 1, 0, -1))], ring)


def _unit(i: NDArray[np.int64]) -> NDArray[np.float64]:
    return np.eye(4)[i]


def classify(clip: ArrayLike) -> Projection:
    """Classify tetrahedra from their clip-space vertices (M, 4, 4) (see module doc)."""
    c = np.asarray(clip, dtype=np.float64)
    M = len(c)
    rows = np.arange(M)
    w = c[..., 3]
    near = ((c[..., 2] < -w) | (w <= 0)).any(axis=1)
    w_safe = np.where(np.abs(w) > 1e-300, w, 1.0)
    ndc = c[..., :3] / w_safe[..., None]
    xy = ndc[..., :2]

    # --- combinatorics from the affine dependence λ of the four screen points
    lam = affine_dependence(xy)
    pos, neg = lam > 0, lam < 0
    four = (pos.sum(axis=1) == 2) & (neg.sum(axis=1) == 2)
    area = 0.25 * np.abs(lam).sum(axis=1)  # hull area (quadrilateral or triangle)
    # four: ring (a, c, b, d) with diagonals a b (λ > 0) and c d (λ < 0)
    p_ids = np.argsort(~pos, axis=1, kind="stable")[:, :2]
    n_ids = np.argsort(~neg, axis=1, kind="stable")[:, :2]
    ring4 = np.stack([p_ids[:, 0], n_ids[:, 0], p_ids[:, 1], n_ids[:, 1]], axis=1)
    # three: inner vertex k = argmax |λ|, the ring of the other three
    k = np.argmax(np.abs(lam), axis=1)
    ring3 = np.argsort(np.arange(4)[None] == k[:, None], axis=1, kind="stable")[:, :3]
    order = np.empty((M, 4), dtype=np.int64)
    order[four] = _canonical_ring(ring4[four], xy[four]) if four.any() else ring4[four]
    three = ~four
    if three.any():
        r3 = _canonical_ring(ring3[three], xy[three])
        order[three] = np.stack([r3[:, 0], r3[:, 1], k[three], r3[:, 2]], axis=1)
    o = order
    lo = lam[rows[:, None], o]  # λ of v1..v4
    wo = w_safe[rows[:, None], o]  # clip w of v1..v4
    E = _unit(o.reshape(-1)).reshape(M, 4, 4)  # E[:, k] = unit weights of v_{k+1}

    # four: the diagonals v1v3 and v2v4 cross at screen parameters t = λ3 / (λ1 + λ3),
    # u = λ4 / (λ2 + λ4), both in (0, 1); perspective-correct lifts onto the two edges
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(four, lo[:, 2] / (lo[:, 0] + lo[:, 2]), 0.5)
        u = np.where(four, lo[:, 3] / (lo[:, 1] + lo[:, 3]), 0.5)
    a13 = (t / wo[:, 2]) / ((1 - t) / wo[:, 0] + t / wo[:, 2])
    a24 = (u / wo[:, 3]) / ((1 - u) / wo[:, 1] + u / wo[:, 3])
    w13 = (1 - a13)[:, None] * E[:, 0] + a13[:, None] * E[:, 2]
    w24 = (1 - a24)[:, None] * E[:, 1] + a24[:, None] * E[:, 3]

    # three: barycentrics of v3 in the screen triangle v1 v2 v4 (−λ_i / λ3, clamped to
    # ≥ 0 against rounding), lifted perspective-correctly onto the face
    l3 = np.where(lo[:, 2] != 0, lo[:, 2], 1.0)
    b = np.maximum(-lo[:, [0, 1, 3]] / l3[:, None], 0.0)
    pb = b / wo[:, [0, 1, 3]]
    with np.errstate(divide="ignore", invalid="ignore"):
        pb = pb / pb.sum(axis=1, keepdims=True)
    w_face = pb[:, :1] * E[:, 0] + pb[:, 1:2] * E[:, 1] + pb[:, 2:3] * E[:, 3]
    w_v3 = E[:, 2]

    def depth_of(weights: NDArray) -> NDArray:
        cl = np.einsum("mk,mkj->mj", weights, c)
        with np.errstate(divide="ignore", invalid="ignore"):
            return cl[:, 2] / cl[:, 3]

    # centre corner: (in, out)
    front13 = depth_of(w13) <= depth_of(w24)
    v3_front = depth_of(w_v3) <= depth_of(w_face)
    c_in = np.where(four[:, None], np.where(front13[:, None], w13, w24), np.where(v3_front[:, None], w_v3, w_face))
    c_out = np.where(four[:, None], np.where(front13[:, None], w24, w13), np.where(v3_front[:, None], w_face, w_v3))

    case = np.where(four, FOUR, np.where(v3_front, THREE_FRONT, THREE_BACK))
    case = np.where(area <= AREA_EPSILON, DEGENERATE, case)
    case = np.where(near, NEAR, case)

    # ring of silhouette vertices (sorted positions): four → v1 v2 v3 v4; three → v1 v2 v4
    ring4 = np.array([0, 1, 2, 3])
    ring3 = np.array([0, 1, 3])
    w_in = np.zeros((M, CORNERS, 4))
    w_out = np.zeros((M, CORNERS, 4))
    corner_ok = np.zeros((M, CORNERS), dtype=bool)
    for tri in range(4):
        for kk, nxt in ((1, 0), (2, 1)):
            idx4 = ring4[(tri + nxt) % 4]
            idx3 = ring3[(tri + nxt) % 3]
            ring_w = np.where(four[:, None], E[:, idx4], E[:, idx3])
            w_in[:, 3 * tri + kk] = ring_w
            w_out[:, 3 * tri + kk] = ring_w
        w_in[:, 3 * tri] = c_in
        w_out[:, 3 * tri] = c_out
        live = (case == FOUR) | ((case == THREE_FRONT) | (case == THREE_BACK)) & (tri < 3)
        corner_ok[:, 3 * tri : 3 * tri + 3] = live[:, None]
    return Projection(case.astype(np.int64), o.astype(np.int64), w_in, w_out, corner_ok)


def classify_tetraquad(tq, mvp: ArrayLike) -> Projection:
    """Classification of every tetrahedron of a TetraQuad under ``mvp`` (projection @ view @ model)."""
    return classify(clip_positions(tq.vertices, tq.tets, mvp))


def corner_attributes(tq, projection: Projection, tet_ids: ArrayLike | None = None):
    """(p_in, p_out, Q_in, Q_out) per corner, shapes (M,12,3), (M,12,3), (M,12,4,4) ×2."""
    ids = np.arange(tq.n_tets) if tet_ids is None else np.asarray(tet_ids)
    V = tq.vertices[tq.tets[ids]]
    Q = tq.quadrics[tq.tets[ids]]
    p_in = np.einsum("mck,mkd->mcd", projection.w_in, V)
    p_out = np.einsum("mck,mkd->mcd", projection.w_out, V)
    Q_in = np.einsum("mck,mkij->mcij", projection.w_in, Q)
    Q_out = np.einsum("mck,mkij->mcij", projection.w_out, Q)
    return p_in, p_out, Q_in, Q_out


# ---------------------------------------------------------------------------------------
# culling: which tetrahedra can hold a piece of the surface


#: Tets per chunk of the culling computations (temporaries of a few MB, near the cache).
CHUNK = 16384


def _over_chunks(n: int, chunk: int, job: Callable[[slice], None]) -> None:
    """Run ``job(part)`` on the consecutive slices of range(n) of ``chunk`` items, on up
    to 8 threads when there are several (numpy releases the GIL in the batched products
    and reductions: may_contain_surface on 1M tets, 1.3–2.4 s on one thread, 0.9–1.0 s on
    two cores).  The jobs write disjoint slices."""
    parts = [slice(s, min(s + chunk, n)) for s in range(0, n, max(int(chunk), 1))]
    workers = min(len(parts), os.cpu_count() or 1, 8)
    if workers <= 1:
        for part in parts:
            job(part)
        return
    with ThreadPoolExecutor(workers) as pool:
        for _ in pool.map(job, parts):  # re-raises a job's exception
            pass


def bernstein_coefficients(vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike) -> NDArray[np.float64]:
    """(M, 4, 4, 4) symmetric tensors S with C(λ) = Σ_ijk S_ijk λ_i λ_j λ_k on each tet.

    C = Σ_i λ_i p̂ Q_i p̂ᵀ with p̂ = Σ_j λ_j v̂_j, so C = Σ_ijk λ_i λ_j λ_k T_ijk with
    T_ijk = v̂_j Q_i v̂_k; symmetrising T (already symmetric in j, k) gives the cubic's
    Bernstein–Bézier coefficients, S_ijk = (T_ijk + T_jik + T_kij) / 3, i.e. b_α = S_ijk
    for the multi-index α of (i, j, k) (the 20 distinct ones: :func:`packed_bernstein`,
    spread here over all orders of the indices, so S is exactly symmetric).
    """
    return _packed_bernstein_chunk(vertices, tets, quadrics)[:, _PACKED_OF]


#: The 20 multi-indices (i ≤ j ≤ k) of a cubic's Bernstein–Bézier coefficients over a
#: tetrahedron, in the order of :func:`packed_bernstein` (and of the ``bernstein``
#: texture, shaders/tetra_bernstein.glsl).
BERNSTEIN_INDICES = tuple((i, j, k) for i in range(4) for j in range(i, 4) for k in range(j, 4))
#: (4, 4, 4) the packed index of S_ijk (the sorted multi-index).
_PACKED_OF = np.array([[[BERNSTEIN_INDICES.index(tuple(sorted((i, j, k)))) for k in range(4)] for j in range(4)]
                       for i in range(4)])
#: (3, 20) where T_ijk, T_jik and T_kij of each packed (i, j, k) sit in the flattened
#: T'[j, i, k] = T_ijk of :func:`_packed_bernstein_chunk` (index 16 j + 4 i + k).
_SYMMETRISED = np.array([[16 * b + 4 * a + c for (a, b, c) in ((i, j, k), (j, i, k), (k, i, j))]
                         for (i, j, k) in BERNSTEIN_INDICES]).T


def _packed_bernstein_chunk(vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike) -> NDArray[np.float64]:
    """(M, 20) :func:`packed_bernstein` of one chunk: A_i = Q_i V̂ᵀ and T = V̂ A as two
    products of 16×4 and 4×16 blocks per tet (no broadcast operand, which numpy runs
    4× slower), then the 20 symmetrised entries."""
    t = np.asarray(tets)
    m = len(t)
    vh = _q.homogeneous(np.asarray(vertices, dtype=np.float64))[t]  # (m, 4, 4) [j, a]
    Q = np.asarray(quadrics, dtype=np.float64)[t]  # (m, 4, 4, 4) [i, a, b]
    A = np.matmul(Q.reshape(m, 16, 4), np.swapaxes(vh, 1, 2))  # [(i, a), k]
    A = A.reshape(m, 4, 4, 4).transpose(0, 2, 1, 3).reshape(m, 4, 16)  # [a, (i, k)]
    T = np.matmul(vh, A).reshape(m, 64)  # [(j, i, k)] = T_ijk
    return (T[:, _SYMMETRISED[0]] + T[:, _SYMMETRISED[1]] + T[:, _SYMMETRISED[2]]) / 3.0


def packed_bernstein(vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike, chunk: int = CHUNK) -> NDArray[np.float64]:
    """(M, 20) the distinct entries S_ijk, i ≤ j ≤ k (:data:`BERNSTEIN_INDICES`), of
    :func:`bernstein_coefficients`: C restricted to each tet as a cubic in its own
    barycentric coordinates, C(λ) = Σ_ijk S_ijk λ_i λ_j λ_k, ready for the GPU."""
    t = np.asarray(tets)
    out = np.empty((len(t), len(BERNSTEIN_INDICES)))

    def job(part: slice) -> None:
        out[part] = _packed_bernstein_chunk(vertices, t[part], quadrics)

    _over_chunks(len(t), chunk, job)
    return out


def bernstein_field(packed: ArrayLike, lam: ArrayLike) -> NDArray[np.float64]:
    """C at barycentric coordinates ``lam`` (..., 4) of cubics ``packed`` (..., 20)
    (:func:`packed_bernstein`): Σ_{i≤j≤k} (3! / α!) S_ijk λ_i λ_j λ_k."""
    S = np.asarray(packed, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    out = 0.0
    for n, (i, j, k) in enumerate(BERNSTEIN_INDICES):
        mult = 6.0 / np.prod([factorial(int(c)) for c in np.bincount([i, j, k], minlength=4)])
        out = out + mult * S[..., n] * lam[..., i] * lam[..., j] * lam[..., k]
    return out


def may_contain_surface(
    vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike, chunk: int = CHUNK
) -> NDArray[np.bool_]:
    """(M,) False where C has one strict sign over the whole tetrahedron.

    By the convex-hull property of the Bernstein form, C over the tet lies between the
    smallest and the largest of its 20 Bernstein coefficients, so a tet whose
    coefficients are all > 0 (or all < 0) holds no point of the zero set.  Conservative
    and exact: dropping such tets changes no ray-cast pixel.
    """
    low, high = bernstein_range(vertices, tets, quadrics, chunk)
    return (low <= 0.0) & (high >= 0.0)


def bernstein_range(
    vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike, chunk: int = CHUNK
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(M,), (M,): the smallest and the largest Bernstein coefficient of C on each
    tetrahedron, so min ≤ C ≤ max over the whole tet (convex-hull property).  A tet
    with min > 0 has C > 0 everywhere; :func:`may_contain_surface` keeps min ≤ 0 ≤ max."""
    t = np.asarray(tets)
    low = np.empty(len(t))
    high = np.empty(len(t))

    def job(part: slice) -> None:
        S = _packed_bernstein_chunk(vertices, t[part], quadrics)
        low[part] = S.min(axis=1)
        high[part] = S.max(axis=1)

    _over_chunks(len(t), chunk, job)
    return low, high


# ---------------------------------------------------------------------------------------
# back-facing culling: tetrahedra whose surface can only be left along the view rays


def gradient_hull(
    vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike, chunk: int = CHUNK
) -> NDArray[np.float32]:
    """(M, 10, 3) unit vectors whose conic hull holds ∇C over each whole tet.

    With C = Σ_ijk S_ijk λ_i λ_j λ_k (:func:`bernstein_coefficients`) and λ affine in p,
    ∇C = Σ_i (∂C/∂λ_i) ∇λ_i = Σ_jk λ_j λ_k b_jk with b_jk = 3 Σ_i S_ijk ∇λ_i; the weights
    λ_j λ_k are ≥ 0, so ∇C is a non-negative combination of the 10 distinct b_jk
    (j ≤ k), returned normalised.  A vanishing b_jk comes back as 0, which no direction
    test passes (:func:`facing_away`).  :func:`gradient_hull_of` does the same from the
    packed coefficients and the inverse edge matrices when they are at hand.
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(tets)
    out = np.zeros((len(t), 10, 3), dtype=np.float32)

    def job(part: slice) -> None:
        tt = t[part]
        out[part] = gradient_hull_of(_packed_bernstein_chunk(v, tt, quadrics), inverse_edges(v, tt))

    _over_chunks(len(t), chunk, job)
    return out


def gradient_hull_of(packed: ArrayLike, inverse: ArrayLike) -> NDArray[np.float32]:
    """:func:`gradient_hull` from the tets' packed coefficients (M, 20)
    (:func:`packed_bernstein`) and inverse edge matrices (M, 3, 3), rows ∇λ_1..3
    (core.tetraquad.inverse_edges)."""
    j, k = np.triu_indices(4)
    S = np.asarray(packed, dtype=np.float64)[:, _PACKED_OF[:, j, k]]  # (m, 4, 10): S_i,jk
    G = np.asarray(inverse, dtype=np.float64)
    g = np.concatenate([-G.sum(axis=1, keepdims=True), G], axis=1)  # (m, 4, 3)
    b = 3.0 * np.matmul(np.swapaxes(S, 1, 2), g)  # (m, 10, 3)
    n = np.linalg.norm(b, axis=2, keepdims=True)
    return np.where(n > 0, b / np.where(n > 0, n, 1.0), 0.0).astype(np.float32)


#: The corners of face f of a tetrahedron (the face leaving corner f out), in order.
_FACE_CORNERS = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])


def faces_met_once(tets: ArrayLike, int64_keys: bool | None = None) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(m, f): the faces met by one tetrahedron only, as tet index m and the index f of
    the vertex opposite (face f of tet m leaves vertex f out).  Faces are grouped by
    sorting their vertex triples (ascending within the triple), packed into one int64
    when n³ < 2⁶³ (``int64_keys`` forces either way)."""
    t = np.asarray(tets, dtype=np.int64)
    n = int(t.max()) + 1 if t.size else 1
    # few and small temporaries (4M faces per million tets; fresh arrays cost page faults)
    faces = t.astype(np.int32 if n < 2**29 else np.int64)[:, _FACE_CORNERS].reshape(-1, 3)  # (4M, 3)
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    lo = np.minimum(np.minimum(a, b), c)
    hi = np.maximum(np.maximum(a, b), c)
    mid = a + b
    mid += c
    mid -= lo
    mid -= hi
    del faces, a, b, c
    if int64_keys if int64_keys is not None else n < 2_097_152:
        code = lo.astype(np.int64)
        code *= n
        code += mid
        code *= n
        code += hi
        del lo, mid, hi
        order = np.argsort(code, kind="stable")  # fastest on a mesh's runs of near keys
        ranked = code[order]
        same = ranked[1:] == ranked[:-1]  # a face met twice is interior
    else:
        order = np.lexsort((hi, mid, lo))
        same = np.ones(max(len(order) - 1, 0), dtype=bool)
        for column in (lo, mid, hi):
            ranked = column[order]
            same &= ranked[1:] == ranked[:-1]
    n_faces = len(order)
    shared = np.zeros(n_faces, dtype=bool)
    shared[1:] |= same
    shared[:-1] |= same
    once = np.empty(n_faces, dtype=bool)
    once[order] = ~shared
    m, f = np.nonzero(once.reshape(len(t), 4))
    return m, f


#: The faces of a positively oriented tetrahedron, by the corner each leaves out (face f
#: of corners 0..3 omits corner f), wound counter-clockwise seen from outside.
TET_FACES_OUTWARD = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))


def boundary_face_signs(
    vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike
) -> tuple[NDArray[np.int64], NDArray[np.int8]]:
    """The boundary faces of the tet mesh (met by one tetrahedron only; tets positively
    oriented) as vertex triples wound outward from the mesh, and the sign of C on each:
    +1 where the Bernstein coefficients of C restricted to the face (those without the
    opposite corner) are all > 0, −1 where all < 0, 0 otherwise (C may vanish there)."""
    t = np.asarray(tets, dtype=np.int64)
    m, f = faces_met_once(t)
    if len(m) == 0:
        return np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int8)
    faces = t[m[:, None], np.asarray(TET_FACES_OUTWARD)[f]]
    S = bernstein_coefficients(vertices, t[m], quadrics)  # (B, 4, 4, 4)
    keep = np.arange(4)[None] != f[:, None]  # (B, 4) indices on the face
    mask = keep[:, :, None, None] & keep[:, None, :, None] & keep[:, None, None, :]
    sign = np.where(np.where(mask, S, np.inf).min(axis=(1, 2, 3)) > 0.0, 1, 0)
    sign = np.where(np.where(mask, S, -np.inf).max(axis=(1, 2, 3)) < 0.0, -1, sign)
    return faces, sign.astype(np.int8)


def positive_on_boundary(vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike) -> bool:
    """True when C > 0 on every boundary face of the tet mesh (:func:`boundary_face_signs`).
    Then every ray from outside the mesh's box enters the domain with C > 0, and its first
    hit is where C falls through 0: tets where C only rises along the rays cannot hold
    it.  :func:`first_entries_positive` is the weaker condition the drawing uses."""
    return bool((boundary_face_signs(vertices, tets, quadrics)[1] > 0).all())


def _ray_crossings(origin: NDArray, direction: NDArray, triangles: NDArray) -> int:
    """How many of ``triangles`` (F, 3, 3) the ray origin + s·direction (s > 0) crosses
    (Möller–Trumbore, vectorised)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2 = b - a, c - a
    h = np.cross(direction, e2)
    det = np.einsum("fd,fd->f", e1, h)
    ok = np.abs(det) > 1e-300
    inv = 1.0 / np.where(ok, det, 1.0)
    sv = origin - a
    u = np.einsum("fd,fd->f", sv, h) * inv
    q = np.cross(sv, e1)
    v = (q @ direction) * inv
    s = np.einsum("fd,fd->f", e2, q) * inv
    return int((ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (s > 0)).sum())


def first_entries_positive(
    vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike, max_components: int = 32
) -> bool:
    """True when every ray from a point outside the mesh's box meets C > 0 wherever it
    enters the domain before its first root, so its first hit is where C falls through
    0 (and tets where C only rises along the ray cannot hold it, shaders/draw.py's
    back-facing culling).  Weaker than :func:`positive_on_boundary`: a band of tets
    around a closed surface has C > 0 on its outer boundary and C < 0 on its inner one,
    which a ray reaches only after crossing the surface.

    The boundary (:func:`boundary_face_signs`) must have no face where C may vanish and
    every edge on an even number of boundary faces (two, or four where it pinches); it
    splits into closed components joined along edges, each of one sign (faces on an
    edge share the coefficients of that edge).  Their nesting
    (ray parity) decides the regions outside the domain: the unbounded one must be
    bounded by positive components only, and every hole (inside a component whose
    outward faces point inward: negative signed volume) by components of one sign, so a
    ray leaving the domain with C > 0 re-enters it with C > 0, and one leaving with
    C < 0 has crossed the surface.  False whenever that cannot be shown (also beyond
    ``max_components``)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(vertices, dtype=np.float64)
    faces, sign = boundary_face_signs(v, tets, quadrics)
    if len(faces) == 0:
        return True
    if (sign == 0).any():
        return False
    # components over shared edges (an edge may pinch two sheets: four faces)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(faces)), 3)
    _, first, edge_id, counts = np.unique(edges, axis=0, return_index=True, return_inverse=True, return_counts=True)
    edge_id = edge_id.ravel()
    if (counts % 2).any():  # not a closed surface
        return False
    graph = coo_matrix((np.ones(len(owner)), (owner, owner[first[edge_id]])), shape=(len(faces), len(faces)))
    n_comp, label = connected_components(graph, directed=False)
    if n_comp > max_components:
        return False
    tri = v[faces]  # (B, 3, 3)
    comp_sign = np.array([sign[label == k][0] for k in range(n_comp)])
    volume = np.array([np.einsum("fd,fd->f", tri[label == k, 0], np.cross(tri[label == k, 1], tri[label == k, 2])).sum() / 6.0
                       for k in range(n_comp)])
    # nesting by ray parity from a face centroid of each component (majority of three
    # fixed directions, away from the axes so no ray runs along a grid's faces)
    directions = np.array([[0.5377, 0.8327, 0.1322], [-0.6984, 0.2113, 0.6838], [0.1913, -0.5582, 0.8074]])
    probe = np.array([tri[np.flatnonzero(label == k)[0]].mean(axis=0) for k in range(n_comp)])
    inside = np.zeros((n_comp, n_comp), dtype=bool)  # inside[k, j]: component k lies inside j
    for j in range(n_comp):
        tj = tri[label == j]
        for k in range(n_comp):
            if k != j:
                odd = sum(_ray_crossings(probe[k], d, tj) % 2 for d in directions)
                inside[k, j] = odd >= 2
    parent = np.full(n_comp, -1)
    for k in range(n_comp):
        around = np.flatnonzero(inside[k])
        if len(around):
            parent[k] = around[np.argmin(np.abs(volume[around]))]
    for k in range(n_comp):
        p = parent[k]
        if p < 0:  # bounds the unbounded region: the domain inside it, C > 0 on it
            if not (volume[k] > 0 and comp_sign[k] > 0):
                return False
        elif volume[p] > 0:  # just inside p is the domain, so k must bound a hole in it
            if not volume[k] < 0:
                return False
        elif not (volume[k] > 0 and comp_sign[k] == comp_sign[p]):  # k floats in p's hole
            return False
    return True


class FacingAway:
    """:func:`facing_away` for one set of tets and a changing eye (the viewport's
    back-facing culling, run on every frame the eye moves).  With d_c = c − e, the
    cosines are b·d_c / |d_c| = (b·c − b·e) / |d_c|, and |d_c| is one per tet: rows
    (−b, b·c) are kept, so an eye costs one matrix-vector product with (e, 1) and a
    minimum over 10 long rows (32k tets: 4.8 ms per eye as one einsum and a minimum
    over the short last axis, which numpy reduces slowly; about 1 ms here)."""

    def __init__(self, centres: ArrayLike, radii: ArrayLike, hull: ArrayLike) -> None:
        self.centres = np.asarray(centres, dtype=np.float64)
        self.radii = np.asarray(radii, dtype=np.float64)
        h = np.ascontiguousarray(np.asarray(hull, dtype=np.float64).transpose(1, 0, 2))  # (K, M, 3)
        #: (K·M, 4) rows (−b, b·c), k-major
        self.rows = np.concatenate([-h, np.einsum("kmd,md->km", h, self.centres)[..., None]], axis=2).reshape(-1, 4)
        # reused for every eye: fresh large arrays cost page faults on each call
        self._work = np.empty(len(self.rows))

    def __call__(self, eye: ArrayLike) -> NDArray[np.bool_]:
        e = np.asarray(eye, dtype=np.float64)
        m = len(self.centres)
        if e[3] != 0.0:
            p = e[:3] / e[3]
            d = self.centres - p
            dist = np.sqrt(np.einsum("md,md->m", d, d))
            inside = ~(dist > 1.0001 * self.radii)
            sin_phi = np.clip(self.radii / np.where(inside, 1.0, dist), 0.0, 1.0)
            dot = np.matmul(self.rows, np.append(p, 1.0), out=self._work).reshape(-1, m)  # b·(c − p)
            cos_b = dot.min(axis=0) / np.where(dist > 0, dist, 1.0)
        else:
            u = -e[:3] / np.linalg.norm(e[:3])
            inside = np.zeros(m, dtype=bool)
            sin_phi = np.zeros(m)
            cos_b = np.matmul(self.rows, np.append(u, 0.0), out=self._work).reshape(-1, m).min(axis=0)  # b·u
        return ~inside & (cos_b > sin_phi + 1e-3)


class RayStarts:
    """Where the view rays may start inside the box of the drawn tets (the near plane
    crossing it: the eye inside or just in front of the object) with the back-facing
    culling still sound: every ray must then begin with C > 0 or outside the domain in
    a region from which rays enter it with C > 0 (:func:`first_entries_positive`).

    A voxel grid over the box [``lower``, ``upper``] (at most ``resolution`` voxels
    along its longest side).  Marked: the voxels a box of ``nonpositive`` (tets where C
    may be ≤ 0, Bernstein minimum ≤ 0, :func:`bernstein_range`) touches, closed and by a
    hair more.  Safe: the unmarked voxels joined through faces of unmarked voxels to
    the outside of the box.  A point of a safe voxel lies in no tet where C may be
    ≤ 0, so it is in a tet with C > 0 or outside the domain; and a path from it to
    outside the box meets no such tet, so no closed sheet with C < 0 (the inner
    boundary of a band) lies between it and the outside.  Outside the box of the drawn
    tets there is no point with C ≤ 0 and no such sheet when first_entries_positive
    holds (leaving the box, C could only change sign in a drawn tet): rays starting
    there are safe.  Conservative: a near plane through a positive pocket enclosed by
    the object is refused too.
    """

    def __init__(
        self, lower: ArrayLike, upper: ArrayLike, vertices: ArrayLike, nonpositive: ArrayLike, resolution: int = 64
    ) -> None:
        from scipy import ndimage

        self.lower = np.asarray(lower, dtype=np.float64)
        extent = np.asarray(upper, dtype=np.float64) - self.lower
        longest = max(float(extent.max()), 1e-300)
        self.shape = tuple(int(n) for n in np.maximum(np.ceil(resolution * extent / longest), 1))
        self.voxel = np.where(extent > 0, extent / np.array(self.shape), 1.0)
        v = np.asarray(vertices, dtype=np.float64)
        t = np.asarray(nonpositive)
        marked = np.zeros(self.shape, dtype=bool)
        if len(t):
            box_lo = v[t[:, 0]].copy()
            box_hi = box_lo.copy()
            for k in range(1, t.shape[1]):
                np.minimum(box_lo, v[t[:, k]], out=box_lo)
                np.maximum(box_hi, v[t[:, k]], out=box_hi)
            i_lo, i_hi = self._cells(box_lo, box_hi)
            inside = (i_lo <= i_hi).all(axis=1)
            # paint the boxes: +1/−1 at the corners of a difference array, then prefix sums
            n = np.array(self.shape) + 1
            diff = np.zeros(int(np.prod(n)), dtype=np.int64)
            for corner in range(8):
                bits = [(corner >> k) & 1 for k in range(3)]
                idx = np.where(bits, i_hi[inside] + 1, i_lo[inside])
                sign = -1 if sum(bits) % 2 else 1
                diff += sign * np.bincount(np.ravel_multi_index(idx.T, n), minlength=diff.size)
            count = diff.reshape(n).cumsum(0).cumsum(1).cumsum(2)[:-1, :-1, :-1]
            marked = count > 0
        free = np.pad(~marked, 1, constant_values=True)  # with a layer of outside around it
        label, _ = ndimage.label(free)  # faces only (the default structure)
        #: (nx, ny, nz) the safe voxels
        self.safe = (label == label[0, 0, 0])[1:-1, 1:-1, 1:-1]

    def _cells(self, lo: NDArray, hi: NDArray, pad: float = 1e-6) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Index ranges (clipped to the grid; empty where lo > hi) of the voxels the boxes
        [lo, hi] touch, widened by ``pad`` voxels."""
        top = np.array(self.shape) - 1
        i_lo = np.floor((lo - self.lower) / self.voxel - pad)
        i_hi = np.floor((hi - self.lower) / self.voxel + pad)
        empty = (i_hi < 0) | (i_lo > top)
        i_lo = np.clip(i_lo, 0, top).astype(np.int64)
        i_hi = np.where(empty, -1, np.clip(i_hi, 0, top)).astype(np.int64)
        return i_lo, i_hi

    def plane_is_safe(self, corners: ArrayLike) -> bool:
        """True when rays may start anywhere on the convex planar polygon ``corners``
        (K, 3) (the near-plane rectangle, object space): every voxel its plane meets
        within its bounding box is safe."""
        c = np.asarray(corners, dtype=np.float64)
        if not np.isfinite(c).all():
            return False
        i_lo, i_hi = self._cells(c.min(axis=0)[None], c.max(axis=0)[None])
        i_lo, i_hi = i_lo[0], i_hi[0]
        if (i_lo > i_hi).any():
            return True  # the polygon misses the box
        normal = np.cross(c[1] - c[0], c[2] - c[0])
        if not np.linalg.norm(normal) > 0:
            return False
        grids = np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(i_lo, i_hi)], indexing="ij")
        cells = np.stack([g.ravel() for g in grids], axis=1)
        centre = self.lower + (cells + 0.5) * self.voxel
        # a voxel meets the plane when its centre is within its half-width along the normal
        reach = 0.5 * np.abs(normal) @ self.voxel * (1.0 + 1e-6)
        near = np.abs((centre - c[0]) @ normal) <= reach
        return bool(self.safe[tuple(cells[near].T)].all())


def facing_away(
    centres: ArrayLike, radii: ArrayLike, hull: ArrayLike, eye: ArrayLike
) -> NDArray[np.bool_]:
    """(M,) True where ∇C·d > 0 over the whole tet for every ray direction d through it,
    so C only rises along the rays there and its roots are exits, never first hits.

    ∇C is a non-negative combination of the tet's ``hull`` vectors (:func:`gradient_hull`);
    the ray directions through the tet's bounding sphere (``centres``, ``radii``) lie in
    the cone around d_c = centre − eye of half-angle φ = asin(r / |d_c|) (``eye`` =
    (x, y, z, 1); for orthographic views (d, 0), the ray direction, φ = 0).  Every hull
    vector b with ∠(b, d_c) < 90° − φ has b·d > 0 for all those d, and so has every
    non-negative combination: culled when cos ∠(b, d_c) > sin φ + 10⁻³ for all of them.
    (:class:`FacingAway` tests many eyes.)
    """
    return FacingAway(centres, radii, hull)(eye)


#: The eight corners of the cube [-1, 1]³ (the margin of :func:`covering_hull`).
_CUBE = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])


def covering_hull(points: ArrayLike, margin: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """A closed convex triangle mesh around ``points`` (N, 3), at least ``margin`` away
    from each of them: the convex hull of the Minkowski sum of the points with the cube
    of half-side ``margin`` (scipy's Qhull), faces wound counter-clockwise seen from
    outside.  Returns (vertices (K, 3), triangles (F, 3)).

    With the eye outside it, its front faces (and, as well, its back faces) tile its
    projection exactly once, and that projection holds the projection of every
    point, with room to spare for rounding: the ray caster's screen passes draw it
    (shaders/draw.py) instead of a screen rectangle, so pixels outside the object's
    silhouette cost nothing.  Points that span no volume still get a closed cover
    (the cube gives it volume)."""
    from scipy.spatial import ConvexHull, QhullError

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        p = np.zeros((1, 3))
    margin = float(margin)
    if not margin > 0.0:
        raise ValueError(f"covering_hull needs a positive margin, got {margin}")
    try:
        p = p[ConvexHull(p).vertices]  # only the hull's corners matter
    except (QhullError, ValueError):
        p = np.unique(p, axis=0)  # flat (or fewer than 4 points): the cube gives volume
    grown = (p[:, None, :] + margin * _CUBE[None]).reshape(-1, 3)
    hull = ConvexHull(grown)
    used, tris = np.unique(hull.simplices, return_inverse=True)
    verts = grown[used]
    tris = tris.reshape(-1, 3)
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    inward = np.einsum("fd,fd->f", np.cross(b - a, c - a), hull.equations[:, :3]) < 0.0
    tris[inward] = tris[inward][:, ::-1]
    return verts, tris.astype(np.int64)
