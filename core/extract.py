"""Zero-set extraction: a watertight triangle mesh of C = 0.

Marching tetrahedra over a regular subdivision of every tetrahedron:

1. **Subdivision.**  Each tetrahedron is split into n³ sub-tetrahedra (the edgewise /
   Kuhn subdivision: the lattice points of barycentric coordinates m / n with integer
   m_0 + m_1 + m_2 + m_3 = n).  On every face it induces the regular triangulation by
   lines parallel to the face's edges, so neighbouring tets agree on their shared faces.
2. **Global lattice points.**  A lattice point is named by its vertex ids and
   multiplicities {(v_i, m_i) : m_i > 0}, which is the same in every tet that shares it;
   deduplicating those names joins the sub-tets of all tets into one conforming mesh.
   Each point carries its position p = Σ (m_i/n) v_i, its quadric Q = Σ (m_i/n) Q_i and its
   value C = p̂ Q p̂ᵀ (computed once, so every tet sees the same sign).
3. **Marching tetrahedra.**  In a sub-tet whose corners differ in sign ("C > 0" against
   "C ≤ 0") the surface is one triangle (1 against 3) or a quad split in two (2 against
   2), from a table oriented so that normals point to C > 0 (outwards).
4. **Vertices on the cubic.**  A sub-tet edge [p_a, p_b] lies inside one tetrahedron,
   where the quadric is linear along it, so C along the edge is exactly the chord cubic
   ``chord_cubic(p_a, p_b, Q_a, Q_b)``; its sign-change root (bisection + Newton,
   :func:`core.quadric.nearest_root`) places the vertex on C = 0, not just the linear
   interpolation of the end values.  Each edge is solved once, shared by all its faces.

The result is watertight wherever the surface stays inside the processed tets (it is cut
open where it leaves the tet mesh or the ``tets`` subset).
"""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quadric as _q
from .errors import TetraQuadError
from .quadric import nearest_root
from .tetraquad import TET_EDGES, TetraQuad

#: Largest accepted ``subdivisions`` (n³ sub-tets per tet).
MAX_SUBDIVISIONS = 16


