"""Least-squares quadrics for a band tetrahedral mesh (brief §5, the seed's chapter 4).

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
  C_i − C_j, scaled by the edge length (neighbouring quadrics describe the same field)
* distance rows   C(v_i) = d_i, where d_i is the signed distance of v_i to the tangent planes
  of its nearest samples, weighted by how far v_i is from the data (kills spurious sheets
  in the band's empty parts)
* ridge           c_i ≈ c_i⁰, the quadric of that tangent plane (fixes the null space of
  vertices that see few samples)

``fit_local`` solves one 10×10 system per vertex (samples of the vertex star weighted by
λ_i, batched); ``fit_global`` solves the coupled sparse system of the blended field by
block-Jacobi preconditioned conjugate gradients on the normal equations, started from
the local fit.  ``fit`` adds adaptive refinement: tetrahedra whose residual stays high
are split with ``core.tetrahedralize.refine_tets`` and the quadrics refitted.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from . import quadric as _q
from .errors import BuildError
from .tetraquad import TetraQuad, orient_tets

Progress = Callable[[str, float], None]

#: The 6 edges of a tetrahedron as pairs of local corner indices.
TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)


@dataclass
class FitParams:
    """Weights and switches of the quadric fit (all weights are dimensionless).

    method:             'local' (per-vertex fits) or 'global' (sparse fit of the blended field).
    value_weight:       weight of the rows C(p_s)/h = 0.
    gradient_weight:    weight of the rows ∇C(p_s) = n_s.
    smoothness_weight:  weight of the per-edge rows making neighbouring quadrics agree
                        (value, gradient, Hessian at the edge midpoint); global fit only.
    distance_weight:    weight of the rows C(v_i) = signed distance to the nearest tangent
                        planes, for vertices ≥ ``far_distance`` edge lengths from the data
                        (ramped quadratically below that); 0 turns them off.
    far_distance:       distance (in local edge lengths) from which a vertex counts as far.
    ridge:              weight pulling each quadric towards its tangent-plane prior; keeps
                        vertices with few samples determined.
    distance_neighbours: nearest samples averaged for the distance estimate.
    refinement_steps:   rounds of adaptive refinement (0 = none).
    refine_fraction:    at most this share of the tets (the worst) is split per round.
    refine_threshold:   tets whose residual (rms |C|/h + rms normal error) is below this are
                        never split.
    max_iterations:     conjugate-gradient iterations of the global fit.
    tolerance:          relative residual at which conjugate gradients stop.
    max_tets:           refinement stops before the mesh would exceed this many tets.
    """

    method: str = "global"
    value_weight: float = 1.0
    gradient_weight: float = 0.1
    smoothness_weight: float = 0.01
    distance_weight: float = 0.1
    far_distance: float = 1.5
    ridge: float = 1e-6
    distance_neighbours: int = 4
    refinement_steps: int = 0
    refine_fraction: float = 0.1
    refine_threshold: float = 0.02
    max_iterations: int = 300
    tolerance: float = 1e-8
    max_tets: int = 2_000_000

    def validate(self) -> None:
        if self.method not in ("local", "global"):
            raise BuildError(f"fit method must be 'local' or 'global', got {self.method!r}")
        for name in ("value_weight", "gradient_weight", "smoothness_weight", "distance_weight", "ridge"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise BuildError(f"{name} must be a finite number ≥ 0, got {v!r}")
        if self.value_weight + self.gradient_weight <= 0:
            raise BuildError("value_weight and gradient_weight cannot both be 0")
        if not 0 < self.refine_fraction <= 1:
            raise BuildError(f"refine_fraction must be in (0, 1], got {self.refine_fraction!r}")
        if self.refinement_steps < 0:
            raise BuildError(f"refinement_steps must be ≥ 0, got {self.refinement_steps!r}")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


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
    one = np.ones_like(x)
    return np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z, one], axis=-1)


def basis_gradient(u: NDArray) -> NDArray[np.float64]:
    """∂ψ/∂u (..., 3, 10)."""
    x, y, z = u[..., 0], u[..., 1], u[..., 2]
    zero = np.zeros_like(x)
    two = np.full_like(x, 2.0)
    gx = [2 * x, zero, zero, 2 * y, 2 * z, zero, two, zero, zero, zero]
    gy = [zero, 2 * y, zero, 2 * x, zero, 2 * z, zero, two, zero, zero]
    gz = [zero, zero, 2 * z, zero, 2 * x, 2 * y, zero, zero, two, zero]
    return np.stack([np.stack(gx, -1), np.stack(gy, -1), np.stack(gz, -1)], axis=-2)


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
    e = tets[:, TET_EDGES].reshape(-1, 2)
    e = np.sort(e, axis=1)
    return np.unique(e, axis=0)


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


def _locate(vertices: NDArray, tets: NDArray, points: NDArray, normals: NDArray) -> _Samples:
    """Find each sample's tet (samples outside the band are dropped and counted)."""
    tq = TetraQuad(vertices, tets, np.zeros((len(vertices), 4, 4)))
    ids = tq.locate(points)
    ok = ids >= 0
    ids = ids[ok]
    lam = np.clip(tq.barycentric(points[ok], ids), 0.0, 1.0)
    lam /= lam.sum(axis=1, keepdims=True)
    dlam = tq.barycentric_gradients()[ids]
    return _Samples(points[ok], normals[ok], ids, lam, dlam, int((~ok).sum()))


