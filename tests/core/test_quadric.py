"""core.quadric: the packing, evaluation, gradient, the chord cubic and analytic quadrics."""

from __future__ import annotations

import numpy as np
import pytest

from tetraquads.core import quadric as q


def random_symmetric(rng, *shape):
    A = rng.normal(size=shape + (4, 4))
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def test_pack_unpack_round_trip(rng):
    Q = random_symmetric(rng, 7)
    k = q.pack(Q)
    assert k.shape == (7, 10)
    np.testing.assert_array_equal(q.unpack(k), Q)
    k2 = rng.normal(size=(3, 5, 10))
    np.testing.assert_array_equal(q.pack(q.unpack(k2)), k2)
    assert np.array_equal(q.unpack(k2), np.swapaxes(q.unpack(k2), -1, -2))


def test_packing_order_is_the_documented_matrix():
    k = np.arange(1.0, 11.0)  # a..j = 1..10
    a, b, c, d, e, f, g, h, i, j = k
    expected = np.array([[a, d, e, g], [d, b, f, h], [e, f, c, i], [g, h, i, j]])
    np.testing.assert_array_equal(q.unpack(k), expected)
    assert q.COEFFICIENT_NAMES == tuple("abcdefghij")


def test_packing_matches_the_polynomial(rng):
    k = rng.normal(size=(50, 10))
    p = rng.normal(size=(50, 3))
    a, b, c, d, e, f, g, h, i, j = k.T
    x, y, z = p.T
    poly = (a * x**2 + b * y**2 + c * z**2 + 2 * d * x * y + 2 * e * x * z + 2 * f * y * z
            + 2 * g * x + 2 * h * y + 2 * i * z + j)
    np.testing.assert_allclose(q.evaluate(q.unpack(k), p), poly, rtol=1e-12, atol=1e-12)


def test_homogeneous():
    np.testing.assert_array_equal(q.homogeneous([[1.0, 2.0, 3.0]]), [[1.0, 2.0, 3.0, 1.0]])
    assert q.homogeneous(np.zeros((2, 5, 3))).shape == (2, 5, 4)


def test_gradient_matches_finite_differences(rng):
    Q = random_symmetric(rng, 20)
    p = rng.normal(size=(20, 3))
    g = q.gradient(Q, p)
    h = 1e-6
    fd = np.stack(
        [(q.evaluate(Q, p + h * e) - q.evaluate(Q, p - h * e)) / (2 * h) for e in np.eye(3)], axis=1
    )
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6)


def test_gradient_keeps_the_linear_terms():
    # Only linear terms: C = 2(g x + h y + i z) + j, ∇C = 2 (g, h, i); the 3×3 block is zero.
    k = np.zeros(10)
    k[6:9] = [0.5, -1.0, 2.0]
    k[9] = 3.0
    Q = q.unpack(k)
    g = q.gradient(Q, [[0.3, -0.2, 0.9]])
    np.testing.assert_allclose(g, [[1.0, -2.0, 4.0]])
    assert np.allclose(2 * Q[:3, :3] @ [0.3, -0.2, 0.9], 0.0)  # a normal from the 3×3 block alone would be 0


def test_chord_cubic_matches_direct_evaluation(rng):
    P = 40
    p_in, p_out = rng.normal(size=(P, 3)), rng.normal(size=(P, 3))
    Q_in, Q_out = random_symmetric(rng, P), random_symmetric(rng, P)
    F = q.chord_cubic(p_in, p_out, Q_in, Q_out)
    assert F.shape == (P, 4)
    for t in rng.uniform(-0.5, 1.5, size=6):
        p_t = t * p_in + (1 - t) * p_out
        Q_t = t * Q_in + (1 - t) * Q_out
        np.testing.assert_allclose(q.eval_cubic(F, t), q.evaluate(Q_t, p_t), rtol=1e-10, atol=1e-10)


