"""core.spd: stacks of SPD systems solved through Cholesky factors agree with LU."""

from __future__ import annotations

import numpy as np
import pytest

from tetraquads.core import spd


def spd_stack(rng, n: int, k: int, condition: float = 1e6) -> np.ndarray:
    """Random SPD matrices with eigenvalues spread over ``condition``."""
    q, _ = np.linalg.qr(rng.normal(size=(n, k, k)))
    eig = np.exp(rng.uniform(0.0, np.log(condition), size=(n, k)))
    return np.einsum("nij,nj,nkj->nik", q, eig, q)


@pytest.mark.parametrize("k", [1, 3, 6, 10])
def test_solve_matches_lu_for_vectors_and_matrices(k):
    rng = np.random.default_rng(k)
    A = spd_stack(rng, 500, k)
    b = rng.normal(size=(500, k))
    B = rng.normal(size=(500, k, 4))
    x = spd.solve(A, b)
    X = spd.solve(A, B)
    assert x.shape == (500, k) and X.shape == (500, k, 4)
    # backward error at rounding level, whatever the conditioning
    assert np.abs(np.einsum("nij,nj->ni", A, x) - b).max() <= 1e-9 * np.abs(A).max() * np.abs(x).max()
    np.testing.assert_allclose(x, np.linalg.solve(A, b[..., None])[..., 0], rtol=1e-6, atol=1e-12 * np.abs(x).max())
    np.testing.assert_allclose(X, np.linalg.solve(A, B), rtol=1e-6, atol=1e-12 * np.abs(X).max())


def test_inverse_is_symmetric_and_inverts():
    rng = np.random.default_rng(7)
    A = spd_stack(rng, 300, 10, condition=1e3)
    inv = spd.inverse(A)
    assert np.array_equal(inv, np.swapaxes(inv, 1, 2))
    np.testing.assert_allclose(A @ inv, np.broadcast_to(np.eye(10), A.shape), atol=1e-10)


def test_a_stack_that_is_not_positive_definite_is_solved_by_lu():
    rng = np.random.default_rng(3)
    A = spd_stack(rng, 50, 6)
    A[17] = np.diag([1.0, -2.0, 3.0, 4.0, 5.0, 6.0])  # indefinite: no Cholesky factor
    b = rng.normal(size=(50, 6))
    x = spd.solve(A, b)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", A, x), b, atol=1e-8)
    assert x[17, 1] == pytest.approx(-b[17, 1] / 2.0)
