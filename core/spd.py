"""Stacks of small symmetric positive-definite systems, solved through their Cholesky
factors.

The fit solves one 10×10 system per vertex and preconditions its conjugate gradients
with the inverses of 10×10 blocks; the noise estimate solves one 6×6 system per probe.
``numpy.linalg.solve`` and ``inv`` factor each matrix of a stack by LU in LAPACK
(``gesv``), which a multi-threaded BLAS such as the one numpy ships parallelises per
matrix: the threads synchronise once per small matrix, which on a machine whose cores
are busy (Blender drawing, another job) costs far more than the arithmetic (README,
benchmarks).  ``numpy.linalg.cholesky`` of a stack stays fast either way, and the two
triangular solves that follow are done here column by column over the whole stack (k
vectorised steps each), so the cost no longer depends on the BLAS's threads.

A stack that is not numerically positive definite (a factor would need the square root
of a pivot ≤ 0) is solved by LU instead, as before: the results are the same systems'
solutions, only the factorisation differs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def solve(A: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """x with A x = b for a stack of SPD matrices A (n, k, k) and right-hand sides b
    (n, k) or (n, k, m)."""
    A = np.asarray(A, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    vector = b.ndim == A.ndim - 1
    B = b[..., None] if vector else b
    try:
        L = np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        x = np.linalg.solve(A, B)
    else:
        x = _cholesky_solve(L, B)
    return x[..., 0] if vector else x


def inverse(A: NDArray[np.float64]) -> NDArray[np.float64]:
    """A⁻¹ for a stack of SPD matrices A (n, k, k) (symmetric, as A is)."""
    A = np.asarray(A, dtype=np.float64)
    k = A.shape[-1]
    x = solve(A, np.broadcast_to(np.eye(k), A.shape))
    return 0.5 * (x + np.swapaxes(x, -1, -2))


def _cholesky_solve(L: NDArray[np.float64], B: NDArray[np.float64]) -> NDArray[np.float64]:
    """Solve L Lᵀ X = B by forward substitution (L y = B) and back substitution (Lᵀ X = y),
    one row at a time over the whole stack: L (n, k, k) lower triangular, B (n, k, m)."""
    k = L.shape[-1]
    diagonal = np.diagonal(L, axis1=-2, axis2=-1)[..., None]  # (n, k, 1)
    y = np.empty(np.broadcast_shapes(L.shape[:-2], B.shape[:-2]) + B.shape[-2:])
    for i in range(k):
        y[..., i, :] = (B[..., i, :] - np.einsum("...j,...jm->...m", L[..., i, :i], y[..., :i, :])) / diagonal[..., i, :]
    x = y
    for i in range(k - 1, -1, -1):
        x[..., i, :] = (y[..., i, :] - np.einsum("...j,...jm->...m", L[..., i + 1 :, i], x[..., i + 1 :, :])) / diagonal[..., i, :]
    return x