def reference_subdivision(n: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Edgewise subdivision of the reference tetrahedron into n³ sub-tets.

    Returns (multiplicities (L, 4) of the lattice points, m_0 + … + m_3 = n; sub-tets
    (n³, 4) as lattice point indices, positively oriented in barycentric coordinates).
    The lattice points are x ∈ Z³ with n ≥ x_1 ≥ x_2 ≥ x_3 ≥ 0, m = (n − x_1, x_1 − x_2,
    x_2 − x_3, x_3); the sub-tets are the Kuhn simplices c, c + e_π0, c + e_π0 + e_π1,
    c + (1, 1, 1) of the unit cubes of Z³ that lie inside that region.
    """
    r = np.arange(n + 1)
    X = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = (X[:, 0] >= X[:, 1]) & (X[:, 1] >= X[:, 2])
    lattice = X[inside]
    index = np.full((n + 1) ** 3, -1, dtype=np.int64)
    code = lambda x: (x[..., 0] * (n + 1) + x[..., 1]) * (n + 1) + x[..., 2]  # noqa: E731
    index[code(lattice)] = np.arange(len(lattice))
    mult = np.stack(
        [n - lattice[:, 0], lattice[:, 0] - lattice[:, 1], lattice[:, 1] - lattice[:, 2], lattice[:, 2]],
        axis=1,
    )
    cells = np.stack(np.meshgrid(r[:-1], r[:-1], r[:-1], indexing="ij"), axis=-1).reshape(-1, 3)
    eye = np.eye(3, dtype=np.int64)
    subs = []
    for perm in itertools.permutations(range(3)):
        steps = np.cumsum(eye[list(perm)], axis=0)  # e_π0, e_π0+e_π1, (1,1,1)
        corners = np.concatenate([cells[:, None], cells[:, None] + steps[None]], axis=1)  # (C,4,3)
        ok = ((corners[..., 0] >= corners[..., 1]) & (corners[..., 1] >= corners[..., 2])).all(axis=1)
        subs.append(index[code(corners[ok])])
    sub = np.concatenate(subs, axis=0)
    lam = mult[sub][..., 1:].astype(np.float64)  # barycentric (λ1, λ2, λ3) × n
    neg = np.linalg.det(lam[:, 1:] - lam[:, :1]) < 0
    sub[neg, 2], sub[neg, 3] = sub[neg, 3].copy(), sub[neg, 2].copy()
    return mult, sub


def _marching_table() -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Triangles (16, 2, 3) as local edge indices (TET_EDGES) and their count (16,), per
    sign mask (bit k set ⇔ corner k has C > 0) of a positively oriented tet; each
    triangle is oriented with its normal towards the positive corners.

    Built on the reference tet with edge midpoints, where the rule is exact: 1 against 3
    is the triangle of the three edges at the lone corner; 2 against 2 the planar quad
    (p0n0, p0n1, p1n1, p1n0) split along one diagonal.
    """
    ref = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    edge_of = {(int(a), int(b)): e for e, (a, b) in enumerate(TET_EDGES)}
    edge_of.update({(b, a): e for (a, b), e in list(edge_of.items())})
    table = np.zeros((16, 2, 3), dtype=np.int64)
    count = np.zeros(16, dtype=np.int64)
    for mask in range(1, 15):
        pos = [k for k in range(4) if mask >> k & 1]
        neg = [k for k in range(4) if not mask >> k & 1]
        if len(pos) == 2:
            (p0, p1), (n0, n1) = pos, neg
            ring = [edge_of[p0, n0], edge_of[p0, n1], edge_of[p1, n1], edge_of[p1, n0]]
            tris = [[ring[0], ring[1], ring[2]], [ring[0], ring[2], ring[3]]]
        else:
            lone = pos[0] if len(pos) == 1 else neg[0]
            tris = [[edge_of[lone, k] for k in range(4) if k != lone]]
        towards = ref[pos].mean(axis=0) - ref[neg].mean(axis=0)
        for j, tri in enumerate(tris):
            mid = ref[TET_EDGES[tri]].mean(axis=1)
            if np.dot(np.cross(mid[1] - mid[0], mid[2] - mid[0]), towards) < 0:
                tri = [tri[0], tri[2], tri[1]]
            table[mask, j] = tri
        count[mask] = len(tris)
    return table, count


_TABLE, _TABLE_COUNT = _marching_table()


def extract_zero_set(
    tq: TetraQuad, subdivisions: int = 2, tets: ArrayLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Triangle mesh (vertices (V, 3) float64, faces (F, 3) int64) of C = 0.

    ``subdivisions`` n splits every tet edge into n (n³ sub-tets per tet); ``tets``
    optionally restricts the extraction to those tet indices (or a boolean mask).  Faces
    are oriented with normals towards C > 0 (outwards); empty arrays when there is no
    surface.  See the module docstring for the algorithm.
    """
    n = int(subdivisions)
    if not 1 <= n <= MAX_SUBDIVISIONS:
        raise TetraQuadError(f"subdivisions must be between 1 and {MAX_SUBDIVISIONS}, got {subdivisions}")
    empty = (np.zeros((0, 3), dtype=np.float64), np.zeros((0, 3), dtype=np.int64))
    T = tq.tets
    if tets is not None:
        sel = np.asarray(tets)
        if sel.dtype == bool:
            if sel.shape != (tq.n_tets,):
                raise TetraQuadError(f"tets mask must have one entry per tet ({tq.n_tets}), got shape {sel.shape}")
            sel = np.flatnonzero(sel)
        sel = sel.astype(np.int64).ravel()
        if sel.size and (sel.min() < 0 or sel.max() >= tq.n_tets):
            raise TetraQuadError(f"tet indices out of range: valid indices are 0..{tq.n_tets - 1}")
        T = T[sel]
    if len(T) == 0:
        return empty

    mult, sub = reference_subdivision(n)
    L = len(mult)
    N = tq.n_vertices

    # 2. global lattice points: name = sorted (vertex id, multiplicity) with m > 0
    ids = np.broadcast_to(T[:, None, :], (len(T), L, 4))
    m = np.broadcast_to(mult[None], (len(T), L, 4))
    ids = np.where(m > 0, ids, N)  # sentinel vertex N (zero weight) for m = 0
    order = np.argsort(ids, axis=2, kind="stable")
    ids = np.take_along_axis(ids, order, axis=2).reshape(-1, 4)
    m = np.take_along_axis(m, order, axis=2).reshape(-1, 4)
    names = ids * (n + 1) + m
    uniq, point_of = np.unique(names, axis=0, return_inverse=True)
    point_of = point_of.reshape(len(T), L)
    u_ids, u_w = uniq // (n + 1), (uniq % (n + 1)) / n
    verts = np.concatenate([tq.vertices, np.zeros((1, 3))])
    packed = np.concatenate([tq.packed_quadrics(), np.zeros((1, 10))])
    points = np.einsum("pk,pkd->pd", u_w, verts[u_ids])
    Q = _q.unpack(np.einsum("pk,pkc->pc", u_w, packed[u_ids]))
    C = _q.evaluate(Q, points)
    positive = C > 0.0

    # 3. marching tetrahedra over the sub-tets
    subtets = point_of[:, sub].reshape(-1, 4)  # (M·n³, 4) global point ids
    mask = (positive[subtets].astype(np.int64) << np.arange(4)).sum(axis=1)
    mixed = np.flatnonzero((mask > 0) & (mask < 15))
    if len(mixed) == 0:
        return empty
    subtets, mask = subtets[mixed], mask[mixed]
    k = _TABLE_COUNT[mask]
    owner = np.repeat(np.arange(len(mask)), k)
    slot = np.arange(len(owner)) - np.repeat(np.cumsum(k) - k, k)
    tri_edges = _TABLE[mask[owner], slot]  # (F, 3) local edge ids
    ends = subtets[owner[:, None, None], TET_EDGES[tri_edges]]  # (F, 3, 2) global point ids
    lo, hi = ends.min(axis=2), ends.max(axis=2)
    edge_key = lo * np.int64(len(points)) + hi
    ukey, faces = np.unique(edge_key.ravel(), return_inverse=True)
    faces = faces.reshape(-1, 3).astype(np.int64)

    # 4. one vertex per crossed edge, on the cubic C along the edge
    a, b = ukey // len(points), ukey % len(points)
    F = _q.chord_cubic(points[a], points[b], Q[a], Q[b])  # t = 1 at p_a, t = 0 at p_b
    t = nearest_root(F)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lin = np.clip(C[b] / (C[b] - C[a]), 0.0, 1.0)
    t = np.where(np.isfinite(t), t, np.nan_to_num(t_lin, nan=0.5))
    vertices = t[:, None] * points[a] + (1.0 - t[:, None]) * points[b]
    return vertices, faces