def test_chord_cubic_end_values(rng):
    p_in, p_out = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    Q_in, Q_out = random_symmetric(rng, 10), random_symmetric(rng, 10)
    F = q.chord_cubic(p_in, p_out, Q_in, Q_out)
    a, b = q.homogeneous(p_in), q.homogeneous(p_out)
    bBb = np.einsum("pi,pij,pj->p", b, Q_out, b)
    aAa = np.einsum("pi,pij,pj->p", a, Q_in, a)
    np.testing.assert_allclose(F[:, 0], bBb, rtol=1e-12)  # F(0) = b B bᵀ
    np.testing.assert_allclose(F.sum(axis=1), aAa, rtol=1e-10)  # F(1) = a A aᵀ
    np.testing.assert_allclose(q.eval_cubic(F, 1.0), aAa, rtol=1e-10)


def test_chord_cubic_broadcasts_one_quadric_over_many_chords(rng):
    Q = random_symmetric(rng)
    p_in, p_out = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    F = q.chord_cubic(p_in, p_out, Q, Q)
    assert F.shape == (5, 4)
    np.testing.assert_allclose(F[:, 3], 0.0, atol=1e-12)  # constant quadric: C is quadratic in t


def test_eval_cubic_is_the_polynomial(rng):
    F = rng.normal(size=(8, 4))
    t = rng.uniform(size=8)
    np.testing.assert_allclose(q.eval_cubic(F, t), [np.polyval(f[::-1], s) for f, s in zip(F, t)])


def test_sphere_is_a_signed_distance_on_its_surface(rng):
    c, r = np.array([0.2, -0.1, 0.4]), 0.7
    Q = q.sphere(c, r)
    d = rng.normal(size=(30, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    surface = c + r * d
    np.testing.assert_allclose(q.evaluate(Q, surface), 0.0, atol=1e-14)
    np.testing.assert_allclose(q.gradient(Q, surface), d, atol=1e-14)  # unit, outward
    assert q.evaluate(Q, c) < 0 < q.evaluate(Q, c + 2 * r * d[0])
    np.testing.assert_allclose(q.evaluate(Q, c + (r + 1e-4) * d), 1e-4, rtol=1e-3)


def test_ellipsoid_plane_and_bad_radii():
    Q = q.ellipsoid((1.0, 0.0, 0.0), (0.5, 1.0, 2.0))
    for axis, r in enumerate((0.5, 1.0, 2.0)):
        p = np.array([1.0, 0.0, 0.0])
        p[axis] += r
        assert abs(q.evaluate(Q, p)) < 1e-14
    # |∇C| = 1 at the end of the shortest axis
    np.testing.assert_allclose(np.linalg.norm(q.gradient(Q, [1.5, 0.0, 0.0])), 1.0)
    with pytest.raises(ValueError, match="radii must be positive"):
        q.ellipsoid((0, 0, 0), (1.0, 0.0, 1.0))
    P = q.plane((0.0, 0.0, 2.0), 0.5)
    np.testing.assert_allclose(q.evaluate(P, [[3.0, -1.0, 1.5], [0.0, 0.0, 0.0]]), [1.0, -0.5])
    np.testing.assert_allclose(q.gradient(P, [[1.0, 2.0, 3.0]]), [[0.0, 0.0, 1.0]])


def test_transform_moves_the_zero_set(rng):
    Q = random_symmetric(rng)
    A = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = A, rng.normal(size=3)
    p = rng.normal(size=(12, 3))
    p_new = p @ A.T + M[:3, 3]
    np.testing.assert_allclose(q.evaluate(q.transform(Q, M), p_new), q.evaluate(Q, p), rtol=1e-9, atol=1e-9)


def test_translate_moves_the_field_and_matches_the_affine_transform(rng):
    A = rng.normal(size=(5, 4, 4))
    Q = 0.5 * (A + np.swapaxes(A, 1, 2))
    t = np.array([0.7, -1.3, 2.1])
    moved = q.translate(Q, t)
    x = rng.normal(size=(5, 3))
    # p = x + t: the field over x is the old one at p
    np.testing.assert_allclose(q.evaluate(moved, x), q.evaluate(Q, x + t), rtol=1e-12, atol=1e-12)
    T = np.eye(4)
    T[:3, 3] = -t  # x = T p
    np.testing.assert_allclose(moved, q.transform(Q, T), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(moved, np.swapaxes(moved, 1, 2))
    assert np.array_equal(q.translate(Q, np.zeros(3)), Q)
