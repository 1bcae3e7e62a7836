"""The cubic C of a TetraQuad on each tetrahedron in Bernstein–Bézier form.

On a tetrahedron with barycentric coordinates λ, C = Σ_i λ_i p̂ Q_i p̂ᵀ with
p̂ = Σ_j λ_j v̂_j is a homogeneous cubic in λ, C(λ) = Σ_ijk S_ijk λ_i λ_j λ_k, with S
symmetric (:func:`bernstein_coefficients`; its 20 distinct entries,
:func:`packed_bernstein`, are what the renderer uploads).  By the convex-hull property
C lies between the smallest and the largest coefficient over the whole tetrahedron
(:func:`bernstein_range`, :func:`may_contain_surface`), and ∇C is a non-negative
combination of 10 vectors built from S (:func:`gradient_hull`).  Long arrays are
processed in chunks on a few threads (:func:`core.threads.over_chunks`).
"""

from __future__ import annotations

from math import factorial

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quadric as _q
from .tetraquad import inverse_edges
from .threads import over_chunks

#: Tets per chunk (temporaries of a few MB, near the cache).
CHUNK = 16384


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
    much slower), then the 20 symmetrised entries."""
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

    over_chunks(len(t), chunk, job)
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

    over_chunks(len(t), chunk, job)
    return low, high


def gradient_hull(
    vertices: ArrayLike, tets: ArrayLike, quadrics: ArrayLike, chunk: int = CHUNK
) -> NDArray[np.float32]:
    """(M, 10, 3) unit vectors whose conic hull holds ∇C over each whole tet.

    With C = Σ_ijk S_ijk λ_i λ_j λ_k (:func:`bernstein_coefficients`) and λ affine in p,
    ∇C = Σ_i (∂C/∂λ_i) ∇λ_i = Σ_jk λ_j λ_k b_jk with b_jk = 3 Σ_i S_ijk ∇λ_i; the weights
    λ_j λ_k are ≥ 0, so ∇C is a non-negative combination of the 10 distinct b_jk
    (j ≤ k), returned normalised.  A vanishing b_jk comes back as 0, which no direction
    test passes (shaders/culling.facing_away).  :func:`gradient_hull_of` does the same from the
    packed coefficients and the inverse edge matrices when they are at hand.
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(tets)
    out = np.zeros((len(t), 10, 3), dtype=np.float32)

    def job(part: slice) -> None:
        tt = t[part]
        out[part] = gradient_hull_of(_packed_bernstein_chunk(v, tt, quadrics), inverse_edges(v, tt))

    over_chunks(len(t), chunk, job)
    return out


#: The 10 index pairs (j ≤ k) of :func:`gradient_control_vectors`, in their order.
GRADIENT_PAIRS = tuple(zip(*(a.tolist() for a in np.triu_indices(4))))


def gradient_control_vectors(packed: ArrayLike, inverse: ArrayLike) -> NDArray[np.float64]:
    """(M, 10, 3) the vectors b_jk = 3 Σ_i S_ijk ∇λ_i (j ≤ k, :data:`GRADIENT_PAIRS`) of
    each tet, with ∇C(λ) = Σ_jk λ_j λ_k b_jk (all ordered pairs, b_kj = b_jk): the
    quadratic ∇C in Bernstein form, from the packed coefficients (M, 20)
    (:func:`packed_bernstein`) and inverse edge matrices (M, 3, 3), rows ∇λ_1..3
    (core.tetraquad.inverse_edges).  At corner k, ∇C = b_kk."""
    j, k = np.triu_indices(4)
    S = np.asarray(packed, dtype=np.float64)[:, _PACKED_OF[:, j, k]]  # (m, 4, 10): S_i,jk
    G = np.asarray(inverse, dtype=np.float64)
    g = np.concatenate([-G.sum(axis=1, keepdims=True), G], axis=1)  # (m, 4, 3)
    return 3.0 * np.matmul(np.swapaxes(S, 1, 2), g)  # (m, 10, 3)


def gradient_hull_of(packed: ArrayLike, inverse: ArrayLike) -> NDArray[np.float32]:
    """:func:`gradient_hull` from the tets' packed coefficients (M, 20)
    (:func:`packed_bernstein`) and inverse edge matrices (M, 3, 3), rows ∇λ_1..3
    (core.tetraquad.inverse_edges)."""
    b = gradient_control_vectors(packed, inverse)
    n = np.linalg.norm(b, axis=2, keepdims=True)
    return np.where(n > 0, b / np.where(n > 0, n, 1.0), 0.0).astype(np.float32)
