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
5. **Adaptive refinement.**  Red–green splitting of the triangles' edges whose midpoint
   lies farther from C = 0 than the allowed error, the new vertex moved onto C = 0,
   until none does.  The allowed error is ``tolerance`` × the mean edge of the edge's
   tetrahedron — and no more than the TetraQuad's own rms distance from the samples it
   was fitted to (:func:`fitted_accuracy`), so that the mesh does not add more error
   than the fit has, but never below 1 / MAX_ERROR_FLOOR of the former (chordal error
   grows as the square of the edge, so that bounds the triangles to about
   MAX_ERROR_FLOOR times those of the tet-relative rule).
6. **Sliver flips.**  Where C = 0 passes close to a lattice point, marching leaves faces
   with a vertex next to the opposite edge, whose normal is far from ∇C although their
   vertices lie on C = 0; the edge they share with a neighbour is flipped where that
   turns the worse of the two faces towards ∇C (:func:`flip_slivers`).

The result is watertight wherever the surface stays inside the processed tets (it is cut
open where it leaves the tet mesh or the ``tets`` subset).
"""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quadric as _q
from .errors import TetraQuadError
from .bernstein import may_contain_surface
from .quadric import nearest_root
from .tetraquad import TET_EDGES, TetraQuad

#: Largest accepted ``subdivisions`` (n³ sub-tets per tet).
MAX_SUBDIVISIONS = 16
#: Default marching subdivision of each tet (every tet edge split in two).
DEFAULT_SUBDIVISIONS = 2
#: Default refinement tolerance: an edge is split while its midpoint is farther than this
#: share of its tetrahedron's mean edge from C = 0.
DEFAULT_TOLERANCE = 3e-3
#: Most rounds of adaptive edge splitting.
MAX_ROUNDS = 5
#: A face is a sliver to flip away when its normal is more than 15° from ∇C at its centroid.
FLIP_COS = float(np.cos(np.radians(15.0)))
#: Rounds of sliver flips (each face takes part in one flip per round).
FLIP_ROUNDS = 8
#: The fit's accuracy lowers the allowed error at most this many times below
#: ``tolerance`` × the tet's mean edge (module docstring, step 5).
MAX_ERROR_FLOOR = 4.0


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
    tq: TetraQuad, subdivisions: int = DEFAULT_SUBDIVISIONS, tets: ArrayLike | None = None,
    tolerance: float = DEFAULT_TOLERANCE, max_rounds: int = MAX_ROUNDS, max_error: float | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Triangle mesh (vertices (V, 3) float64, faces (F, 3) int64) of C = 0.

    ``subdivisions`` n splits every tet edge into n (n³ sub-tets per tet) for marching
    tetrahedra; ``tets`` optionally restricts the extraction to those tet indices (or a
    boolean mask).  ``tolerance`` > 0 then refines the triangles adaptively where the
    cubic curves (module docstring, step 5): an edge is split while its midpoint lies
    farther than ``tolerance`` × (the mean edge of its tetrahedron) from C = 0, or than
    ``max_error`` (in the TetraQuad's units; default :func:`fitted_accuracy`, 0 for
    none) if that is smaller, but not below 1 / MAX_ERROR_FLOOR of the former, at most
    ``max_rounds`` times, and its slivers flipped (module docstring, step 6);
    ``tolerance`` 0 keeps the uniform marching triangles.  Faces are oriented
    with normals towards C > 0 (outwards); empty arrays when there is no surface.
    Vertices are in the TetraQuad's coordinates: found in its local frame, then moved by
    its origin (one rounding, in float64).
    """
    origin, tq = tq.origin, tq.at_origin()
    n = int(subdivisions)
    if not 1 <= n <= MAX_SUBDIVISIONS:
        raise TetraQuadError(f"subdivisions must be between 1 and {MAX_SUBDIVISIONS}, got {subdivisions}")
    tolerance = float(tolerance)
    if not (np.isfinite(tolerance) and tolerance >= 0.0):
        raise TetraQuadError(f"tolerance must be a finite number ≥ 0, got {tolerance}")
    max_error = fitted_accuracy(tq) if max_error is None else float(max_error)
    if not (np.isfinite(max_error) and max_error >= 0.0):
        raise TetraQuadError(f"max_error must be a finite number ≥ 0, got {max_error}")
    empty = (np.zeros((0, 3), dtype=np.float64), np.zeros((0, 3), dtype=np.int64))
    sel = np.arange(tq.n_tets)
    if tets is not None:
        sel = np.asarray(tets)
        if sel.dtype == bool:
            if sel.shape != (tq.n_tets,):
                raise TetraQuadError(f"tets mask must have one entry per tet ({tq.n_tets}), got shape {sel.shape}")
            sel = np.flatnonzero(sel)
        sel = sel.astype(np.int64).ravel()
        if sel.size and (sel.min() < 0 or sel.max() >= tq.n_tets):
            raise TetraQuadError(f"tet indices out of range: valid indices are 0..{tq.n_tets - 1}")
    if len(sel) == 0:
        return empty
    vertices, faces, face_tet, sel = marching_zero_set(tq, n, sel)
    if len(faces) and tolerance > 0.0 and max_rounds > 0:
        vertices, faces, face_tet = _refine(tq, vertices, faces, face_tet, tolerance, int(max_rounds), sel, max_error)
        faces = flip_slivers(tq, vertices, faces, face_tet)
    return (vertices + origin if origin.any() else vertices), faces


