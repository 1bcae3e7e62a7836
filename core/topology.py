"""The boundary of a tet mesh and the sign of C on it.

:func:`faces_met_once` finds the faces met by one tetrahedron only (the boundary),
:func:`shared_faces` the faces two tetrahedra share,
:data:`TET_FACES_OUTWARD` winds them outward, :func:`boundary_face_signs` gives the sign
of C on each (from the Bernstein coefficients on the face), and
:func:`first_entries_positive` reads the nesting of the boundary's closed components to
decide whether every ray from outside the mesh's box meets C > 0 wherever it enters the
domain before its first root — the condition under which the renderer may skip the
tetrahedra where C only rises along the view rays (shaders/culling.py).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .bernstein import bernstein_coefficients

#: The corners of face f of a tetrahedron (the face leaving corner f out), in order.
_FACE_CORNERS = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])


def _grouped_faces(t: NDArray[np.int64], int64_keys: bool | None) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """(order, same): the 4M faces (face 4 m + f of tet m leaves vertex f out) sorted by
    their vertex triples (ascending within the triple, packed into one int64 when
    n³ < 2⁶³; ``int64_keys`` forces either way), and whether each face in that order
    has the same triple as the next one."""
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
        same = ranked[1:] == ranked[:-1]
    else:
        order = np.lexsort((hi, mid, lo))
        same = np.ones(max(len(order) - 1, 0), dtype=bool)
        for column in (lo, mid, hi):
            ranked = column[order]
            same &= ranked[1:] == ranked[:-1]
    return order, same


def faces_met_once(tets: ArrayLike, int64_keys: bool | None = None) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(m, f): the faces met by one tetrahedron only, as tet index m and the index f of
    the vertex opposite (face f of tet m leaves vertex f out).  Faces are grouped by
    sorting their vertex triples (``int64_keys``: :func:`_grouped_faces`)."""
    t = np.asarray(tets, dtype=np.int64)
    order, same = _grouped_faces(t, int64_keys)  # a face met twice is interior
    n_faces = len(order)
    shared = np.zeros(n_faces, dtype=bool)
    shared[1:] |= same
    shared[:-1] |= same
    once = np.empty(n_faces, dtype=bool)
    once[order] = ~shared
    m, f = np.nonzero(once.reshape(len(t), 4))
    return m, f


def shared_faces(
    tets: ArrayLike, int64_keys: bool | None = None
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """(m_a, f_a, m_b, f_b): the faces met by two tetrahedra (a conforming mesh meets no
    face three times), as face f_a of tet m_a and face f_b of tet m_b (face f leaves
    vertex f out), m_a < m_b."""
    t = np.asarray(tets, dtype=np.int64)
    order, same = _grouped_faces(t, int64_keys)
    k = np.flatnonzero(same)
    a, b = order[k], order[k + 1]  # the stable sort keeps a < b
    return a // 4, a % 4, b // 4, b % 4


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
    it.  :func:`first_entries_positive` is the weaker condition the renderer uses."""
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
    0 (and tets where C only rises along the ray cannot hold it: the back-facing culling
    of shaders/culling.py).  Weaker than :func:`positive_on_boundary`: a band of tets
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
