"""Least-squares quadrics for a band tetrahedral mesh (the fit of the TetraQuads thesis).

The field of a TetraQuad, ``C(p) = Σ_k λ_k(p) p̂ Q_k p̂ᵀ``, is linear in all quadric
coefficients, so fitting it to oriented surface samples (p_s, n_s) is linear least
squares.  Each vertex's quadric is parametrised in a local frame centred at the vertex v_i
and scaled by its mean edge length h_i, ``u = (p − v_i) / h_i``:

    C_i(p) = h_i · ψ(u) · c_i,   ψ(u) = [u_x², u_y², u_z², 2u_xu_y, 2u_xu_z, 2u_yu_z,
                                        2u_x, 2u_y, 2u_z, 1]

(``c_i`` are the packed coefficients a..j of core.quadric in that frame), which makes every
row below dimensionless and the normal equations well conditioned; ``to_quadrics``
converts back to ``Q_i = h_i Mᵀ unpack(c_i) M`` with ``M = [[I/h_i, −v_i/h_i], [0, 1]]``.

Rows (each with its weight from :class:`FitParams`):

* value rows      C(p_s) / h_s = 0                       (the samples lie on C = 0)
* gradient rows   ∇C(p_s) = n_s                           (C behaves like a signed distance)
* smoothness rows per edge (i, j), at its midpoint m: value, gradient and Hessian of
  C_i − C_j, scaled by the edge length (neighbouring quadrics describe the same field);
  the value and gradient rows alone (``continuity_weight``) keep ∇C from jumping across
  tet faces where the surface passes: ∇C = Σ_k λ_k ∇C_k + Σ_k C_k ∇λ_k, and the second
  sum, which differs from tet to tet, is Σ_k (C_k − C) ∇λ_k — the disagreement of the
  corners' quadrics (without these rows a vertex lying on the surface made a visible
  cone point, the quadrics around it disagreeing there by a tenth of an edge)
* distance rows   C(v_i) = d_i, where d_i is the signed distance of v_i to the tangent planes
  of its nearest samples (at least its distance to the nearest sample, with the sign of
  the samples' winding number where the planes' is in doubt: :func:`_plane_prior`),
  weighted by how far v_i is from the data (kills spurious sheets in the band's empty
  parts)
* ridge           c_i ≈ c_i⁰, the quadric of that tangent plane (fixes the null space of
  vertices that see few samples)

``fit_local`` solves one 10×10 system per vertex (samples of the vertex star weighted by
λ_i, batched); ``fit_global`` solves the coupled sparse system of the blended field by
block-Jacobi preconditioned conjugate gradients on the normal equations, started from
the tangent-plane prior c⁰ (as few iterations as from the local fit, whose solves it
saves), the matrix products on a few threads; the normal matrix is assembled block by
block (one 10×10 block per pair of vertices sharing a tet) from per-tet Gram matrices of
the rows, never from the rows, in single precision where the tolerance allows.
``fit`` sets the weights from the samples' measured noise (:func:`noise_weights`),
first bisects the tetrahedra a sharp crease of the samples runs through
(``core.tetrahedralize.refine_creases``: the cubic rounds a crease over about one tet,
so finer tets along it keep it sharper), repairs the pieces of the zero set that no
sample supports (smoothness rows around them, core.support) and adds adaptive
refinement: tetrahedra whose residual stays high are split with
``core.tetrahedralize.refine_tets`` and the quadrics refitted.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from . import quadric as _q
from . import spd
from .errors import BuildError
from .params import FitParams
from .sampling import Samples
from .tetrahedralize import refine_creases, refine_tets
from .tetraquad import TET_EDGES, TetraQuad

Progress = Callable[[str, float], None]


@dataclass
class FitResult:
    """Outcome of :func:`fit`: the (possibly refined) mesh, its quadrics and diagnostics."""

    vertices: NDArray[np.float64]
    tets: NDArray[np.int64]
    quadrics: NDArray[np.float64]
    residual: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------
# the basis ψ(u) and its derivatives (packing order a..j of core.quadric)


def basis(u: NDArray) -> NDArray[np.float64]:
    """ψ(u) (..., 10) with ψ·c = û unpack(c) ûᵀ."""
    x, y, z = u[..., 0], u[..., 1], u[..., 2]
    out = np.empty(u.shape[:-1] + (10,))
    out[..., 0] = x * x
    out[..., 1] = y * y
    out[..., 2] = z * z
    out[..., 3] = 2 * x * y
    out[..., 4] = 2 * x * z
    out[..., 5] = 2 * y * z
    out[..., 6] = 2 * x
    out[..., 7] = 2 * y
    out[..., 8] = 2 * z
    out[..., 9] = 1.0
    return out


#: The nonzero entries of ∂ψ/∂u_d, per direction d, as (column, axis a): 2·u_a, or 2
#: where a = −1.
_DPSI_ENTRIES = (((0, 0), (3, 1), (4, 2), (6, -1)), ((1, 1), (3, 0), (5, 2), (7, -1)), ((2, 2), (4, 0), (5, 1), (8, -1)))


def basis_gradient(u: NDArray) -> NDArray[np.float64]:
    """∂ψ/∂u (..., 3, 10)."""
    out = np.zeros(u.shape[:-1] + (3, 10))
    for d, entries in enumerate(_DPSI_ENTRIES):
        for col, axis in entries:
            out[..., d, col] = 2.0 * u[..., axis] if axis >= 0 else 2.0
    return out

#: ψ_k = coefficient · u^exponent (packing order a..j).
_PSI_EXP = np.array([[2, 0, 0], [0, 2, 0], [0, 0, 2], [1, 1, 0], [1, 0, 1], [0, 1, 1],
                     [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]])
_PSI_COEF = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 1.0])
#: The 35 monomials u^α of degree ≤ 4, and the 4 of degree ≤ 1.
_MONO4 = np.array([(a, b, c) for a in range(5) for b in range(5) for c in range(5) if a + b + c <= 4])
_MONO1 = _MONO4[_MONO4.sum(axis=1) <= 1]


def _moment_kernels() -> tuple[NDArray, NDArray, NDArray]:
    """Constant tensors with ψψᵀ = Σ_α u^α K_val[α], Σ_d ∂_dψᵀ∂_dψ = Σ_α u^α K_grad[α] and
    Σ_d ∂_dψ n_d = Σ_{β,d} u^β n_d K_rhs[β, d]: the local normal equations from moments."""
    index = {tuple(e): i for i, e in enumerate(_MONO4)}
    Kv = np.zeros((len(_MONO4), 10, 10))
    Kg = np.zeros((len(_MONO4), 10, 10))
    Kr = np.zeros((len(_MONO1), 3, 10))
    index1 = {tuple(e): i for i, e in enumerate(_MONO1)}
    for k in range(10):
        for l in range(10):
            Kv[index[tuple(_PSI_EXP[k] + _PSI_EXP[l])], k, l] += _PSI_COEF[k] * _PSI_COEF[l]
            for d in range(3):
                if _PSI_EXP[k, d] and _PSI_EXP[l, d]:
                    e = _PSI_EXP[k] + _PSI_EXP[l]
                    e = e.copy()
                    e[d] -= 2
                    Kg[index[tuple(e)], k, l] += (_PSI_COEF[k] * _PSI_EXP[k, d]) * (_PSI_COEF[l] * _PSI_EXP[l, d])
        for d in range(3):
            if _PSI_EXP[k, d]:
                e = _PSI_EXP[k].copy()
                e[d] -= 1
                Kr[index1[tuple(e)], d, k] += _PSI_COEF[k] * _PSI_EXP[k, d]
    return Kv, Kg, Kr


_K_VAL, _K_GRAD, _K_RHS = _moment_kernels()


def _monomials(u: NDArray, exponents: NDArray) -> NDArray[np.float64]:
    """u^α for each exponent row α: (K,3) → (K, len(exponents))."""
    deg = int(exponents.max()) + 1
    pw = [[np.ones(len(u))] for _ in range(3)]
    for axis in range(3):
        for _ in range(1, deg):
            pw[axis].append(pw[axis][-1] * u[:, axis])
    out = np.empty((len(exponents), len(u)))
    for k, (a, b, c) in enumerate(exponents):
        np.multiply(pw[0][a], pw[1][b], out=out[k])
        out[k] *= pw[2][c]
    return out.T


#: Hessian rows of ψ (6, 10): H_xx, H_yy, H_zz, √2·H_xy, √2·H_xz, √2·H_yz (Frobenius-consistent).
_HESSIAN = np.zeros((6, 10))
_HESSIAN[[0, 1, 2], [0, 1, 2]] = 2.0
_HESSIAN[[3, 4, 5], [3, 4, 5]] = 2.0 * np.sqrt(2.0)


def _frames(h: NDArray, v: NDArray) -> NDArray[np.float64]:
    """M (N,4,4) with û = M p̂ = [(p − v)/h, 1]."""
    M = np.zeros((len(v), 4, 4))
    M[:, [0, 1, 2], [0, 1, 2]] = 1.0 / h[:, None]
    M[:, :3, 3] = -v / h[:, None]
    M[:, 3, 3] = 1.0
    return M


def to_quadrics(c: NDArray, vertices: NDArray, h: NDArray) -> NDArray[np.float64]:
    """Local coefficients c (N,10) → quadrics Q_i = h_i Mᵀ unpack(c_i) M (N,4,4)."""
    M = _frames(h, vertices)
    Q = np.einsum("nki,nkl,nlj->nij", M, _q.unpack(c), M) * h[:, None, None]
    return 0.5 * (Q + np.swapaxes(Q, 1, 2))


def from_quadrics(Q: NDArray, vertices: NDArray, h: NDArray) -> NDArray[np.float64]:
    """Inverse of :func:`to_quadrics`: c_i = pack(M⁻ᵀ Q_i M⁻¹ / h_i)."""
    Minv = np.linalg.inv(_frames(h, vertices))
    Qu = np.einsum("nki,nkl,nlj->nij", Minv, np.asarray(Q, dtype=np.float64), Minv) / h[:, None, None]
    return _q.pack(Qu)


# ---------------------------------------------------------------------------------------
# mesh helpers


def tet_edges(tets: NDArray) -> NDArray[np.int64]:
    """Unique undirected edges (E,2) of a tet mesh, i < j."""
    e = np.sort(tets[:, TET_EDGES].reshape(-1, 2), axis=1)
    n = np.int64(tets.max()) + 1 if len(tets) else np.int64(1)
    keys = np.unique(e[:, 0] * n + e[:, 1])
    return np.stack([keys // n, keys % n], axis=1)


def vertex_scales(vertices: NDArray, edges: NDArray, n: int) -> NDArray[np.float64]:
    """h_i: mean length of the edges at each vertex (the local frame's scale)."""
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    s = np.bincount(edges.ravel(), weights=np.repeat(length, 2), minlength=n)
    c = np.bincount(edges.ravel(), minlength=n)
    h = np.where(c > 0, s / np.maximum(c, 1), 0.0)
    if (h <= 0).any():
        h[h <= 0] = float(np.median(h[h > 0])) if (h > 0).any() else 1.0
    return h


@dataclass
class _Samples:
    """Samples located in the band: tet ids, λ, ∇λ (per sample's tet)."""

    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    tet: NDArray[np.int64]
    lam: NDArray[np.float64]
    dlam: NDArray[np.float64]
    outside: int


def _locate(vertices: NDArray, tets: NDArray, points: NDArray, normals: NDArray,
            tet_of_sample: NDArray | None = None) -> _Samples:
    """Find each sample's tet, or take ``tet_of_sample`` when known (samples outside the
    band, −1, are dropped and counted)."""
    tq = TetraQuad(vertices, tets, np.zeros((len(vertices), 4, 4)))
    ids = tq.locate(points) if tet_of_sample is None else tet_of_sample
    ok = ids >= 0
    ids = ids[ok]
    lam = np.clip(tq.barycentric(points[ok], ids), 0.0, 1.0)
    lam /= lam.sum(axis=1, keepdims=True)
    dlam = tq.barycentric_gradients()[ids]
    return _Samples(points[ok], normals[ok], ids, lam, dlam, int((~ok).sum()))


#: Tangent planes of this many nearest samples are checked for agreement on the side of
#: a vertex away from the data (:func:`_plane_prior`).
SIDE_NEIGHBOURS = 16
#: A vertex lies beside its nearest tangent planes, not in front of or behind them, when
#: its plane distance is below this share of its distance to the nearest sample.
BESIDE = 0.8


def _plane_prior(
    vertices: NDArray, h: NDArray, points: NDArray, normals: NDArray, k: int, reach: float = 0.75,
) -> tuple[NDArray, NDArray, NDArray]:
    """Tangent-plane prior per vertex: (c⁰ (N,10), signed distance d (N,), distance to data (N,)).

    d_i = Σ_k w_k n_k·(v_i − p_k) over the k nearest samples (w ∝ 1/(r_k² + h_i²)), at
    least as large as the distance to the nearest sample less the samples' spacing (the
    planes underestimate it beyond a convex edge, where the vertex lies beside them); c⁰
    is the plane C = n̄·(p − v_i) + d_i in the local frame (linear coefficients n̄/2,
    j = d_i/h_i).  For a vertex more than ``reach`` edge lengths h_i from the data whose
    sign is in doubt — its SIDE_NEIGHBOURS nearest planes disagree on its side, or it
    lies BESIDE them, as beyond a sharp tip, where normals estimated from a scan can be
    the other face's — the sign is that of the samples' winding number
    (:func:`core.sampling.winding_numbers`: −1 inside where it is above 3/4, +1 outside
    where it is below 1/4; in between, by a hole of an open surface, the planes' sign
    and distance: the surface may go on across the hole, nearer than any sample).
    """
    from .sampling import sample_spacing, surface_tree, winding_numbers

    tree = surface_tree(points)
    k = max(1, min(int(k), len(points)))
    # one query serves both the planes and the side check: a query's cost is its descent
    # to the samples, nearly the same for k and for SIDE_NEIGHBOURS neighbours
    check = len(points) > SIDE_NEIGHBOURS
    K = max(k, SIDE_NEIGHBOURS) if check else k
    r, nearest = tree.query(vertices, k=K, workers=-1)
    r = r.reshape(len(vertices), K)[:, :k]
    nearest = nearest.reshape(len(vertices), K)
    idx = nearest[:, :k]
    w = 1.0 / (r * r + (h[:, None] ** 2))
    w /= w.sum(axis=1, keepdims=True)
    nk = normals[idx]
    plane = np.einsum("nk,nkd,nkd->n", w, nk, vertices[:, None, :] - points[idx])
    sign = np.where(plane < 0, -1.0, 1.0)
    floor = r[:, 0] - sample_spacing(points, tree)
    away = np.flatnonzero(r[:, 0] > reach * h)
    if len(away) and check:
        side = nearest[away, :SIDE_NEIGHBOURS]
        heights = np.einsum("nkd,nkd->nk", normals[side], vertices[away][:, None, :] - points[side])
        mixed = (heights > 0).any(axis=1) & (heights < 0).any(axis=1)
        doubt = away[mixed | (np.abs(plane[away]) < BESIDE * r[away, 0])]
        wn = winding_numbers(points, normals, vertices[doubt])
        sign[doubt] = np.where(wn > 0.75, -1.0, np.where(wn < 0.25, 1.0, sign[doubt]))
        floor[doubt[(wn >= 0.25) & (wn <= 0.75)]] = 0.0  # by a hole: the surface may go on closer
    dist = sign * np.maximum(np.abs(plane), floor)
    nbar = np.einsum("nk,nkd->nd", w, nk)
    nbar /= np.maximum(np.linalg.norm(nbar, axis=1, keepdims=True), 1e-12)
    c0 = np.zeros((len(vertices), 10))
    c0[:, 6:9] = 0.5 * nbar
    c0[:, 9] = dist / h
    return c0, dist, r[:, 0]


def _mesh_and_samples(vertices: ArrayLike, tets: ArrayLike, samples: Samples):
    """The band as contiguous float64 / int64 arrays (tets positively oriented, as
    core.tetrahedralize makes them) and the samples' arrays (validated by
    :meth:`core.sampling.Samples.of`, with normals)."""
    if samples.normals is None:
        raise BuildError("the fit needs the samples' normals")
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    t = np.ascontiguousarray(tets, dtype=np.int64)
    return v, t, samples.points, samples.normals


# ---------------------------------------------------------------------------------------
# rows of the blended field at the samples


def _sample_rows(v: NDArray, t: NDArray, h: NDArray, s: _Samples):
    """Value rows (P,4,10) and gradient rows (P,3,4,10) in the local unknowns c_k.

    C(p) = Σ_k λ_k h_k ψ(u_k)·c_k,  ∇C(p) = Σ_k [λ_k ∂ψ(u_k) c_k + ∇λ_k h_k ψ(u_k)·c_k];
    value rows are divided by h_s, the mean scale of the sample's tet.  Formed in chunks
    of ROW_CHUNK samples on a few threads (elementwise, so the same as in one piece).
    """
    from .threads import over_chunks

    P = len(s.points)
    corners = t[s.tet]  # (P,4)
    value = np.empty((P, 4, 10))
    grad = np.empty((P, 3, 4, 10))

    def job(part: slice) -> None:
        hk = h[corners[part]]  # (m,4)
        u = (s.points[part, None, :] - v[corners[part]]) / hk[..., None]  # (m,4,3)
        psi = basis(u)  # (m,4,10)
        hs = hk.mean(axis=1)
        lam = s.lam[part]
        value[part] = (lam * hk / hs[:, None])[..., None] * psi
        g = grad[part]
        np.multiply((s.dlam[part].transpose(0, 2, 1) * hk[:, None, :])[..., None], psi[:, None], out=g)
        # + λ_k ∂_d ψ(u_k): four entries per direction d (_DPSI_ENTRIES)
        lam2 = 2.0 * lam
        for d, entries in enumerate(_DPSI_ENTRIES):
            for col, axis in entries:
                g[:, d, :, col] += lam2 * u[..., axis] if axis >= 0 else lam2

    over_chunks(P, ROW_CHUNK, job)
    return corners, value, grad


#: Samples whose rows :func:`_sample_rows` forms at once on one thread.
ROW_CHUNK = 8192


def _block_accumulate(index: NDArray, blocks: NDArray, n: int) -> NDArray:
    """Σ of blocks (K, ...) into n bins given by index (K,) (a sparse incidence product,
    made column by column: no sort; in the blocks' precision)."""
    shape = blocks.shape[1:]
    flat = blocks.reshape(len(blocks), -1)
    K = len(index)
    S = sp.csc_matrix((np.ones(K, dtype=flat.dtype), np.asarray(index, dtype=np.int64), np.arange(K + 1)), shape=(n, K))
    return np.asarray(S @ flat).reshape((n,) + shape)


# ---------------------------------------------------------------------------------------
# local fit


def _local_coefficients(
    v: NDArray, t: NDArray, h: NDArray, s: _Samples, c0: NDArray, params: FitParams
) -> NDArray[np.float64]:
    """Per-vertex fits: minimise Σ_{s∈star(i)} λ_i(s) [w_v (ψ c_i)² + w_g |∂ψ c_i − n_s|²]
    + ridge |c_i − c⁰_i|² with ψ, ∂ψ in vertex i's frame; one batched 10×10 solve."""
    N, r = _local_system(v, t, h, s, c0, params)
    return spd.solve(N, r)


def _local_system(
    v: NDArray, t: NDArray, h: NDArray, s: _Samples, c0: NDArray, params: FitParams
) -> tuple[NDArray, NDArray]:
    """The per-vertex normal equations N_i c_i = r_i of the local fit, (n,10,10) and (n,10),
    assembled from moments Σ_s λ_i(s) u^α (no per-sample 10×10 products)."""
    n = len(v)
    corners = t[s.tet].ravel()  # (4P,)
    lam = s.lam.ravel()
    u = (np.repeat(s.points, 4, axis=0) - v[corners]) / h[corners][:, None]
    nrm = np.repeat(s.normals, 4, axis=0)
    # moments Σ λ u^α per vertex, then N_i = Σ_α m_iα (w_v K_val + w_g K_grad)[α]
    S = sp.csr_matrix((lam, (corners, np.arange(len(corners)))), shape=(n, len(corners)))
    m4 = np.asarray(S @ _monomials(u, _MONO4))
    m1 = _monomials(u, _MONO1)
    mr = np.asarray(S @ (m1[:, :, None] * nrm[:, None, :]).reshape(len(u), -1))
    K = params.value_weight * _K_VAL + params.gradient_weight * _K_GRAD
    N = (m4 @ K.reshape(len(_MONO4), 100)).reshape(n, 10, 10)
    r = params.gradient_weight * (mr @ _K_RHS.reshape(-1, 10))
    ridge = max(params.ridge, 1e-14)
    N[:, np.arange(10), np.arange(10)] += ridge
    r += ridge * c0
    return N, r


def fit_local(
    vertices: ArrayLike, tets: ArrayLike, samples: Samples, params: FitParams | None = None
) -> NDArray[np.float64]:
    """Quadrics (N,4,4) from independent per-vertex least-squares fits (see module doc)."""
    params = params or FitParams(method="local")
    v, t, p, nrm = _mesh_and_samples(vertices, tets, samples)
    h = vertex_scales(v, tet_edges(t), len(v))
    s = _locate(v, t, p, nrm)
    c0, _, _ = _plane_prior(v, h, p, nrm, params.distance_neighbours, 0.5 * params.far_distance)
    return to_quadrics(_local_coefficients(v, t, h, s, c0, params), v, h)


# ---------------------------------------------------------------------------------------
# global fit


def _smoothness_rows(v: NDArray, t: NDArray, h: NDArray, params: FitParams, edges: NDArray | None = None):
    """Per edge (i, j) (E,2) at its midpoint m: the value and gradient rows (E,4,2,10) of
    C_i − C_j (side 0 = +c_i, side 1 = −c_j), weighted by √(smoothness_weight +
    continuity_weight), and the Hessian rows (E,6,2) on the coefficients a..f of each
    side, weighted by √smoothness_weight; over every edge of the tets ``t``, or over
    ``edges`` when given."""
    e = tet_edges(t) if edges is None else edges
    E = len(e)
    m = 0.5 * (v[e[:, 0]] + v[e[:, 1]])
    he = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    wc = np.sqrt(params.smoothness_weight + params.continuity_weight)
    ws = np.sqrt(params.smoothness_weight)
    vg = np.empty((E, 4, 2, 10))
    hess = np.empty((E, 6, 2))
    for side, sign in ((0, 1.0), (1, -1.0)):
        hi = h[e[:, side]]
        u = (m - v[e[:, side]]) / hi[:, None]
        vg[:, 0, side] = (sign * wc) * (hi / he)[:, None] * basis(u)
        vg[:, 1:4, side] = (sign * wc) * basis_gradient(u)
        hess[:, :, side] = (sign * ws) * (he / hi)[:, None] * _HESSIAN.max(axis=1)[None, :]
    return e, vg, hess


def _edge_rows(vg: NDArray, hess: NDArray) -> NDArray[np.float64]:
    """The smoothness rows of :func:`_smoothness_rows` as one array (E,10,2,10): rows 0–3
    value and gradient, rows 4–9 the Hessian on the coefficients a..f of each side."""
    rows = np.zeros((len(vg), 10, 2, 10))
    rows[:, :4] = vg
    i6 = np.arange(6)
    rows[:, 4 + i6, 0, i6] = hess[:, :, 0]
    rows[:, 4 + i6, 1, i6] = hess[:, :, 1]
    return rows


def _vertex_pairs(t: NDArray, tet_ids: NDArray, edges: NDArray, n: int) -> tuple[NDArray, NDArray, NDArray]:
    """Sorted unique keys i·n + j of the ordered vertex pairs (i, j) that share one of the
    tets ``tet_ids`` or an edge of ``edges`` (E,2), plus every (i, i); the index (T,16) of
    each of those tets' corner pairs (a, b) among the keys, and that of the edge pairs
    (E,4) in the order (0,0), (0,1), (1,0), (1,1)."""
    corners = t[tet_ids]
    keys = (corners[:, :, None] * np.int64(n) + corners[:, None, :]).reshape(-1, 16)
    ekeys = (edges[:, :, None] * np.int64(n) + edges[:, None, :]).reshape(-1, 4)
    unique = np.unique(np.concatenate([keys.ravel(), ekeys.ravel(), np.arange(n, dtype=np.int64) * (n + 1)]))
    return unique, np.searchsorted(unique, keys), np.searchsorted(unique, ekeys)


#: Bytes of the groups' Gram matrices formed at once by :func:`_gram_blocks` (with their
#: sums and reordering, about four times that is held; the rows are made a chunk at a
#: time too): bounds the normal equations' memory beyond the matrix itself.
GRAM_CHUNK_BYTES = 32 * 1024**2


def _chunk(K: int) -> int:
    """Groups per chunk of :func:`_gram_blocks` for rows on K corners."""
    return max(1, GRAM_CHUNK_BYTES // (8 * (10 * K) ** 2))


def _gram_blocks(make_rows: Callable[[slice], NDArray], G: int, group: NDArray, pair: NDArray,
                 out: NDArray[np.float64]) -> None:
    """Add to ``out`` (n_pairs, 10, 10) Σ_g of the 10×10 blocks (a, b) of R_gᵀR_g, summed
    per pair id (in place: the normal matrix's blocks are held once).

    ``make_rows(part)`` (m, r, K, 10): the r rows of each group g in the slice ``part`` of
    range(G) on the unknowns of its K corners; group (G,): a sorted id of the set of
    corners g's rows live on (the sample's tet) — groups with the same id are summed
    first; pair (ids, K·K): pair id of corner pair (a, b) at a·K + b per group id.  The
    products run in ``out``'s precision (:func:`matrix_dtype`: in single precision the
    Gram blocks are as close to the exact ones as their rounding to it).  Chunks are
    formed on a few threads and added in their order
    (:func:`core.threads.over_chunks_in_order`), so the sum is a sequential run's."""
    from .threads import over_chunks_in_order

    flat = out.reshape(len(out), 100)
    dtype = out.dtype

    def job(part: slice) -> tuple[NDArray, NDArray]:
        rows = make_rows(part)
        m, r, K, _ = rows.shape
        R = rows.reshape(m, r, K * 10).astype(dtype, copy=False)
        gram = np.matmul(np.ascontiguousarray(np.swapaxes(R, 1, 2)), R).reshape(m, -1)  # (m, 100K²)
        g = group[part]
        start = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
        u = len(start)
        seg = sp.csr_matrix((np.ones(m, dtype), np.arange(m), np.r_[start, m]), shape=(u, m))
        gram = seg @ gram  # one Gram per group id
        gram = gram.reshape(u, K, 10, K, 10).transpose(0, 1, 3, 2, 4).reshape(u * K * K, 100)
        ids, inverse = np.unique(pair[g[start]].ravel(), return_inverse=True)
        S = sp.csr_matrix((np.ones(u * K * K, dtype), (inverse, np.arange(u * K * K))), shape=(len(ids), u * K * K))
        return ids, S @ gram

    def consume(result: tuple[NDArray, NDArray]) -> None:
        ids, blocks = result
        flat[ids] += blocks

    over_chunks_in_order(G, _chunk(int(round(np.sqrt(pair.shape[1])))), job, consume)


def _normal_equations(v: NDArray, t: NDArray, h: NDArray, s: _Samples, dist: NDArray,
                      near: NDArray, params: FitParams, rows: tuple | None = None, dtype: type = np.float64,
                      edges: NDArray | None = None) -> tuple[sp.bsr_matrix, NDArray[np.float64]]:
    """N = AᵀA and r = Aᵀb of the fit's weighted rows A (module doc), assembled without A.

    Each sample's rows R_s (its value row and, for every k-th sample, its 3 gradient rows,
    on the 40 unknowns of its tet's corners) add the blocks (a, b) of R_sᵀR_s to the pair
    (corner a, corner b); each edge's smoothness rows likewise on its 2 vertices; the
    distance rows only touch the diagonal entry (9, 9).  N is block sparse (10×10 blocks,
    every diagonal block present, indices sorted), one block per ordered vertex pair,
    held in ``dtype`` and its Gram products formed in it (:func:`matrix_dtype`); r in
    float64.
    ``rows``: :func:`_sample_rows` of these samples when already computed; ``edges``:
    :func:`tet_edges` of ``t`` when already computed."""
    n = len(v)
    P = len(s.points)
    corners, value, grad = rows if rows is not None else _sample_rows(v, t, h, s)
    wv, wg = np.sqrt(params.value_weight), np.sqrt(params.gradient_weight)
    k = max(1, int(round(1.0 / params.gradient_fraction)))
    if k > 1:
        wg = wg * np.sqrt(k)
    # samples in tet order: rows of one tet are summed before they are spread over pairs
    order = np.argsort(s.tet, kind="stable")
    tet_ids, sample_tet = np.unique(s.tet[order], return_inverse=True)
    smooth = params.smoothness_weight + params.continuity_weight > 0
    if not smooth:
        edges = np.zeros((0, 2), dtype=np.int64)
    elif edges is None:
        edges = tet_edges(t)
    keys, pair, epair = _vertex_pairs(t, tet_ids, edges, n)
    # every page of the matrix touched here, before the threads start: the first write to
    # a fresh page faults, and faults taken on the consuming thread while the workers map
    # and unmap their chunks' memory wait on each other (3x the ordered sums' time)
    blocks = np.empty((len(keys), 10, 10), dtype=dtype)
    blocks.fill(0)
    if k > 1:
        _gram_blocks(lambda part: wv * value[order[part]][:, None], P, sample_tet, pair, blocks)
        sub = np.arange(0, P, k)
        sub_order = sub[np.argsort(s.tet[sub], kind="stable")]
        sub_tet = np.searchsorted(tet_ids, s.tet[sub_order])
        _gram_blocks(lambda part: wg * grad[sub_order[part]], len(sub), sub_tet, pair, blocks)
    else:

        def value_and_gradient_rows(part: slice) -> NDArray:
            chunk = order[part]
            rows = np.empty((len(chunk), 4, 4, 10))
            rows[:, 0] = wv * value[chunk]
            rows[:, 1:] = wg * grad[chunk]
            return rows

        _gram_blocks(value_and_gradient_rows, P, sample_tet, pair, blocks)
    # r = Aᵀb: the gradient rows ∇C(p_s) = n_s
    gsum = np.einsum("sdkc,sd->skc", grad[::k], (wg * wg) * s.normals[::k])  # (Pg,4,10)
    r = _block_accumulate(corners[::k].ravel(), gsum.reshape(-1, 10), n).ravel()
    on = np.flatnonzero(keys // n == keys % n)  # the diagonal blocks, in vertex order
    _add_edge_blocks(v, t, h, params, edges, epair, on, blocks)
    if params.distance_weight > 0:
        ramp = np.clip(near / (params.far_distance * h), 0.0, 1.0) ** 2
        wd = np.sqrt(params.distance_weight) * ramp
        blocks[on, 9, 9] += wd**2
        r[9::10] += wd * wd * dist / h
    indptr = np.concatenate([[0], np.cumsum(np.bincount(keys // n, minlength=n))])
    N = sp.bsr_matrix((blocks, (keys % n).astype(np.int32), indptr), shape=(10 * n, 10 * n))
    return N, r


def _add_edge_blocks(v: NDArray, t: NDArray, h: NDArray, params: FitParams, edges: NDArray, epair: NDArray,
                     on: NDArray, blocks: NDArray[np.float64]) -> None:
    """Add the Gram blocks of every edge's smoothness rows (:func:`_smoothness_rows`) to
    ``blocks``: the value and gradient rows by three 10×10 products per edge (the blocks
    (i, i), (i, j), (j, j); (j, i) is (i, j)ᵀ), the Hessian rows (one coefficient each)
    on the diagonals of the 10×10 blocks a..f.  Each edge is
    its own pair (i, j) and (j, i) — added without a search — and its two diagonal
    blocks are summed per vertex (``on``: the positions of the diagonal blocks); the
    products in ``blocks``' precision (:func:`_gram_blocks`)."""
    from .threads import over_chunks_in_order

    n = len(v)
    flat = blocks.reshape(len(blocks), 100)
    diagonal = np.zeros((n, 100), dtype=blocks.dtype)
    i6 = np.arange(6)

    def job(part: slice) -> tuple[NDArray, NDArray]:
        e = edges[part]
        m = len(e)
        _, vg, hess = _smoothness_rows(v, t, h, params, e)
        R = vg.astype(blocks.dtype)
        side = [np.ascontiguousarray(R[:, :, 0]), np.ascontiguousarray(R[:, :, 1])]  # (m,4,10) each
        side_t = [np.ascontiguousarray(np.swapaxes(x, 1, 2)) for x in side]
        # blocks (0,0), (0,1), (1,1); (1,0) is (0,1)ᵀ
        gram = {(a, b): np.matmul(side_t[a], side[b]) for a, b in ((0, 0), (0, 1), (1, 1))}
        for (a, b), g in gram.items():  # the Hessian rows: entry (i, i), i < 6
            g[:, i6, i6] += hess[:, :, a] * hess[:, :, b]
        # the two diagonal blocks, summed per vertex of the chunk
        ends, inverse = np.unique(e.ravel(), return_inverse=True)
        inverse = inverse.reshape(m, 2)
        on_ends = (_block_accumulate(inverse[:, 0], gram[0, 0].reshape(m, 100), len(ends))
                   + _block_accumulate(inverse[:, 1], gram[1, 1].reshape(m, 100), len(ends)))
        # blocks (i, j) and (j, i) of an edge belong to it alone: each gets one addition,
        # whichever thread makes it, so it is made here, in parallel
        flat[epair[part, 1]] += gram[0, 1].reshape(m, 100)
        flat[epair[part, 2]] += np.swapaxes(gram[0, 1], 1, 2).reshape(m, 100)
        return ends, on_ends

    def consume(result: tuple[NDArray, NDArray]) -> None:
        ends, on_ends = result
        diagonal[ends] += on_ends

    # in the chunks' order (core.threads.over_chunks_in_order): the sums of one thread
    over_chunks_in_order(len(edges), _chunk(2), job, consume)
    flat[on] += diagonal


def _diagonal_positions(N: sp.bsr_matrix) -> NDArray[np.int64]:
    """Indices into ``N.data`` of the diagonal 10×10 blocks, in vertex order (N from
    :func:`_normal_equations`: every block row holds its diagonal block)."""
    n = N.shape[0] // 10
    return np.flatnonzero(N.indices == np.repeat(np.arange(n), np.diff(N.indptr)))


#: Tolerances from this one up are solved with single-precision matrix products.
SINGLE_PRECISION_TOLERANCE = 1e-5


def matrix_dtype(params: FitParams) -> type:
    """The precision the normal matrix is held and multiplied in: single where the
    solve's tolerance allows (half the memory and memory traffic of the matrix, which
    bound the assembly's and the products' speed; the rounding, about 1e-7 relative per
    block, is then far below the tolerance), else double."""
    return np.float32 if params.tolerance >= SINGLE_PRECISION_TOLERANCE else np.float64


def _ridge_operator(N: sp.bsr_matrix, ridge: float) -> tuple[sp.bsr_matrix, NDArray[np.float64]]:
    """The operator N + ridge I of the conjugate gradients (:func:`_conjugate_gradients`)
    for min |A c − b|² + ridge |c − c⁰|², from N = AᵀA (:func:`_normal_equations`, modified
    in place: the ridge is added), and its diagonal 10×10 blocks in float64 (the ridge
    added there in float64 too, whatever the matrix's precision)."""
    on = _diagonal_positions(N)
    diagonal = N.data[on].astype(np.float64) + ridge * np.eye(10)
    N.data[on] += (ridge * np.eye(10)).astype(N.dtype)
    return N, diagonal


def _conjugate_gradients(N: sp.bsr_matrix, diagonal: NDArray, rhs: NDArray, x0: NDArray, params: FitParams,
                         progress: Progress | None = None, extra: sp.spmatrix | None = None,
                         extra_diagonal: NDArray | None = None, reduction: float = 0.0):
    """Solve (N + extra) c = rhs by conjugate gradients from x0, preconditioned by the
    inverses of the diagonal 10×10 blocks of N + extra (block Jacobi; ``diagonal`` and
    ``extra_diagonal`` (n,10,10) are those of N and of ``extra``), until the residual is
    ``params.tolerance`` × |rhs| — or ``reduction`` × the starting residual, for a
    correction of a solution x0 — or ``params.max_iterations``; (c (n,10), iterations,
    relative residual)."""
    n = N.shape[0] // 10
    if extra_diagonal is not None:
        diagonal = diagonal + extra_diagonal
    inv = spd.inverse(diagonal)
    P = sp.bsr_matrix((inv, np.arange(n, dtype=np.int32), np.arange(n + 1, dtype=np.int32)), shape=N.shape)
    with _RowParts(N) as product:

        def prec(r):
            return P @ r

        def op(x):
            y = product(x.astype(N.dtype)).astype(np.float64)
            return y if extra is None else y + extra @ x

        return _cg_iterations(op, prec, rhs, x0, params, progress, reduction)


class _RowParts:
    """N @ x on :func:`core.threads.worker_count` threads: N (block sparse) split into
    consecutive block rows of about equal numbers of blocks, each part's product on its
    own thread (scipy's sparse products release the GIL; the product is bound by memory
    traffic, which one core does not saturate).  A context manager holding the threads."""

    def __init__(self, N: sp.bsr_matrix):
        from .threads import worker_count

        R, C = N.blocksize
        rows = len(N.indptr) - 1
        k = max(1, min(worker_count(), rows))
        cuts = np.searchsorted(N.indptr, np.linspace(0, N.indptr[-1], k + 1)[1:-1])
        cuts = np.unique(np.r_[0, cuts, rows])
        ip = N.indptr
        self.parts = [
            sp.bsr_matrix((N.data[ip[a] : ip[b]], N.indices[ip[a] : ip[b]], ip[a : b + 1] - ip[a]),
                          shape=(R * (b - a), N.shape[1]), blocksize=(R, C))
            for a, b in zip(cuts[:-1], cuts[1:])
        ]
        self.pool = None

    def __enter__(self):
        from concurrent.futures import ThreadPoolExecutor

        if len(self.parts) > 1:
            self.pool = ThreadPoolExecutor(len(self.parts))
        return self

    def __exit__(self, *exc):
        if self.pool is not None:
            self.pool.shutdown()

    def __call__(self, x: NDArray) -> NDArray:
        if self.pool is None:
            return self.parts[0] @ x
        return np.concatenate(list(self.pool.map(lambda part: part @ x, self.parts)))


def _dot(a: NDArray, b: NDArray) -> float:
    """a·b of two long vectors on the calling thread (numpy's own loop, not BLAS: a
    multi-threaded BLAS wakes its threads for every product of the iterations, and on a
    machine whose cores the row products already use they spin in the kernel for more
    time than the products take; the sum is also the same whatever the BLAS's threads)."""
    return float(np.einsum("i,i->", a, b))


def _cg_iterations(op, prec, rhs: NDArray, x0: NDArray, params: FitParams, progress: Progress | None,
                   reduction: float):
    """Preconditioned conjugate gradients for op(x) = rhs from x0 (:func:`_conjugate_gradients`)."""
    n = len(rhs) // 10
    x = x0.ravel().copy()
    r = rhs - op(x)
    norm0 = math.sqrt(_dot(rhs, rhs)) or 1.0
    rr = math.sqrt(_dot(r, r))
    stop = max(params.tolerance * norm0, reduction * rr)
    if rr <= stop:
        return x.reshape(n, 10), 0, rr / norm0
    z = prec(r)
    pdir = z.copy()
    rz = _dot(r, z)
    it = 0
    for it in range(1, params.max_iterations + 1):
        Ap = op(pdir)
        alpha = rz / _dot(pdir, Ap)
        x += alpha * pdir
        r -= alpha * Ap
        rr = math.sqrt(_dot(r, r))
        if rr <= stop:
            break
        z = prec(r)
        rz_new = _dot(r, z)
        pdir = z + (rz_new / rz) * pdir
        rz = rz_new
        if progress is not None and it % 20 == 0:
            progress("fit", min(1.0, it / params.max_iterations))
    return x.reshape(n, 10), it, rr / norm0


def _smoothness_matrix(v: NDArray, t: NDArray, h: NDArray, edges: NDArray, weight: float
                       ) -> tuple[sp.csr_matrix, NDArray[np.float64]]:
    """BᵀB of the smoothness rows (:func:`_smoothness_rows`, weight ``weight``) of the
    edges ``edges`` (E,2) only, and its diagonal 10×10 blocks (n,10,10)."""
    from dataclasses import replace

    n = len(v)
    _, vg, hess = _smoothness_rows(v, t, h, replace(FitParams(), smoothness_weight=weight, continuity_weight=0.0), edges)
    E = len(edges)
    rows = _edge_rows(vg, hess)
    R = rows.reshape(E * 10, 20)
    cols = np.repeat(10 * edges[:, None, :, None] + np.arange(10), 10, axis=1).reshape(E * 10, 20)
    B = sp.csr_matrix((R.ravel(), cols.ravel(), np.arange(0, R.size + 1, 20)), shape=(E * 10, 10 * n))
    gram = np.einsum("eris,erjt->eisjt", rows, rows)  # (E,2,10,2,10)
    diagonal = np.zeros((n, 10, 10))
    np.add.at(diagonal, edges[:, 0], gram[:, 0, :, 0, :])
    np.add.at(diagonal, edges[:, 1], gram[:, 1, :, 1, :])
    return (B.T @ B).tocsr(), diagonal


def fit_global(
    vertices: ArrayLike, tets: ArrayLike, samples: Samples,
    params: FitParams | None = None, progress: Progress | None = None,
) -> NDArray[np.float64]:
    """Quadrics (N,4,4) from the sparse least-squares fit of the blended field (module doc)."""
    params = params or FitParams()
    v, t, p, nrm = _mesh_and_samples(vertices, tets, samples)
    return _fit_once(v, t, p, nrm, params, "global", progress)[0]


@dataclass
class _System:
    """What a global fit keeps for refits on the same mesh: the scales, the mesh's edges,
    the located samples and their rows, the tangent-plane distances at the vertices,
    the normal matrix with the ridge (as the products use it) and its diagonal blocks,
    its right-hand side and the solution."""

    h: NDArray[np.float64]
    edges: NDArray[np.int64]
    samples: _Samples
    rows: tuple
    dist: NDArray[np.float64]
    N: sp.bsr_matrix
    diagonal: NDArray[np.float64]
    rhs: NDArray[np.float64]
    c: NDArray[np.float64]


def _fit_once(v, t, p, nrm, params: FitParams, method: str, progress: Progress | None = None,
              edges: NDArray | None = None, tet_of_sample: NDArray | None = None):
    """One fit on a fixed mesh; returns (quadrics, info incl. residual and stage seconds,
    per-tet residual rms |C|/h + rms normal error, the :class:`_System` of a global fit
    or None).  ``edges``: :func:`tet_edges` of ``t``, ``tet_of_sample``: each sample's
    tet (−1: none), when already computed."""
    clock = time.perf_counter
    t0 = clock()
    edges = tet_edges(t) if edges is None else edges
    h = vertex_scales(v, edges, len(v))
    s = _locate(v, t, p, nrm, tet_of_sample)
    if len(s.points) == 0:
        raise BuildError("no surface sample lies inside the band of tetrahedra")
    c0, dist, near = _plane_prior(v, h, p, nrm, params.distance_neighbours, 0.5 * params.far_distance)
    rows = _sample_rows(v, t, h, s)
    t1 = clock()
    info: dict[str, float] = {"seconds_locate": t1 - t0}
    system = None
    if method == "local":
        c = _local_coefficients(v, t, h, s, c0, params)
        info["seconds_local"] = clock() - t1
    else:
        N, r = _normal_equations(v, t, h, s, dist, near, params, rows, matrix_dtype(params), edges)
        t3 = clock()
        ridge = max(params.ridge, 1e-14)
        N, diagonal = _ridge_operator(N, ridge)
        rhs = r + ridge * c0.ravel()  # (N + ridge I) c = r + ridge c⁰
        # from the prior: as few iterations as from the per-vertex fits, without their solve
        c, it, rel = _conjugate_gradients(N, diagonal, rhs, c0, params, progress)
        info.update(iterations=it, relative_residual=rel, seconds_rows=t3 - t1, seconds_solve=clock() - t3)
        system = _System(h, edges, s, rows, dist, N, diagonal, rhs, c)
    Q, per_tet = _evaluate(v, t, h, s, rows, c, info)
    return Q, info, per_tet, system


def _evaluate(v, t, h, s: _Samples, rows, c, info: dict) -> tuple[NDArray, NDArray]:
    """Quadrics of the coefficients c and the residual at the samples (into ``info``),
    per-tet residual rms |C|/h + rms normal error."""
    t4 = time.perf_counter()
    Q = to_quadrics(c, v, h)
    # C and ∇C at the samples from their rows: value rows give C/h_s, gradient rows ∇C
    corners, value, grad = rows
    cs = c[corners]  # (P,4,10)
    hv = h[corners].mean(axis=1)
    val = hv * np.einsum("skc,skc->s", value, cs)
    g = np.einsum("sdkc,skc->sd", grad, cs)
    gn = np.linalg.norm(g, axis=1)
    nerr = np.linalg.norm(g / np.maximum(gn[:, None], 1e-300) - s.normals, axis=1)
    cnt = np.maximum(np.bincount(s.tet, minlength=len(t)), 1)
    per_tet = np.sqrt(np.bincount(s.tet, (val / hv) ** 2, minlength=len(t)) / cnt) + np.sqrt(
        np.bincount(s.tet, nerr**2, minlength=len(t)) / cnt
    )
    info.update(_residual_stats(val, nerr, gn, float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))), s.outside))
    info["seconds_residual"] = time.perf_counter() - t4
    return Q, per_tet


#: A repair's correction is solved until its residual is this share of its first one
#: (the new rows change the field only around the repaired tets).
REPAIR_REDUCTION = 0.01
#: Each repair round that still finds an unsupported piece adds the smoothness rows
#: again at this many times the last round's weight: a piece the samples around it hold
#: against weak rows (the pinched-off tip of a noisy sharp wedge) goes within a few
#: rounds, while a piece that weak rows remove costs only those.
REPAIR_GROWTH = 4.0


def _repair(v, t, system: _System, params: FitParams, info: dict):
    """Regularise the field where its zero set has pieces that no group of samples
    supports (core.support): smoothness rows on the edges among the corners of the tets
    those pieces cross and their neighbours (one ring), where the data leave the field
    free to change sign, then conjugate gradients again from the last solution; up to
    ``repair_rounds`` times, round k adding rows of weight ``repair_weight`` ·
    REPAIR_GROWTH^k around the pieces still there.  Returns (quadrics, per-tet residual)
    or None when nothing was unsupported."""
    from .support import sample_groups, unsupported_tets

    h, s, edges = system.h, system.samples, system.edges
    from functools import cache

    groups = cache(lambda: sample_groups(s.points))  # only where the zero set is in pieces
    n = len(v)
    smoothed = np.zeros(len(edges), dtype=bool)
    extra, extra_diagonal = None, np.zeros((n, 10, 10))
    rounds = comps = 0
    weight = float(params.repair_weight)
    for _ in range(params.repair_rounds):
        bad, comps = unsupported_tets(TetraQuad(v, t, to_quadrics(system.c, v, h)), s.tet, groups)
        if not bad.any():
            break
        near = np.zeros(n, dtype=bool)
        near[t[bad]] = True
        near[t[near[t].any(axis=1)]] = True  # and the tets touching them
        region = near[edges].all(axis=1)
        smoothed |= region
        B, diagonal = _smoothness_matrix(v, t, h, edges[region], weight)
        extra = B if extra is None else extra + B
        extra_diagonal += diagonal
        system.c, it, rel = _conjugate_gradients(system.N, system.diagonal, system.rhs, system.c, params, extra=extra,
                                                 extra_diagonal=extra_diagonal, reduction=REPAIR_REDUCTION)
        info["iterations"] = info.get("iterations", 0) + it
        info["relative_residual"] = rel
        rounds += 1
        weight *= REPAIR_GROWTH
    else:
        comps = unsupported_tets(TetraQuad(v, t, to_quadrics(system.c, v, h)), s.tet, groups)[1]
    info.update(repair_rounds=rounds, repaired_edges=int(smoothed.sum()), zero_set_components=comps)
    if rounds == 0:
        return None
    return _evaluate(v, t, h, s, system.rows, system.c, info)


def _residual_stats(val, nerr, gn, diag: float, outside: int) -> dict[str, float]:
    """Residual statistics of values ``val`` (÷ ``diag``, the mesh's bounding-box diagonal),
    normal errors ``nerr`` and gradient norms ``gn``; ``opposed_normals`` is the share of
    samples whose fitted gradient points against their normal."""
    if len(val) == 0:
        nan = float("nan")
        return {"rms_value": nan, "max_value": nan, "rms_value_rel": nan, "rms_normal_error": nan,
                "opposed_normals": nan, "mean_gradient_norm": nan, "outside_samples": int(outside)}
    rms = float(np.sqrt(np.mean(val**2)))
    return {
        "rms_value": rms,
        "max_value": float(np.abs(val).max()),
        "rms_value_rel": rms / diag,
        "rms_normal_error": float(np.sqrt(np.mean(nerr**2))),
        "opposed_normals": float(np.mean(nerr > np.sqrt(2.0))),  # |∇C/|∇C| − n| > √2: ∇C · n < 0
        "mean_gradient_norm": float(gn.mean()),
        "outside_samples": int(outside),
    }


# ---------------------------------------------------------------------------------------
# residual and the full fit with refinement


def fit_residual(tq: TetraQuad, points: ArrayLike, normals: ArrayLike) -> dict[str, float]:
    """How well C fits oriented samples: rms/max |C| (input units and ÷ diagonal), rms of
    |∇C/|∇C| − n|, mean |∇C| (≈ 1 for a signed-distance-like field), samples outside."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    ids = tq.locate(p)
    ok = ids >= 0
    val = tq.field(p[ok], ids[ok])
    g = tq.gradient(p[ok], ids[ok])
    gn = np.linalg.norm(g, axis=1)
    nerr = np.linalg.norm(g / np.maximum(gn[:, None], 1e-300) - n[ok], axis=1)
    lo, hi = tq.bounds()
    return _residual_stats(val, nerr, gn, float(np.linalg.norm(hi - lo)), int((~ok).sum()))


def noise_weights(params: FitParams, noise: float, h: float) -> FitParams:
    """The weights for samples with noise σ = ``noise`` on tets of edge ``h``: with
    ρ = σ / (noise_tolerance · h) the gradient weight times 1 + ρ² and the smoothness
    weight plus noise_smoothing · ρ² (:class:`FitParams`).  A value row C(p_s) = 0 of a
    sample displaced by noise has a residual of variance σ² + (noise_tolerance · h)²,
    so weighted by its inverse variance it counts 1 / (1 + ρ²) against the gradient
    rows; the smoothness rows make neighbouring quadrics agree where the noisy values
    alone would let them follow the noise."""
    from dataclasses import replace

    if not (noise > 0 and h > 0):
        return params
    rho2 = (float(noise) / (params.noise_tolerance * float(h))) ** 2
    return replace(params, gradient_weight=params.gradient_weight * (1.0 + rho2),
                   smoothness_weight=params.smoothness_weight + params.noise_smoothing * rho2)


def fit(
    vertices: ArrayLike, tets: ArrayLike, samples: Samples,
    params: FitParams | None = None, progress: Progress | None = None, max_tets: int | None = None,
    noise: float = 0.0,
) -> FitResult:
    """Bisect the tets sharp creases of the samples run through (``params.crease_*``,
    ``core.tetrahedralize.refine_creases``), fit quadrics with ``params.method``, then
    refine the worst tets and refit ``params.refinement_steps`` times
    (``core.tetrahedralize.refine_tets``); the refinements stop before the mesh would
    exceed ``max_tets`` (the build's budget).
    ``noise``: the samples' measured noise σ (their units); the weights follow it
    (:func:`noise_weights`, on the band's median edge)."""
    params = params or FitParams()
    params.validate()
    v, t, p, nrm = _mesh_and_samples(vertices, tets, samples)
    edges = tet_edges(t)  # of the mesh of each round, formed once for all of its stages
    h0 = float(np.median(vertex_scales(v, edges, len(v)))) if len(t) else 0.0
    params = noise_weights(params, noise, h0)
    history: list[dict[str, float]] = []
    timings: dict[str, float] = {"creases": 0.0, "fit": 0.0, "repair": 0.0, "refine": 0.0}
    tet_of_sample, creased = None, []
    if params.crease_levels > 0 and len(t):
        t0 = time.perf_counter()
        tet_of_sample = TetraQuad(v, t, np.zeros((len(v), 4, 4))).locate(p)
        v, t, tet_of_sample, creased = refine_creases(v, t, p, nrm, tet_of_sample, params.crease_angle,
                                                      params.crease_levels,
                                                      int(len(v) * (1.0 + params.crease_budget)), max_tets)
        if creased:
            edges = tet_edges(t)
        timings["creases"] = time.perf_counter() - t0
    for step in range(params.refinement_steps + 1):
        t0 = time.perf_counter()
        Q, info, per_tet, system = _fit_once(v, t, p, nrm, params, params.method,
                                             None if progress is None else
                                             (lambda st, f, k=step: progress("fit", (k + f) / (params.refinement_steps + 1))),
                                             edges, tet_of_sample if step == 0 else None)
        timings["fit"] += time.perf_counter() - t0
        if system is not None and params.repair_rounds > 0:
            t0 = time.perf_counter()
            repaired = _repair(v, t, system, params, info)
            if repaired is not None:
                Q, per_tet = repaired
            timings["repair"] += time.perf_counter() - t0
        del system
        res = {k: float(x) for k, x in info.items()}
        res.update(tets=int(len(t)), vertices=int(len(v)), step=step, noise=float(noise),
                   gradient_weight=params.gradient_weight, smoothness_weight=params.smoothness_weight,
                   crease_tets=float(sum(creased)) if step == 0 else 0.0)
        history.append(res)
        if progress is not None:
            progress("fit", (step + 1) / (params.refinement_steps + 1))
        if step == params.refinement_steps:
            break
        bad = np.flatnonzero(per_tet > params.refine_threshold)
        if len(bad) == 0:
            break
        budget = int(params.refine_fraction * len(t))
        bad = bad[np.argsort(per_tet[bad])[::-1][: max(1, budget)]]
        marked = np.zeros(len(t), dtype=bool)
        marked[bad] = True
        t0 = time.perf_counter()
        v2, t2, _parent = refine_tets(v, t, marked)
        timings["refine"] += time.perf_counter() - t0
        if max_tets is not None and len(t2) > max_tets:
            break
        v, t = v2, t2  # refine_tets keeps the tets positively oriented
        edges = tet_edges(t)
    return FitResult(v, t, Q, history[-1], history, timings)