def fitted_accuracy(tq: TetraQuad) -> float:
    """The rms distance of the samples a TetraQuad was fitted to from its zero set, in its
    units (``metadata["residual"]["rms_value_input_units"]``, written by the build: the
    rms of |C| at the samples, whose gradient is about 1 there); 0 when its metadata
    holds no positive finite number there (a TetraQuad made some other way)."""
    residual = tq.metadata.get("residual") if isinstance(tq.metadata, dict) else None
    value = residual.get("rms_value_input_units") if isinstance(residual, dict) else None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return 0.0
    value = float(value)
    return value if np.isfinite(value) and value > 0.0 else 0.0


def marching_zero_set(tq: TetraQuad, subdivisions: int = DEFAULT_SUBDIVISIONS, tets: NDArray[np.int64] | None = None,
                      positions: bool = True):
    """Steps 1–4 (no adaptive refinement) on the tets ``tets`` (indices, default all)
    whose Bernstein range holds 0: (vertices, faces, the tet of each face, those tets).
    ``positions=False`` leaves step 4 out: vertices is then None and only the faces'
    connectivity (one vertex per crossed sub-tet edge) is made."""
    sel = np.arange(tq.n_tets) if tets is None else np.asarray(tets, dtype=np.int64)
    # tets where C has one strict sign (Bernstein bound) hold no surface: skip them
    sel = sel[may_contain_surface(tq.vertices, tq.tets[sel], tq.quadrics)]
    if len(sel) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64), sel
    return (*_marching(tq, sel, int(subdivisions), positions), sel)


def _lattice_ids(names: NDArray[np.int64], base: int) -> NDArray[np.int64]:
    """Dense ids of the distinct rows of ``names`` (P, 4), entries in [0, base): the rows
    are ranked column by column with 1-D int64 uniques (much faster than a row unique)."""
    key = names[:, 0] * np.int64(base) + names[:, 1]
    for j in (2, 3):
        _, key = np.unique(key, return_inverse=True)
        key = key.reshape(-1).astype(np.int64) * np.int64(base) + names[:, j]
    _, key = np.unique(key, return_inverse=True)
    return key.reshape(-1).astype(np.int64)


