"""Projected tetrahedra: the geometry stage of the TetraQuads thesis (chapter 3), kept
as a readable, tested reference on the CPU; the renderer (shaders/) does not use it.

Each tetrahedron is projected to the screen and split into the triangles of its
projection (Shirley–Tuchman):

1. The affine dependence λ of the four projected points ŝ_i = (x, y, 1) (Σ λ_i ŝ_i = 0,
   λ_i = ± the doubled area of the other three, :func:`affine_dependence`) decides the
   combinatorics, also for projections with a vertex on an edge of (or onto another
   vertex of) the others' triangle — tets with an edge or face parallel to the view ray,
   which cover a non-zero area and which an angular sort with strict crossing tests
   would drop.  The vertices are then listed as v1 v2 v3 v4 (``order``; rings start at
   the lowest vertex, counter-clockwise).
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
   projected: they are NEAR (a ray caster clips the pixel's ray against their
   barycentric coordinates instead).
5. At the silhouette corners p_in = p_out = the vertex, Q_in = Q_out = its quadric.

Screen-space parameters are not 3D parameters under perspective (the thesis
interpolates them as if they were).  The lift of a screen point onto a 3D edge or face uses perspective-correct
weights (screen barycentrics divided by clip w, renormalised), so c_in and c_out lie
exactly on the pixel's ray.

Every corner is expressed as two weight vectors over the tetrahedron's own four
vertices, ``w_in`` and ``w_out`` (each sums to 1): p_in = Σ w_in[i] v_i,
Q_in = Σ w_in[i] Q_i, and likewise for the out side.  The rasterised position of a corner
is the clip position of p_in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quadric as _q

#: Case ids.
DEGENERATE = 0
FOUR = 1
THREE_FRONT = 2
THREE_BACK = 3
NEAR = 4
CASE_NAMES = {DEGENERATE: "DEGENERATE", FOUR: "FOUR", THREE_FRONT: "THREE_FRONT", THREE_BACK: "THREE_BACK", NEAR: "NEAR"}

#: Projected area (NDC units², of the projected vertices' hull) below which a
#: projection counts as degenerate.
AREA_EPSILON = 1e-12
#: Corners of one projected tetrahedron: 4 triangles × 3.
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
    """Classification of every tetrahedron of a TetraQuad under ``mvp`` (projection @ view @ model),
    applied to its local frame moved by its origin (mvp · T(origin), in float64)."""
    m = np.array(mvp, dtype=np.float64)
    m[:, 3] = m[:, :3] @ tq.origin + m[:, 3]
    return classify(clip_positions(tq.vertices, tq.tets, m))


def corner_attributes(tq, projection: Projection, tet_ids: ArrayLike | None = None):
    """(p_in, p_out, Q_in, Q_out) per corner, shapes (M,12,3), (M,12,3), (M,12,4,4) ×2, in the
    TetraQuad's local frame (its vertices' and quadrics' own)."""
    ids = np.arange(tq.n_tets) if tet_ids is None else np.asarray(tet_ids)
    V = tq.vertices[tq.tets[ids]]
    Q = tq.quadrics[tq.tets[ids]]
    p_in = np.einsum("mck,mkd->mcd", projection.w_in, V)
    p_out = np.einsum("mck,mkd->mcd", projection.w_out, V)
    Q_in = np.einsum("mck,mkij->mcij", projection.w_in, Q)
    Q_out = np.einsum("mck,mkij->mcij", projection.w_out, Q)
    return p_in, p_out, Q_in, Q_out
