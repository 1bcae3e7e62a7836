"""The shading normals of a TetraQuad, and their continuity across tetrahedron faces.

C is a cubic on each tetrahedron and only continuous across shared faces, so its exact
gradient ∇C jumps there, by a multiple of the face's normal (the derivatives along the
face of a continuous field agree).  The normals (:data:`NORMAL_MODES`):

- ``smooth``: ∇C recovered on quadratic Lagrange elements, by nodal averaging as in the
  gradient recovery of Zienkiewicz and Zhu (:class:`SmoothGradient`): at every vertex
  and every edge midpoint of the tets that may hold the surface, the weighted mean of
  their ∇C there (:func:`surface_weights`: the tets the surface runs through count
  more than those it clips at a corner, whose ∇C at a far node is an extrapolation);
  inside a tet the quadratic interpolation of its ten nodes,
  G = Σ_k λ_k (2 λ_k − 1) G_k + Σ_{a<b} 4 λ_a λ_b G_ab.  ∇C is itself quadratic on a tet,
  so G = ∇C wherever the tets around a node agree, and G's trace on a face depends on
  the face's six nodes only: G is continuous across faces.
- ``exact``: ∇C itself, the true normal of the zero set inside each tet.
- ``blended``: the TetraQuads thesis's blended-quadric normal 2 Q(p)[0:3, :] p̂ with
  Q(p) = Σ λ_i Q_i, the piecewise linear interpolation of the vertex quadrics, so it is
  continuous too; it leaves out the term Σ_i (p̂ Q_i p̂ᵀ) ∇λ_i of ∇C, so it is not the
  normal of the surface drawn where the vertex quadrics disagree.

The measurement of the jump: points of the zero set on the faces two tets share
(:func:`surface_points_on_faces`), each side's normal at the same point, the angle
between them (:func:`normal_jumps`).  :func:`surface_points_in_tets` gives points of the
zero set inside the tets, for the agreement of a normal with a reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quadric as _q
from .bernstein import BERNSTEIN_INDICES, GRADIENT_PAIRS, gradient_control_vectors, packed_bernstein
from .tetraquad import TET_EDGES, TetraQuad
from .topology import shared_faces

#: The normals of :func:`shading_normals`, the default first.
NORMAL_MODES = ("smooth", "exact", "blended")

#: Position in GRADIENT_PAIRS of (j, k), j ≤ k.
_PAIR = {pair: n for n, pair in enumerate(GRADIENT_PAIRS)}
#: The control vector b_kk of each corner k (the gradient there).
_CORNER_PAIRS = np.array([_PAIR[(k, k)] for k in range(4)])
#: For each tet edge (a, b): b_aa, b_ab, b_bb (the midpoint's gradient is their
#: ¼, ½, ¼ combination).
_EDGE_PAIRS = np.array([[_PAIR[(a, a)], _PAIR[(a, b)], _PAIR[(b, b)]] for a, b in TET_EDGES])
#: The corners of face f of a tetrahedron (the face leaving corner f out).
_FACE_CORNERS = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
#: For each face f, the packed Bernstein coefficients free of corner f (C on the face).
_FACE_BERNSTEIN = np.array([[n for n, idx in enumerate(BERNSTEIN_INDICES) if f not in idx] for f in range(4)])


def tet_edge_ids(tets: ArrayLike) -> tuple[NDArray[np.int64], int]:
    """((M, 6) the index of each tet's edges :data:`TET_EDGES` among the mesh's unique
    edges, and their number E)."""
    t = np.asarray(tets, dtype=np.int64)
    if t.size == 0:
        return np.zeros((0, 6), dtype=np.int64), 0
    n = int(t.max()) + 1
    a, b = t[:, TET_EDGES[:, 0]], t[:, TET_EDGES[:, 1]]
    code = np.minimum(a, b) * n + np.maximum(a, b)
    unique, inverse = np.unique(code.ravel(), return_inverse=True)
    return inverse.reshape(t.shape[0], 6).astype(np.int64), int(len(unique))


def surface_weights(low: ArrayLike, high: ArrayLike) -> NDArray[np.float64]:
    """(M,) the weight of each tet in the smooth gradient's node means, from the smallest
    and the largest of its Bernstein coefficients (core.bernstein.bernstein_range):
    w = (min(−low, high) / (high − low))², 0 where they are of one strict sign (no
    surface), up to ¼ where C spans as far below zero as above (the surface runs
    through the tet's middle), small where the surface only clips a corner."""
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    span = hi - lo
    with np.errstate(divide="ignore", invalid="ignore"):
        balance = np.where(span > 0.0, np.minimum(-lo, hi) / span, 0.0)
    return np.clip(balance, 0.0, None) ** 2


def _node_means(values: NDArray, nodes: NDArray, n_nodes: int, weight: NDArray) -> NDArray[np.float64]:
    """(n_nodes, 3) per node the ``weight``-ed mean of the values (K, 3) at ``nodes`` (K,);
    the plain mean where a node's weights sum to zero, 0 where no value names it."""
    out = np.zeros((n_nodes, 3))
    w_sum = np.bincount(nodes, weights=weight, minlength=n_nodes)
    count = np.bincount(nodes, minlength=n_nodes).astype(np.float64)
    plain = w_sum <= 0.0
    w = np.where(plain[nodes], 1.0, weight)
    total = np.where(plain, count, w_sum)
    for d in range(3):
        out[:, d] = np.bincount(nodes, weights=w * values[:, d], minlength=n_nodes)
    return out / np.maximum(total, 1e-300)[:, None]


@dataclass(eq=False)
class SmoothGradient:
    """The recovered gradient G of a tet mesh (module doc): ``tets`` (M, 4),
    ``tet_edges`` (M, 6) indices into ``edge_values`` (E, 3) of the tet edges
    :data:`core.tetraquad.TET_EDGES`, ``vertex_values`` (N, 3)."""

    tets: NDArray[np.int64]
    tet_edges: NDArray[np.int64]
    vertex_values: NDArray[np.float64]
    edge_values: NDArray[np.float64]

    @classmethod
    def from_bernstein(
        cls,
        tets: ArrayLike,
        n_vertices: int,
        packed: ArrayLike,
        inverse: ArrayLike,
        weights: ArrayLike | None = None,
    ) -> "SmoothGradient":
        """From each tet's packed Bernstein coefficients (M, 20)
        (core.bernstein.packed_bernstein) and inverse edge matrices (M, 3, 3): the
        nodes are the means over their tets with ``weights`` (default
        :func:`surface_weights`, zero for the tets that hold no point of C = 0), the
        plain means over all of a node's tets where its weights sum to zero."""
        t = np.asarray(tets, dtype=np.int64)
        S = np.asarray(packed, dtype=np.float64)
        if weights is None:
            weights = surface_weights(S.min(axis=1), S.max(axis=1))
        weight = np.asarray(weights, dtype=np.float64)
        b = gradient_control_vectors(S, inverse)  # (M, 10, 3)
        corner = b[:, _CORNER_PAIRS]  # (M, 4, 3): ∇C_T at the corners
        mid = 0.25 * b[:, _EDGE_PAIRS[:, 0]] + 0.5 * b[:, _EDGE_PAIRS[:, 1]] + 0.25 * b[:, _EDGE_PAIRS[:, 2]]
        edges, n_edges = tet_edge_ids(t)
        vertex_values = _node_means(corner.reshape(-1, 3), t.ravel(), int(n_vertices), np.repeat(weight, 4))
        edge_values = _node_means(mid.reshape(-1, 3), edges.ravel(), n_edges, np.repeat(weight, 6))
        return cls(t, edges, vertex_values, edge_values)

    @classmethod
    def of(cls, tq: TetraQuad) -> "SmoothGradient":
        """The recovered gradient of a TetraQuad (:meth:`from_bernstein` over all its tets)."""
        packed = packed_bernstein(tq.vertices, tq.tets, tq.quadrics)
        return cls.from_bernstein(tq.tets, tq.n_vertices, packed, tq.barycentric_gradients()[:, 1:])

    def nodes(self, tet_ids: ArrayLike) -> NDArray[np.float64]:
        """(P, 10, 3) the nodal values of tets ``tet_ids``: corners 0..3, then the edges
        in the order of TET_EDGES."""
        ids = np.asarray(tet_ids, dtype=np.int64)
        return np.concatenate([self.vertex_values[self.tets[ids]], self.edge_values[self.tet_edges[ids]]], axis=1)

    def at(self, lam: ArrayLike, tet_ids: ArrayLike) -> NDArray[np.float64]:
        """G at barycentric coordinates ``lam`` (P, 4) of tets ``tet_ids`` (P,)."""
        lam = np.asarray(lam, dtype=np.float64)
        basis = np.concatenate([lam * (2.0 * lam - 1.0), 4.0 * lam[:, TET_EDGES[:, 0]] * lam[:, TET_EDGES[:, 1]]], axis=1)
        return np.einsum("pn,pnd->pd", basis, self.nodes(tet_ids))


def shading_normals(
    tq: TetraQuad, points: ArrayLike, tet_ids: ArrayLike, mode: str, smooth: SmoothGradient | None = None
) -> NDArray[np.float64]:
    """(P, 3) unit normals of ``mode`` (:data:`NORMAL_MODES`) at ``points`` in tets
    ``tet_ids`` (along ∇C: towards C > 0); NaN where the vector vanishes.  ``smooth``:
    the SmoothGradient of ``tq`` when already at hand."""
    if mode not in NORMAL_MODES:
        raise ValueError(f"normal mode must be one of {NORMAL_MODES}, got {mode!r}")
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ids = np.asarray(tet_ids, dtype=np.int64).reshape(-1)
    if mode == "smooth":
        g = (smooth or SmoothGradient.of(tq)).at(tq.barycentric(p, ids), ids)
    else:
        g = tq.gradient(p, ids, mode=mode)
    return unit(g)


def unit(v: ArrayLike) -> NDArray[np.float64]:
    """Rows of ``v`` scaled to unit length; NaN rows where a row is zero."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(n > 0.0, v / n, np.nan)


def angles(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Angles in degrees between the rows of ``a`` and ``b`` (any lengths)."""
    c = np.einsum("...d,...d->...", unit(a), unit(b))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _chord_roots(p_in, p_out, Q_in, Q_out):
    """The root nearest p_in of C along each chord p_in → p_out (NaN for none) and the
    points."""
    t = _q.nearest_root(_q.chord_cubic(p_in, p_out, Q_in, Q_out))
    return t, t[..., None] * p_in + (1.0 - t[..., None]) * p_out


def surface_points_on_faces(
    tq: TetraQuad, per_face: int = 4, seed: int | None = 0
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """(points (P, 3), tet_a (P,), tet_b (P,)): points of C = 0 on faces shared by tets
    tet_a and tet_b.  On each shared face whose Bernstein coefficients are not all of one
    strict sign (the others hold no zero), ``per_face`` chords from a random point of
    one edge of the face to a random point of another; the root of C nearest the first
    end of each chord (C on the face is the same cubic from both sides)."""
    rng = np.random.default_rng(seed)
    m_a, f_a, m_b, _ = shared_faces(tq.tets)
    packed = packed_bernstein(tq.vertices, tq.tets[m_a], tq.quadrics)
    on_face = np.take_along_axis(packed, _FACE_BERNSTEIN[f_a], axis=1)
    live = (on_face.min(axis=1) <= 0.0) & (on_face.max(axis=1) >= 0.0)
    m_a, f_a, m_b = m_a[live], f_a[live], m_b[live]
    corners = tq.tets[m_a[:, None], _FACE_CORNERS[f_a]]  # (F, 3)
    F, K = len(m_a), int(per_face)
    first = rng.integers(0, 3, (F, K))
    second = (first + rng.integers(1, 3, (F, K))) % 3
    weights = []
    for edge in (first, second):
        u = rng.uniform(size=(F, K))
        w = np.zeros((F, K, 3))
        np.put_along_axis(w, edge[..., None], (1.0 - u)[..., None], axis=2)
        np.put_along_axis(w, ((edge + 1) % 3)[..., None], u[..., None], axis=2)
        weights.append(w)
    V, Q = tq.vertices[corners], tq.quadrics[corners]
    p_in, p_out = (np.einsum("fkc,fcd->fkd", w, V) for w in weights)
    Q_in, Q_out = (np.einsum("fkc,fcij->fkij", w, Q) for w in weights)
    t, p = _chord_roots(p_in, p_out, Q_in, Q_out)
    ok = np.isfinite(t)
    return p[ok], np.broadcast_to(m_a[:, None], (F, K))[ok], np.broadcast_to(m_b[:, None], (F, K))[ok]


def surface_points_in_tets(
    tq: TetraQuad, per_tet: int = 2, seed: int | None = 0
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(points (P, 3), tet ids (P,)): points of C = 0 inside the tets: in each tet whose
    Bernstein coefficients are not all of one strict sign, ``per_tet`` chords between
    two points drawn uniformly in the tet, and the root nearest the first end."""
    rng = np.random.default_rng(seed)
    packed = packed_bernstein(tq.vertices, tq.tets, tq.quadrics)
    live = np.flatnonzero((packed.min(axis=1) <= 0.0) & (packed.max(axis=1) >= 0.0))
    M, K = len(live), int(per_tet)
    w_in, w_out = rng.dirichlet(np.ones(4), (M, K)), rng.dirichlet(np.ones(4), (M, K))
    V, Q = tq.vertices[tq.tets[live]], tq.quadrics[tq.tets[live]]
    p_in, p_out = (np.einsum("fkc,fcd->fkd", w, V) for w in (w_in, w_out))
    Q_in, Q_out = (np.einsum("fkc,fcij->fkij", w, Q) for w in (w_in, w_out))
    t, p = _chord_roots(p_in, p_out, Q_in, Q_out)
    ok = np.isfinite(t)
    return p[ok], np.broadcast_to(live[:, None], (M, K))[ok]


def normal_jumps(
    tq: TetraQuad, modes: tuple[str, ...] = NORMAL_MODES, per_face: int = 4, seed: int | None = 0
) -> dict[str, NDArray[np.float64]]:
    """Per normal mode, the angles (degrees) between the normals the two tets of a
    shared face give at the same point of C = 0 on it (:func:`surface_points_on_faces`):
    0 for a normal continuous across faces."""
    p, a, b = surface_points_on_faces(tq, per_face, seed)
    smooth = SmoothGradient.of(tq) if "smooth" in modes else None
    return {mode: angles(shading_normals(tq, p, a, mode, smooth), shading_normals(tq, p, b, mode, smooth))
            for mode in modes}


def image_seams(
    normals: ArrayLike, tet: ArrayLike, points: ArrayLike, gap: float = 3.0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(across, within): the seams of a normal image.  For every three consecutive hit
    pixels a, b, c of a row or a column on one piece of surface (the hit points of
    neighbours no more than ``gap`` times the image's median neighbour distance apart:
    no silhouette or occlusion between them), the second difference
    |n_a − 2 n_b + n_c| of the unit normals (radians, given in degrees), which a
    normal continuous across faces keeps of the order of its variation within a tet
    and a jump between a and b or b and c does not; ``across`` for the triples whose
    pixels lie in more than one tet, ``within`` for those in one tet.  ``normals`` and
    ``points`` (H, W, 3), ``tet`` (H, W) the tet of each pixel's hit, −1 where none."""
    n = unit(np.asarray(normals, dtype=np.float64))
    p = np.asarray(points, dtype=np.float64)
    tet = np.asarray(tet)
    steps = []
    for axis in (0, 1):
        d = np.linalg.norm(np.diff(p, axis=axis), axis=-1)
        both = (np.delete(tet, 0, axis=axis) >= 0) & (np.delete(tet, -1, axis=axis) >= 0)
        steps.append(d[both & np.isfinite(d)])
    limit = gap * float(np.median(np.concatenate(steps))) if sum(len(x) for x in steps) else 0.0
    across, within = [], []
    for axis in (0, 1):
        take = lambda a, k: np.take(a, range(k, a.shape[axis] - 2 + k), axis=axis)
        a, pts, t = ([take(x, k) for k in range(3)] for x in (n, p, tet))
        ok = (t[0] >= 0) & (t[1] >= 0) & (t[2] >= 0) & np.isfinite(a[0] + a[1] + a[2]).all(axis=-1)
        with np.errstate(invalid="ignore"):
            ok &= (np.linalg.norm(pts[1] - pts[0], axis=-1) <= limit) & (np.linalg.norm(pts[2] - pts[1], axis=-1) <= limit)
        d = np.degrees(np.linalg.norm(a[0] - 2.0 * a[1] + a[2], axis=-1))
        one = (t[0] == t[1]) & (t[1] == t[2])
        across.append(d[ok & ~one])
        within.append(d[ok & one])
    return np.concatenate(across), np.concatenate(within)