def _marching(tq: TetraQuad, sel: NDArray[np.int64], n: int, positions: bool = True):
    """Steps 1–4 on the tets ``sel``: (vertices, faces, the tet (index into tq) of each
    face); without ``positions`` step 4 is left out and vertices is None."""
    empty = (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64))
    T = tq.tets[sel]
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
    point_of = _lattice_ids(ids * (n + 1) + m, (N + 1) * (n + 1))
    first = np.zeros(int(point_of.max()) + 1, dtype=np.int64)
    first[point_of[::-1]] = np.arange(len(point_of))[::-1]  # one row naming each point
    u_ids, u_w = ids[first], m[first] / n
    point_of = point_of.reshape(len(T), L)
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
    face_tet = sel[mixed[owner] // len(sub)]
    if not positions:
        return None, faces, face_tet

    # 4. one vertex per crossed edge, on the cubic C along the edge
    a, b = ukey // len(points), ukey % len(points)
    F = _q.chord_cubic(points[a], points[b], Q[a], Q[b])  # t = 1 at p_a, t = 0 at p_b
    t = nearest_root(F)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lin = np.clip(C[b] / (C[b] - C[a]), 0.0, 1.0)
    t = np.where(np.isfinite(t), t, np.nan_to_num(t_lin, nan=0.5))
    vertices = t[:, None] * points[a] + (1.0 - t[:, None]) * points[b]
    return vertices, faces, face_tet


def project_to_zero_set(tq: TetraQuad, points: ArrayLike, tet_ids: ArrayLike, reach: ArrayLike,
                        iterations: int = 8) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Points moved onto C = 0 along the line through each point p in the direction d of
    ∇C(p), with the cubic of the given tet (continued past the tet where needed).

    On that line Q(p + s d) = Q_p + s Q_d (λ is affine: Q_d = Σ_k (∇λ_k · d) Q_k), so
    C(p + s d) is exactly the cubic  p̂Q_pp̂ᵀ + s (2 d̂Q_pp̂ᵀ + p̂Q_dp̂ᵀ) + s² (d̂Q_pd̂ᵀ +
    2 d̂Q_dp̂ᵀ) + s³ d̂Q_dd̂ᵀ  (d̂ = [d, 0]); Newton's method from s = 0 finds its root.
    Returns (points, converged: |s| < ``reach`` and |C| at the root ≤ 1e-6 |C(p)|); points
    that did not converge are returned unchanged.  Points in the TetraQuad's coordinates,
    solved in its local frame."""
    if tq.has_origin:
        moved, ok = project_to_zero_set(tq.at_origin(), tq.to_local(points), tet_ids, reach, iterations)
        return moved + tq.origin, ok
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ids = np.asarray(tet_ids, dtype=np.int64).reshape(-1)
    reach = np.broadcast_to(np.asarray(reach, dtype=np.float64), (len(p),))
    c = tq.packed_quadrics()[tq.tets[ids]]  # (P,4,10): a b c d e f g h i j per corner
    lam = tq.barycentric(p, ids)  # (P,4), affine continuation outside the tet
    dlam = tq.barycentric_gradients()[ids]  # (P,4,3)
    x, y, z = (p[:, None, k] for k in range(3))
    # (Q_k p̂)[0:3] and p̂ Q_k p̂ᵀ from the packed coefficients
    Qp = np.stack([c[..., 0] * x + c[..., 3] * y + c[..., 4] * z + c[..., 6],
                   c[..., 3] * x + c[..., 1] * y + c[..., 5] * z + c[..., 7],
                   c[..., 4] * x + c[..., 5] * y + c[..., 2] * z + c[..., 8]], axis=-1)  # (P,4,3)
    vals = Qp[..., 0] * x + Qp[..., 1] * y + Qp[..., 2] * z + c[..., 6] * x + c[..., 7] * y + c[..., 8] * z + c[..., 9]
    g = 2.0 * np.einsum("pk,pki->pi", lam, Qp) + np.einsum("pk,pkd->pd", vals, dlam)
    gn = np.linalg.norm(g, axis=1)
    d = g / np.maximum(gn, 1e-300)[:, None]
    mu = np.einsum("pkd,pd->pk", dlam, d)  # dλ_k/ds
    dQp = np.einsum("pki,pi->pk", Qp, d)  # d̂ Q_k p̂ᵀ
    dx, dy, dz = (d[:, None, k] for k in range(3))
    dQd = (c[..., 0] * dx * dx + c[..., 1] * dy * dy + c[..., 2] * dz * dz
           + 2.0 * (c[..., 3] * dx * dy + c[..., 4] * dx * dz + c[..., 5] * dy * dz))  # d̂ Q_k d̂ᵀ
    # the four coefficients (c0 + c1 s + c2 s² + c3 s³)
    c0 = np.einsum("pk,pk->p", lam, vals)
    c1 = 2.0 * np.einsum("pk,pk->p", lam, dQp) + np.einsum("pk,pk->p", mu, vals)
    c2 = np.einsum("pk,pk->p", lam, dQd) + 2.0 * np.einsum("pk,pk->p", mu, dQp)
    c3 = np.einsum("pk,pk->p", mu, dQd)
    s = np.zeros(len(p))
    for _ in range(int(iterations)):
        f = ((c3 * s + c2) * s + c1) * s + c0
        df = (3.0 * c3 * s + 2.0 * c2) * s + c1
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(np.abs(df) > 0, f / df, 0.0)
        s = np.clip(s - np.nan_to_num(step), -reach, reach)
    f = ((c3 * s + c2) * s + c1) * s + c0
    converged = (gn > 0) & np.isfinite(f) & (np.abs(f) <= 1e-6 * np.abs(c0) + 1e-300) & (np.abs(s) < reach)
    x = p + s[:, None] * d
    return np.where(converged[:, None], x, p), converged


def face_neighbours(tets: NDArray[np.int64], sel: NDArray[np.int64], n_tets: int) -> NDArray[np.int64]:
    """(n_tets, 4): for the tets ``sel``, the tet of ``sel`` across the face opposite each
    corner (−1 on the boundary of ``sel``); rows of other tets are −1."""
    nb = np.full((n_tets, 4), -1, dtype=np.int64)
    T = tets[sel]
    opposite = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    f = np.sort(T[:, opposite], axis=2).reshape(-1, 3)  # (4S, 3)
    _, key = np.unique(f[:, 0] * np.int64(tets.max() + 1) + f[:, 1], return_inverse=True)
    _, key = np.unique(key.reshape(-1).astype(np.int64) * np.int64(tets.max() + 1) + f[:, 2], return_inverse=True)
    key = key.reshape(-1)
    order = np.argsort(key, kind="stable")
    k = key[order]
    pair = np.flatnonzero(k[1:] == k[:-1])  # an interior face: two consecutive rows
    a, b = order[pair], order[pair + 1]
    owner = np.repeat(sel, 4)
    nb.reshape(-1)[(owner * 4 + np.tile(np.arange(4), len(sel)))[a]] = owner[b]
    nb.reshape(-1)[(owner * 4 + np.tile(np.arange(4), len(sel)))[b]] = owner[a]
    return nb


def _project_inside(tq: TetraQuad, points: NDArray, tet_ids: NDArray, reach: NDArray,
                    neighbours: NDArray[np.int64], slack: float = 1e-9):
    """:func:`project_to_zero_set` with the result inside the tet whose cubic placed it
    (so it lies on the TetraQuad's own C = 0): a point that leaves its tet through a face
    is projected again with the cubic of the tet across that face, and given up on if it
    leaves that one too."""
    target, ok = project_to_zero_set(tq, points, tet_ids, reach)
    lam = tq.barycentric(target, tet_ids)
    out = ok & (lam.min(axis=1) < -slack)
    if out.any():
        idx = np.flatnonzero(out)
        ok[idx] = False
        other = neighbours[tet_ids[idx], np.argmin(lam[idx], axis=1)]
        idx, other = idx[other >= 0], other[other >= 0]
        if len(idx):
            again, ok2 = project_to_zero_set(tq, points[idx], other, reach[idx])
            ok2 &= tq.barycentric(again, other).min(axis=1) >= -slack
            target[idx[ok2]] = again[ok2]
            ok[idx[ok2]] = True
    return target, ok


def _split_faces(faces: NDArray[np.int64], marked_mid: NDArray[np.int64],
                 vertices: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Red–green split of triangles whose edges (v0v1, v1v2, v2v0) carry new midpoint ids
    ``marked_mid`` (F, 3; −1 = not split): 1 → 2, 2 → 3 (the quad cut along its shorter
    diagonal), 3 → 4 triangles, orientation kept.  Returns (faces, parent face of each)."""
    marks = marked_mid >= 0
    count = marks.sum(axis=1)
    out, parent = [faces[count == 0]], [np.flatnonzero(count == 0)]
    rows = np.arange(len(faces))
    # one split edge: roll it to position 0
    one = np.flatnonzero(count == 1)
    if len(one):
        r = np.argmax(marks[one], axis=1)
        f = np.stack([faces[one, (r + j) % 3] for j in range(3)], axis=1)
        mid = marked_mid[one, r]
        out += [np.stack([f[:, 0], mid, f[:, 2]], 1), np.stack([mid, f[:, 1], f[:, 2]], 1)]
        parent += [one, one]
    # two split edges: roll the unsplit one to position 2
    two = np.flatnonzero(count == 2)
    if len(two):
        r = (np.argmin(marks[two], axis=1) + 1) % 3
        f = np.stack([faces[two, (r + j) % 3] for j in range(3)], axis=1)
        m0 = marked_mid[two, r]
        m1 = marked_mid[two, (r + 1) % 3]
        d0 = np.linalg.norm(vertices[f[:, 0]] - vertices[m1], axis=1)
        d1 = np.linalg.norm(vertices[m0] - vertices[f[:, 2]], axis=1)
        short0 = (d0 <= d1)[:, None]
        out.append(np.stack([m0, f[:, 1], m1], 1))
        out.append(np.where(short0, np.stack([f[:, 0], m0, m1], 1), np.stack([f[:, 0], m0, f[:, 2]], 1)))
        out.append(np.where(short0, np.stack([f[:, 0], m1, f[:, 2]], 1), np.stack([m0, m1, f[:, 2]], 1)))
        parent += [two, two, two]
    three = np.flatnonzero(count == 3)
    if len(three):
        f, mm = faces[three], marked_mid[three]
        out += [np.stack([f[:, 0], mm[:, 0], mm[:, 2]], 1), np.stack([mm[:, 0], f[:, 1], mm[:, 1]], 1),
                np.stack([mm[:, 2], mm[:, 1], f[:, 2]], 1), np.stack([mm[:, 0], mm[:, 1], mm[:, 2]], 1)]
        parent += [three] * 4
    del rows
    return np.concatenate(out), np.concatenate(parent)


def _edge_key(a: NDArray[np.int64], b: NDArray[np.int64]) -> NDArray[np.int64]:
    """One int64 per undirected edge {a, b}: min · 2³² + max."""
    return (np.minimum(a, b) << np.int64(32)) | np.maximum(a, b)


def _face_edge_keys(faces: NDArray[np.int64]) -> NDArray[np.int64]:
    """(F, 3) keys of the faces' edges v0v1, v1v2, v2v0 (:func:`_edge_key`)."""
    return _edge_key(faces, np.roll(faces, -1, axis=1))


def _refine(tq: TetraQuad, vertices, faces, face_tet, tolerance: float, max_rounds: int, sel,
            max_error: float = 0.0):
    """Step 5: split the edges whose midpoint is farther than the allowed error of the
    face's tet (tolerance × its mean edge, lowered to ``max_error`` down to 1 /
    MAX_ERROR_FLOOR of it) from C = 0, the new vertex on C = 0, until none is or
    ``max_rounds``.  An edge that passed the test keeps its two vertices, so it is never
    tested again."""
    allowed = tolerance * np.linalg.norm(
        tq.vertices[tq.tets[:, TET_EDGES[:, 0]]] - tq.vertices[tq.tets[:, TET_EDGES[:, 1]]], axis=2
    ).mean(axis=1)
    if max_error > 0.0:
        allowed = np.clip(max_error, allowed / MAX_ERROR_FLOOR, allowed)
    neighbours = face_neighbours(tq.tets, sel, tq.n_tets)
    passed = np.zeros(0, dtype=np.int64)  # sorted keys lo·2³² + hi of edges found flat enough
    for _ in range(max_rounds):
        key = _face_edge_keys(faces)
        ukey, index, inverse = np.unique(key.ravel(), return_index=True, return_inverse=True)
        todo = np.flatnonzero(~np.isin(ukey, passed, assume_unique=True))
        if len(todo) == 0:
            break
        a, b = ukey[todo] >> np.int64(32), ukey[todo] & np.int64(0xFFFFFFFF)
        owner = np.repeat(face_tet, 3)[index[todo]]
        mid = 0.5 * (vertices[a] + vertices[b])
        length = np.linalg.norm(vertices[a] - vertices[b], axis=1)
        target, ok = _project_inside(tq, mid, owner, 0.5 * length, neighbours)
        split = ok & (np.linalg.norm(target - mid, axis=1) > allowed[owner])
        passed = np.union1d(passed, ukey[todo[~split]])
        if not split.any():
            break
        new_id = np.full(len(ukey), -1, dtype=np.int64)
        new_id[todo[split]] = len(vertices) + np.arange(int(split.sum()))
        vertices = np.concatenate([vertices, target[split]])
        faces, parent = _split_faces(faces, new_id[inverse.reshape(-1, 3)], vertices)
        face_tet = face_tet[parent]
    return vertices, faces, face_tet


def _facing(tq: TetraQuad, vertices: NDArray, faces: NDArray, face_tet: NDArray) -> NDArray[np.float64]:
    """cos of the angle between each face's normal and ∇C at its centroid (in its tet)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    g = tq.gradient(tri.mean(axis=1), face_tet)
    norm = np.linalg.norm(n, axis=1) * np.linalg.norm(g, axis=1)
    return np.where(norm > 0, np.einsum("ij,ij->i", n, g) / np.maximum(norm, 1e-300), -1.0)


def flip_slivers(tq: TetraQuad, vertices: NDArray, faces: NDArray, face_tet: NDArray,
                 rounds: int = FLIP_ROUNDS) -> NDArray[np.int64]:
    """Step 6: flip the shared edge of two faces where one of them faces away from ∇C.

    Marching tetrahedra leave slivers where C = 0 passes close to a lattice point: a vertex
    next to the opposite edge, so the face's normal is far from the surface's although its
    vertices lie on C = 0.  Faces (a, b, c) and (b, a, d) become (a, d, c) and (d, b, c)
    when the worse of the two cosines between face normal and ∇C at the face's centroid
    improves and no edge c–d exists yet (the mesh stays closed, manifold and oriented);
    each face takes part in one flip per round, the largest gains first; ``rounds``
    rounds."""
    faces = faces.copy()
    facing = _facing(tq, vertices, faces, face_tet)
    for _ in range(rounds):
        bad = facing < FLIP_COS
        if not bad.any():
            break
        key = _face_edge_keys(faces).ravel()  # edge j of face f at 3f + j
        order = np.argsort(key, kind="stable")
        sk = key[order]
        _, start, count = np.unique(sk, return_index=True, return_counts=True)
        pair = start[count == 2]  # the two sides of an edge (closed parts)
        e1, e2 = order[pair], order[pair + 1]
        f1, f2 = e1 // 3, e2 // 3
        want = (bad[f1] | bad[f2]) & (f1 != f2)
        e1, e2, f1, f2 = e1[want], e2[want], f1[want], f2[want]
        if len(f1) == 0:
            break
        j1 = e1 % 3
        a, b = faces[f1, j1], faces[f1, (j1 + 1) % 3]
        c = faces[f1, (j1 + 2) % 3]
        d = faces[f2, (e2 % 3 + 2) % 3]
        new_key = _edge_key(c, d)
        at = np.minimum(np.searchsorted(sk, new_key), len(sk) - 1)
        free = (c != d) & (sk[at] != new_key)  # no edge c–d yet
        t1 = np.stack([a, d, c], axis=1)
        t2 = np.stack([d, b, c], axis=1)
        old = np.minimum(facing[f1], facing[f2])
        new1, new2 = _facing(tq, vertices, t1, face_tet[f1]), _facing(tq, vertices, t2, face_tet[f2])
        new = np.minimum(new1, new2)
        gain = np.where(free & (new > old), new - old, 0.0)
        take = np.flatnonzero(gain > 0)
        if len(take) == 0:
            break
        take = take[np.argsort(-gain[take], kind="stable")]
        # one flip per face and per new edge: keep a flip when it is the first to claim each
        claimed = np.concatenate([f1[take], f2[take]])
        first = np.zeros(len(claimed), dtype=bool)
        first[np.unique(claimed, return_index=True)[1]] = True
        ok = first[: len(take)] & first[len(take):]
        _, first_key = np.unique(new_key[take], return_index=True)
        once = np.zeros(len(take), dtype=bool)
        once[first_key] = True
        take = take[ok & once]
        faces[f1[take]], facing[f1[take]] = t1[take], new1[take]
        faces[f2[take]], facing[f2[take]] = t2[take], new2[take]
    return faces


# ---------------------------------------------------------------------------------------
# crop: the parts of the zero set that no sample supports (hole fills of open scans)


def crop_distance(tq: TetraQuad, samples: ArrayLike) -> float:
    """Default crop distance: half the median tetrahedron edge, and at least three times
    the median spacing of the samples (so a sparse scan is not cut open between them)."""
    from .sampling import sample_spacing

    edges = np.linalg.norm(tq.vertices[tq.tets[:, TET_EDGES[:, 0]]] - tq.vertices[tq.tets[:, TET_EDGES[:, 1]]], axis=2)
    return max(0.5 * float(np.median(edges)), 3.0 * sample_spacing(samples))


def crop_zero_set(tq: TetraQuad, vertices: ArrayLike, faces: ArrayLike, samples: ArrayLike
                  ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """:func:`crop_to_samples` of a zero-set mesh of ``tq`` against the samples it was
    fitted to, at :func:`crop_distance`, with the surface's normal at each sample (∇C/|∇C|
    of the TetraQuad: where the fit holds, the data's normal, smooth across a noisy
    scan's; zero outside the band or where ∇C vanishes)."""
    from .normals import unit

    s = np.asarray(samples, dtype=np.float64).reshape(-1, 3)
    if len(s) == 0:
        return crop_to_samples(vertices, faces, s, 0.0)  # refused there, in one line
    return crop_to_samples(vertices, faces, s, crop_distance(tq, s), np.nan_to_num(unit(tq.gradient(s))))


#: The crop keeps every face within this many sample spacings of a sample: random
#: sampling leaves gaps wider than that inside the surface (up to ~4.5 spacings among
#: 100k samples), so only the rim beyond the samples' edge is eroded past it.
CROP_NEAR = 1.5
#: Neighbours of a face's balance (:func:`sample_balance`).
CROP_NEIGHBOURS = 32
#: Balance above which a face lies beyond the samples' edge: 4 / (3π) ≈ 0.42 on the edge
#: of a half-plane of samples, towards 1 beyond it; on closed inputs the faces farther
#: than CROP_NEAR spacings from every sample have a median of 0.1–0.12 and a 99th
#: percentile of 0.27–0.32 (six meshes and scans, 32 neighbours).
CROP_BALANCE = 0.3
#: Balance beyond doubt: a face with it starts the erosion by itself, without a face of
#: step 1 next to it (the fold of the zero set round a sheet's edge lies within the crop
#: distance), and a face nearer than CROP_NEAR spacings to a sample with it is beyond
#: too (the fringe of a noisy scan's edge).  Above the largest on those closed inputs:
#: 0.37–0.46 for the faces, 0.36–0.45 for the samples themselves.
CROP_SEED_BALANCE = 0.6
#: A face on the crop's cut by the samples' edge has turned away from the data when its
#: normal is more than this many degrees from the surface's at every one of its
#: CROP_NEIGHBOURS nearest samples (:func:`turned_away`).  The rim the crop keeps reaches
#: at most CROP_NEAR spacings past the samples, and over that a surface the samples
#: resolve (radius of curvature above ~3 spacings) turns by less: more is the start of
#: the fold round a sheet's edge.
CROP_TURN = 30.0
#: Rings of such faces peeled off the cut, at most: a guard on the loop, as only faces by
#: the samples' edge are peeled, a band a few faces wide.
CROP_PEEL_ROUNDS = 32
#: Points whose balance is computed at a time (their k neighbours' arrays are ~1.5 kB
#: each, so memory stays bounded whatever the number of samples).
BALANCE_CHUNK = 65_536
#: A piece of the cropped mesh nearest to fewer samples than this is not a surface the
#: samples describe (specks the erosion leaves in the rim).
CROP_MIN_SAMPLES = 10


def zero_set_components(faces: NDArray[np.int64], n_vertices: int) -> NDArray[np.int64]:
    """(V,) component label of each vertex of a triangle mesh (joined along edges)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    return connected_components(g, directed=False)[1].astype(np.int64)


def sample_balance(points: NDArray[np.float64], samples: NDArray[np.float64], sample_normals: NDArray[np.float64],
                   tree, k: int = CROP_NEIGHBOURS) -> NDArray[np.float64]:
    """(P,) how one-sided the samples around each point are: |mean of the offsets of its
    k nearest samples, projected onto the plane ⟂ their dominant normal| ÷ the k-th
    distance — 0 for samples all around it, 4 / (3π) on the straight edge of a uniform
    sampling, → 1 beyond the samples' edge, whatever way the point's own surface turns
    there (the zero set folds round the edge of a sheet).  The dominant normal is the
    principal axis of the samples' normals (n nᵀ summed: the two sides of a thin plate
    agree), so offsets along it — curvature, a crease's two faces, noise — do not
    count.  ``tree`` is a cKDTree of ``samples``."""
    k = int(min(k, len(samples)))
    out = np.zeros(len(points))
    if k < 1:
        return out
    for lo in range(0, len(points), BALANCE_CHUNK):  # (chunk, k, 3) arrays at a time
        p = points[lo:lo + BALANCE_CHUNK]
        dk, nb = tree.query(p, k=k, workers=-1)
        dk, nb = dk.reshape(len(p), k), nb.reshape(len(p), k)
        n = sample_normals[nb]
        axis = np.linalg.eigh(np.einsum("pki,pkj->pij", n, n))[1][:, :, -1]
        mean = (samples[nb] - p[:, None]).mean(axis=1)
        mean -= np.einsum("pi,pi->p", mean, axis)[:, None] * axis
        out[lo:lo + BALANCE_CHUNK] = np.linalg.norm(mean, axis=1) / np.maximum(dk[:, -1], 1e-300)
    return out


def turned_away(points: NDArray[np.float64], normals: NDArray[np.float64], samples: NDArray[np.float64],
                sample_normals: NDArray[np.float64], tree, k: int = CROP_NEIGHBOURS) -> NDArray[np.bool_]:
    """(P,) True where the unit normal at a point is more than CROP_TURN degrees from the
    normal (either orientation) at every one of its k nearest samples: the surface there
    turns away from every tangent plane the data give it.  ``tree`` is a cKDTree of
    ``samples``."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    k = int(min(k, len(samples)))
    _, idx = tree.query(points, k=k, workers=-1)
    idx = np.asarray(idx).reshape(len(points), k)
    best = np.abs(np.einsum("pd,pkd->pk", normals, sample_normals[idx])).max(axis=1)
    return best < np.cos(np.radians(CROP_TURN))


def _peel_turned_edge(v: NDArray, f: NDArray, s: NDArray, normals: NDArray, balance_normals: NDArray,
                      tree) -> NDArray[np.bool_]:
    """(F,) the faces of ``f`` to keep after peeling its boundary: ring by ring (at most
    CROP_PEEL_ROUNDS), a face on the boundary that lies by the samples' edge (its
    :func:`sample_balance` > CROP_BALANCE) and has turned away from the data
    (:func:`turned_away` against the samples' ``normals``) goes.  A face found not
    turned stays, and so does everything inside it."""
    from .sampling import face_areas_normals

    _, edge = np.unique(_face_edge_keys(f), return_inverse=True)
    edge = edge.reshape(len(f), 3)
    count = np.bincount(edge.ravel())
    alive = np.ones(len(f), dtype=bool)
    tested = np.zeros(len(f), dtype=bool)
    for _ in range(CROP_PEEL_ROUNDS):
        ids = np.flatnonzero(alive & ~tested & (count[edge] == 1).any(axis=1))
        if len(ids) == 0:
            break
        tested[ids] = True
        centroid = v[f[ids]].mean(axis=1)
        turned = np.flatnonzero(turned_away(centroid, face_areas_normals(v, f[ids])[1], s, normals, tree))
        gone = ids[turned[sample_balance(centroid[turned], s, balance_normals, tree) > CROP_BALANCE]]
        if len(gone) == 0:
            break
        alive[gone] = False
        count -= np.bincount(edge[gone].ravel(), minlength=len(count))
    return alive


def crop_to_samples(vertices: ArrayLike, faces: ArrayLike, samples: ArrayLike, distance: float,
                    sample_normals: ArrayLike | None = None) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """The triangles of a mesh that the samples support, and only the vertices they use
    (a watertight zero set cut open where the fit closed a hole of the input).  The
    TetraQuad itself is not changed.

    1. A face whose centroid lies farther than ``distance`` from every sample goes.
    2. The rim left beyond the samples' edge is eroded from that cut.  A face is beyond
       the edge when it lies farther than CROP_NEAR sample spacings from every sample and
       its samples lie to one side (:func:`sample_balance` > CROP_BALANCE), or when the
       balance is beyond doubt (> CROP_SEED_BALANCE; a face nearer than CROP_NEAR takes
       its nearest sample's).  The faces beyond joined through faces beyond to a face of
       step 1 or to one beyond doubt go.  Gaps of random sampling inside the surface
       have samples all around them and are joined to neither, so they stay closed.
    3. With ``sample_normals`` (the surface's normal at each sample), the cut's edge is
       peeled where the surface has turned away from the data, as the fold round a
       sheet's edge begins to within CROP_NEAR spacings (:func:`_peel_turned_edge`).
    4. A piece left nearest to fewer than CROP_MIN_SAMPLES samples goes."""
    from scipy.spatial import cKDTree

    from .sampling import face_areas_normals, sample_spacing

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    s = np.asarray(samples, dtype=np.float64).reshape(-1, 3)
    if len(f) == 0:
        return v[:0], f
    if len(s) == 0:
        raise TetraQuadError("cropping needs the samples the fit used, and there are none")
    tree = cKDTree(s)
    centroid = v[f].mean(axis=1)
    d, nearest_sample = tree.query(centroid, workers=-1)
    keep = d <= float(distance)
    rim = keep & (d > CROP_NEAR * sample_spacing(s, tree))
    # each sample's normal: that of the mesh's face nearest to it (the fitted surface
    # runs through the samples, smoother than their noise)
    sn = face_areas_normals(v, f)[1][cKDTree(centroid).query(s, workers=-1)[1]]
    balance = sample_balance(s, s, sn, tree)[nearest_sample]
    ids = np.flatnonzero(rim)
    balance[ids] = sample_balance(centroid[ids], s, sn, tree)
    beyond = (rim & (balance > CROP_BALANCE)) | (balance > CROP_SEED_BALANCE)
    if beyond.any():
        label = zero_set_components(f[beyond], len(v))  # over the faces beyond only
        cut = np.zeros(len(v), dtype=bool)
        cut[f[~keep]] = True
        fb = f[beyond]
        joined = np.union1d(label[fb[cut[fb]]], label[f[balance > CROP_SEED_BALANCE][:, 0]])
        keep[np.flatnonzero(beyond)[np.isin(label[fb[:, 0]], joined)]] = False
    if sample_normals is not None and keep.any():
        normals = np.asarray(sample_normals, dtype=np.float64).reshape(-1, 3)
        if len(normals) != len(s):
            raise TetraQuadError(f"cropping got {len(normals)} sample normals for {len(s)} samples")
        ids = np.flatnonzero(keep)
        keep[ids[~_peel_turned_edge(v, f[ids], s, normals, sn, tree)]] = False
    if keep.any():
        label = zero_set_components(f[keep], len(v))[f[keep][:, 0]]
        _, nearest = cKDTree(centroid[keep]).query(s, workers=-1)
        votes = np.bincount(label[nearest], minlength=len(v))
        keep[np.flatnonzero(keep)[votes[label] < CROP_MIN_SAMPLES]] = False
    f = f[keep]
    used, inverse = np.unique(f, return_inverse=True)
    return v[used], inverse.reshape(-1, 3).astype(np.int64)