def _plane_prior(
    vertices: NDArray, h: NDArray, points: NDArray, normals: NDArray, k: int
) -> tuple[NDArray, NDArray, NDArray]:
    """Tangent-plane prior per vertex: (c⁰ (N,10), signed distance d (N,), distance to data (N,)).

    d_i = Σ_k w_k n_k·(v_i − p_k) over the k nearest samples (w ∝ 1/(r_k² + h_i²)); c⁰ is
    the plane C = n̄·(p − v_i) + d_i in the local frame (linear coefficients n̄/2, j = d_i/h_i).
    """
    tree = cKDTree(points)
    k = max(1, min(int(k), len(points)))
    r, idx = tree.query(vertices, k=k)
    r = r.reshape(len(vertices), k)
    idx = idx.reshape(len(vertices), k)
    w = 1.0 / (r * r + (h[:, None] ** 2))
    w /= w.sum(axis=1, keepdims=True)
    nk = normals[idx]
    dist = np.einsum("nk,nkd,nkd->n", w, nk, vertices[:, None, :] - points[idx])
    nbar = np.einsum("nk,nkd->nd", w, nk)
    nbar /= np.maximum(np.linalg.norm(nbar, axis=1, keepdims=True), 1e-12)
    c0 = np.zeros((len(vertices), 10))
    c0[:, 6:9] = 0.5 * nbar
    c0[:, 9] = dist / h
    return c0, dist, r[:, 0]


