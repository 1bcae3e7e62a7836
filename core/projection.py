"""Projected tetrahedra: the seed's geometry stage (brief §2.2), the CPU twin of
``shaders/tetra_vert.glsl``.

Each tetrahedron is projected to the screen and split into the triangles of its
projection (Shirley–Tuchman):

1. Sort the four projected vertices: the lowest one first (smallest y, then smallest x),
   then the other three counter-clockwise around it, by their angle from [1, 0].
   Call them v1 v2 v3 v4.
2. If the screen segments v1v3 and v2v4 cross (parameters t, s ∈ (0, 1)) the
   projection is a quadrilateral: **four triangles** (c, v1, v2), (c, v2, v3), (c, v3, v4),
   (c, v4, v1) around the crossing point c.  c lifts onto both 3D edges; the nearer lift
   is c_in, the farther c_out, and Q_in / Q_out interpolate the edge-end quadrics there.
3. Otherwise v3 projects inside the triangle v1 v2 v4: **three triangles** (v3, v1, v2),
   (v3, v2, v4), (v3, v4, v1) (the fourth of the 12 corners is a degenerate triangle).
   v3's partner is the point of face v1 v2 v4 behind (or in front of) it, with the
   barycentric coordinates of v3 in the projected triangle; the nearer of the two is
   c_in.  The case is THREE_FRONT when v3 is the nearer one, THREE_BACK otherwise.
4. Projections of (almost) zero area are DEGENERATE and dropped.  Tetrahedra with a
   vertex in front of the near plane (or behind the eye) cannot be projected: they are
   NEAR and are ray cast with fragment-side ray/tet clipping instead (the pixel's ray
   from the near to the far plane clipped by the tet's barycentric coordinates).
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

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quadric as _q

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


def sort_projected(ndc_xy: NDArray[np.float64]) -> NDArray[np.int64]:
    """(M, 4, 2) projected vertices → (M, 4) order: lowest first (min y, then min x),
    then counter-clockwise around it by angle from [1, 0]."""
    y, x = ndc_xy[..., 1], ndc_xy[..., 0]
    lowest = np.lexsort((x, y), axis=-1)[:, 0] if ndc_xy.ndim == 3 else None
    M = len(ndc_xy)
    rows = np.arange(M)
    d = ndc_xy - ndc_xy[rows, lowest][:, None, :]
    angle = np.arctan2(d[..., 1], d[..., 0])
    angle[rows, lowest] = -np.inf
    return np.argsort(angle, axis=1, kind="stable")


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
    order = sort_projected(ndc[..., :2])
    s = ndc[rows[:, None], order, :2]  # (M,4,2) v1..v4 on screen
    o = order

    # --- four-triangle test: v1 + t (v3 − v1) = v2 + u (v4 − v2)
    d13 = s[:, 2] - s[:, 0]
    d24 = s[:, 3] - s[:, 1]
    r = s[:, 1] - s[:, 0]
    denom = _cross2(d13, d24)
    ok_d = np.abs(denom) > 1e-300
    den = np.where(ok_d, denom, 1.0)
    t = _cross2(r, d24) / den
    u = _cross2(r, d13) / den
    four = ok_d & (t > 0) & (t < 1) & (u > 0) & (u < 1)

    # hull area (for degeneracy): quadrilateral area if four, else triangle v1 v2 v4
    area_quad = 0.5 * np.abs(denom)
    area_tri = 0.5 * np.abs(_cross2(s[:, 1] - s[:, 0], s[:, 3] - s[:, 0]))
    area = np.where(four, area_quad, area_tri)

    wo = w_safe[rows[:, None], o]  # clip w of v1..v4
    E = _unit(o.reshape(-1)).reshape(M, 4, 4)  # E[:, k] = unit weights of v_{k+1}

    # four: perspective-correct lifts onto edges v1v3 and v2v4
    a13 = (t / wo[:, 2]) / ((1 - t) / wo[:, 0] + t / wo[:, 2])
    a24 = (u / wo[:, 3]) / ((1 - u) / wo[:, 1] + u / wo[:, 3])
    w13 = (1 - a13)[:, None] * E[:, 0] + a13[:, None] * E[:, 2]
    w24 = (1 - a24)[:, None] * E[:, 1] + a24[:, None] * E[:, 3]

    # three: barycentrics of v3 in screen triangle v1 v2 v4, lifted onto the face
    tri_den = _cross2(s[:, 1] - s[:, 0], s[:, 3] - s[:, 0])
    tden = np.where(np.abs(tri_den) > 1e-300, tri_den, 1.0)
    b2 = _cross2(s[:, 2] - s[:, 0], s[:, 3] - s[:, 0]) / tden
    b4 = _cross2(s[:, 1] - s[:, 0], s[:, 2] - s[:, 0]) / tden
    b1 = 1.0 - b2 - b4
    pb = np.stack([b1 / wo[:, 0], b2 / wo[:, 1], b4 / wo[:, 3]], axis=1)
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
    degenerate = (area <= AREA_EPSILON) | (~four & ((b1 < 0) | (b2 < 0) | (b4 < 0)))
    case = np.where(degenerate, DEGENERATE, case)
    case = np.where(near, NEAR, case)

    # ring of silhouette vertices (sorted positions): four → v1 v2 v3 v4; three → v1 v2 v4
    ring4 = np.array([0, 1, 2, 3])
    ring3 = np.array([0, 1, 3])
    w_in = np.zeros((M, CORNERS, 4))
    w_out = np.zeros((M, CORNERS, 4))
    corner_ok = np.zeros((M, CORNERS), dtype=bool)
    for tri in range(4):
        for k, nxt in ((1, 0), (2, 1)):
            idx4 = ring4[(tri + nxt) % 4]
            idx3 = ring3[(tri + nxt) % 3]
            ring_w = np.where(four[:, None], E[:, idx4], E[:, idx3])
            w_in[:, 3 * tri + k] = ring_w
            w_out[:, 3 * tri + k] = ring_w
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


def bernstein_coefficients(vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike) -> NDArray[np.float64]:
    """(M, 4, 4, 4) symmetric tensors S with C(λ) = Σ_ijk S_ijk λ_i λ_j λ_k on each tet.

    C = Σ_i λ_i p̂ Q_i p̂ᵀ with p̂ = Σ_j λ_j v̂_j, so C = Σ_ijk λ_i λ_j λ_k T_ijk with
    T_ijk = v̂_j Q_i v̂_k; symmetrising T (already symmetric in j, k) gives the cubic's
    Bernstein–Bézier coefficients, S_ijk = (T_ijk + T_jik + T_kij) / 3, i.e. b_α = S_ijk
    for the multi-index α of (i, j, k).
    """
    vh = _q.homogeneous(np.asarray(vertices, dtype=np.float64))[np.asarray(tets)]  # (M,4,4) [j, a]
    Q = np.asarray(quadrics, dtype=np.float64)[np.asarray(tets)]  # (M,4,4,4) [i, a, b]
    T = vh[:, None] @ (Q @ np.swapaxes(vh, 1, 2)[:, None])  # (M,4,4,4) [i, j, k]
    return (T + T.transpose(0, 2, 1, 3) + T.transpose(0, 3, 2, 1)) / 3.0


def may_contain_surface(
    vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike, chunk: int = 65536
) -> NDArray[np.bool_]:
    """(M,) False where C has one strict sign over the whole tetrahedron.

    By the convex-hull property of the Bernstein form, C over the tet lies between the
    smallest and the largest of its 20 Bernstein coefficients, so a tet whose
    coefficients are all > 0 (or all < 0) holds no point of the zero set.  Conservative
    and exact: dropping such tets changes no ray-cast pixel.
    """
    t = np.asarray(tets)
    out = np.empty(len(t), dtype=bool)
    for s in range(0, len(t), chunk):
        S = bernstein_coefficients(vertices, t[s : s + chunk], quadrics).reshape(-1, 64)
        out[s : s + chunk] = (S.min(axis=1) <= 0.0) & (S.max(axis=1) >= 0.0)
    return out