def _check_inputs(vertices: ArrayLike, tets: ArrayLike, points: ArrayLike, normals: ArrayLike):
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    t = np.ascontiguousarray(tets, dtype=np.int64)
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.ascontiguousarray(normals, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        raise BuildError("no surface samples to fit")
    if len(n) != len(p):
        raise BuildError(f"{len(n)} normals for {len(p)} samples")
    if not (np.isfinite(p).all() and np.isfinite(n).all()):
        raise BuildError("samples or normals contain NaN or infinite values")
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return v, orient_tets(v, t), p, n


# ---------------------------------------------------------------------------------------
# rows of the blended field at the samples


def _sample_rows(v: NDArray, t: NDArray, h: NDArray, s: _Samples):
    """Value rows (P,4,10) and gradient rows (P,3,4,10) in the local unknowns c_k.

    C(p) = Σ_k λ_k h_k ψ(u_k)·c_k,  ∇C(p) = Σ_k [λ_k ∂ψ(u_k) c_k + ∇λ_k h_k ψ(u_k)·c_k];
    value rows are divided by h_s, the mean scale of the sample's tet.
    """
    corners = t[s.tet]  # (P,4)
    hk = h[corners]  # (P,4)
    u = (s.points[:, None, :] - v[corners]) / hk[..., None]  # (P,4,3)
    psi = basis(u)  # (P,4,10)
    dpsi = basis_gradient(u)  # (P,4,3,10)
    hs = hk.mean(axis=1)
    value = (s.lam * hk / hs[:, None])[..., None] * psi
    grad = s.lam[:, None, :, None] * np.swapaxes(dpsi, 1, 2) + (
        s.dlam.transpose(0, 2, 1) * hk[:, None, :]
    )[..., None] * psi[:, None]
    return corners, value, grad


def _block_accumulate(index: NDArray, blocks: NDArray, n: int) -> NDArray:
    """Σ of blocks (K, ...) into n bins given by index (K,) (a sparse incidence product)."""
    shape = blocks.shape[1:]
    flat = blocks.reshape(len(blocks), -1)
    S = sp.csr_matrix((np.ones(len(index)), (index, np.arange(len(index)))), shape=(n, len(index)))
    return np.asarray(S @ flat).reshape((n,) + shape)


# ---------------------------------------------------------------------------------------
# local fit


def _local_coefficients(
    v: NDArray, t: NDArray, h: NDArray, s: _Samples, c0: NDArray, params: FitParams
) -> NDArray[np.float64]:
    """Per-vertex fits: minimise Σ_{s∈star(i)} λ_i(s) [w_v (ψ c_i)² + w_g |∂ψ c_i − n_s|²]
    + ridge |c_i − c⁰_i|² with ψ, ∂ψ in vertex i's frame; one batched 10×10 solve."""
    n = len(v)
    corners = t[s.tet].ravel()  # (4P,)
    lam = s.lam.ravel()
    pts = np.repeat(s.points, 4, axis=0)
    nrm = np.repeat(s.normals, 4, axis=0)
    hk = h[corners]
    u = (pts - v[corners]) / hk[:, None]
    psi = basis(u)
    dpsi = basis_gradient(u)  # (4P,3,10)
    A = params.value_weight * np.einsum("k,ki,kj->kij", lam, psi, psi)
    A += params.gradient_weight * np.einsum("k,kdi,kdj->kij", lam, dpsi, dpsi)
    b = params.gradient_weight * np.einsum("k,kdi,kd->ki", lam, dpsi, nrm)
    N = _block_accumulate(corners, A, n)
    r = _block_accumulate(corners, b, n)
    ridge = max(params.ridge, 1e-14)
    N[:, np.arange(10), np.arange(10)] += ridge
    r += ridge * c0
    return np.linalg.solve(N, r[..., None])[..., 0]


def fit_local(
    vertices: ArrayLike, tets: ArrayLike, points: ArrayLike, normals: ArrayLike, params: FitParams | None = None
) -> NDArray[np.float64]:
    """Quadrics (N,4,4) from independent per-vertex least-squares fits (see module doc)."""
    params = params or FitParams(method="local")
    v, t, p, nrm = _check_inputs(vertices, tets, points, normals)
    h = vertex_scales(v, tet_edges(t), len(v))
    s = _locate(v, t, p, nrm)
    c0, _, _ = _plane_prior(v, h, p, nrm, params.distance_neighbours)
    return to_quadrics(_local_coefficients(v, t, h, s, c0, params), v, h)


# ---------------------------------------------------------------------------------------
# global fit


def _global_system(v: NDArray, t: NDArray, h: NDArray, s: _Samples, c0: NDArray, dist: NDArray,
                   near: NDArray, params: FitParams):
    """Sparse weighted rows A (R × 10N), right-hand side b, and block-Jacobi blocks (N,10,10)."""
    n = len(v)
    P = len(s.points)
    corners, value, grad = _sample_rows(v, t, h, s)
    cols4 = (10 * corners[..., None] + np.arange(10)).reshape(P, 40)  # (P,40)
    wv, wg = np.sqrt(params.value_weight), np.sqrt(params.gradient_weight)
    data, rows, cols, rhs = [], [], [], []
    # value rows
    data.append((wv * value).reshape(P, 40).ravel())
    rows.append(np.repeat(np.arange(P), 40))
    cols.append(cols4.ravel())
    rhs.append(np.zeros(P))
    r0 = P
    # gradient rows
    data.append((wg * grad).reshape(P * 3, 40).ravel())
    rows.append(r0 + np.repeat(np.arange(3 * P), 40))
    cols.append(np.repeat(cols4, 3, axis=0).ravel())
    rhs.append((wg * s.normals).ravel())
    r0 += 3 * P
    # blocks for the preconditioner
    blocks = _block_accumulate(
        corners.ravel(),
        (params.value_weight * np.einsum("pki,pkj->pkij", value, value)
         + params.gradient_weight * np.einsum("pdki,pdkj->pkij", grad, grad)).reshape(-1, 10, 10),
        n,
    )
    # smoothness rows per edge: value, gradient, Hessian of C_i − C_j at the midpoint
    if params.smoothness_weight > 0:
        e = tet_edges(t)
        E = len(e)
        m = 0.5 * (v[e[:, 0]] + v[e[:, 1]])
        he = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
        seg = np.empty((E, 10, 2, 10))
        for side, sign in ((0, 1.0), (1, -1.0)):
            hi = h[e[:, side]]
            u = (m - v[e[:, side]]) / hi[:, None]
            seg[:, 0, side] = sign * (hi / he)[:, None] * basis(u)
            seg[:, 1:4, side] = sign * basis_gradient(u)
            seg[:, 4:, side] = sign * (he / hi)[:, None, None] * _HESSIAN
        ws = np.sqrt(params.smoothness_weight)
        ecols = (10 * e[:, None, :, None] + np.arange(10)).repeat(10, axis=1)  # (E,10,2,10)
        data.append((ws * seg).ravel())
        rows.append(r0 + np.repeat(np.arange(10 * E), 20))
        cols.append(ecols.ravel())
        rhs.append(np.zeros(10 * E))
        r0 += 10 * E
        diag = params.smoothness_weight * np.einsum("erki,erkj->ekij", seg, seg)  # (E,2,10,10)
        blocks += _block_accumulate(e.ravel(), diag.reshape(-1, 10, 10), n)
    # distance rows at vertices far from the data: C(v_i)/h_i = c_i[j] = d_i / h_i
    if params.distance_weight > 0:
        ramp = np.clip(near / (params.far_distance * h), 0.0, 1.0) ** 2
        wd = np.sqrt(params.distance_weight) * ramp
        data.append(wd)
        rows.append(r0 + np.arange(n))
        cols.append(10 * np.arange(n) + 9)
        rhs.append(wd * dist / h)
        r0 += n
        blocks[:, 9, 9] += wd**2
    A = sp.csr_matrix(
        (np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=(r0, 10 * n)
    )
    A.eliminate_zeros()
    b = np.concatenate(rhs)
    ridge = max(params.ridge, 1e-14)
    blocks[:, np.arange(10), np.arange(10)] += ridge
    return A, b, blocks, ridge


def _solve_global(A, b, blocks, ridge, c0, x0, params: FitParams, progress: Progress | None = None):
    """min |A c − b|² + ridge |c − c⁰|² by block-Jacobi preconditioned CG on the normal equations."""
    n = len(blocks)
    At = A.T.tocsr()
    inv = np.linalg.inv(blocks)
    rhs = At @ b + ridge * c0.ravel()

    def op(x):
        return At @ (A @ x) + ridge * x

    def prec(r):
        return np.einsum("nij,nj->ni", inv, r.reshape(n, 10)).ravel()

    x = x0.ravel().copy()
    r = rhs - op(x)
    z = prec(r)
    pdir = z.copy()
    rz = float(r @ z)
    norm0 = float(np.linalg.norm(rhs)) or 1.0
    it = 0
    for it in range(1, params.max_iterations + 1):
        Ap = op(pdir)
        alpha = rz / float(pdir @ Ap)
        x += alpha * pdir
        r -= alpha * Ap
        if np.linalg.norm(r) <= params.tolerance * norm0:
            break
        z = prec(r)
        rz_new = float(r @ z)
        pdir = z + (rz_new / rz) * pdir
        rz = rz_new
        if progress is not None and it % 20 == 0:
            progress("fit", min(1.0, it / params.max_iterations))
    return x.reshape(n, 10), it, float(np.linalg.norm(r) / norm0)


def fit_global(
    vertices: ArrayLike, tets: ArrayLike, points: ArrayLike, normals: ArrayLike,
    params: FitParams | None = None, progress: Progress | None = None,
) -> NDArray[np.float64]:
    """Quadrics (N,4,4) from the sparse least-squares fit of the blended field (module doc)."""
    params = params or FitParams()
    v, t, p, nrm = _check_inputs(vertices, tets, points, normals)
    return _fit_once(v, t, p, nrm, params, "global", progress)[0]


def _fit_once(v, t, p, nrm, params: FitParams, method: str, progress: Progress | None = None):
    """One fit on a fixed mesh; returns (quadrics, info, per-tet residual)."""
    h = vertex_scales(v, tet_edges(t), len(v))
    s = _locate(v, t, p, nrm)
    if len(s.points) == 0:
        raise BuildError("no surface sample lies inside the band of tetrahedra")
    c0, dist, near = _plane_prior(v, h, p, nrm, params.distance_neighbours)
    c = _local_coefficients(v, t, h, s, c0, params)
    info: dict[str, float] = {"outside_samples": s.outside}
    if method == "global":
        A, b, blocks, ridge = _global_system(v, t, h, s, c0, dist, near, params)
        c, it, rel = _solve_global(A, b, blocks, ridge, c0, c, params, progress)
        info.update(iterations=it, relative_residual=rel)
    Q = to_quadrics(c, v, h)
    # per-tet residual: rms of |C|/h plus rms normal error of the samples inside
    tq = TetraQuad(v, t, Q)
    val = tq.field(s.points, s.tet) / h[t[s.tet]].mean(axis=1)
    g = tq.gradient(s.points, s.tet)
    nerr = np.linalg.norm(g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300) - s.normals, axis=1)
    cnt = np.bincount(s.tet, minlength=len(t))
    per_tet = np.sqrt(np.bincount(s.tet, val**2, minlength=len(t)) / np.maximum(cnt, 1)) + np.sqrt(
        np.bincount(s.tet, nerr**2, minlength=len(t)) / np.maximum(cnt, 1)
    )
    return Q, info, per_tet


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
    lo, hi = tq.bounds()
    diag = float(np.linalg.norm(hi - lo))
    if not ok.any():
        return {"rms_value": float("nan"), "max_value": float("nan"), "rms_value_rel": float("nan"),
                "rms_normal_error": float("nan"), "mean_gradient_norm": float("nan"),
                "outside_samples": int(len(p))}
    val = tq.field(p[ok], ids[ok])
    g = tq.gradient(p[ok], ids[ok])
    gn = np.linalg.norm(g, axis=1)
    nerr = np.linalg.norm(g / np.maximum(gn[:, None], 1e-300) - n[ok], axis=1)
    return {
        "rms_value": float(np.sqrt(np.mean(val**2))),
        "max_value": float(np.abs(val).max()),
        "rms_value_rel": float(np.sqrt(np.mean(val**2)) / diag),
        "rms_normal_error": float(np.sqrt(np.mean(nerr**2))),
        "mean_gradient_norm": float(gn.mean()),
        "outside_samples": int((~ok).sum()),
    }


def fit(
    vertices: ArrayLike, tets: ArrayLike, points: ArrayLike, normals: ArrayLike,
    params: FitParams | None = None, progress: Progress | None = None,
) -> FitResult:
    """Fit quadrics with ``params.method``, then refine the worst tets and refit
    ``params.refinement_steps`` times (``core.tetrahedralize.refine_tets``)."""
    params = params or FitParams()
    params.validate()
    v, t, p, nrm = _check_inputs(vertices, tets, points, normals)
    history: list[dict[str, float]] = []
    timings: dict[str, float] = {"fit": 0.0, "refine": 0.0}
    for step in range(params.refinement_steps + 1):
        t0 = time.perf_counter()
        Q, info, per_tet = _fit_once(v, t, p, nrm, params, params.method,
                                     None if progress is None else
                                     (lambda st, f, k=step: progress("fit", (k + f) / (params.refinement_steps + 1))))
        timings["fit"] += time.perf_counter() - t0
        res = fit_residual(TetraQuad(v, t, Q), p, nrm)
        res.update({k: float(x) for k, x in info.items()})
        res.update(tets=int(len(t)), vertices=int(len(v)), step=step)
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
        from .tetrahedralize import refine_tets  # part of the band builder

        v2, t2, _parent = refine_tets(v, t, marked)
        timings["refine"] += time.perf_counter() - t0
        if len(t2) > params.max_tets:
            break
        v, t = np.asarray(v2, dtype=np.float64), orient_tets(v2, t2)
    return FitResult(v, t, Q, history[-1], history, timings)
