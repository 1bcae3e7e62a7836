"""The Bernstein–Bézier form of C on each tetrahedron (core/bernstein.py): coefficients,
packed form, range, surface test, gradient hull, chunked threads."""

from __future__ import annotations

import numpy as np
import pytest

from tetraquads.core import bernstein as bz
from tetraquads.core import quadric as q
from tetraquads.core.tetraquad import TetraQuad, constant_tetraquad, tet_grid


def test_bernstein_coefficients_reproduce_the_field(rng):
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 2, jitter=0.2)
    Q = q.unpack(rng.normal(size=(len(v), 10)))
    tq = TetraQuad(v, t, Q)
    S = bz.bernstein_coefficients(v, t, Q)
    lam = rng.dirichlet((1, 1, 1, 1), size=len(t))
    p = np.einsum("mk,mkd->md", lam, v[t])
    expected = tq.field(p, np.arange(len(t)))
    got = np.einsum("mijk,mi,mj,mk->m", S, lam, lam, lam)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-10)


def test_packed_bernstein_form_reproduces_the_field_and_gradient(rng):
    """The 20 entries the GPU stores per tet: C(λ) = Σ (3!/α!) S_α λ^α equals the
    TetraQuad's field, and (∂C/∂λ_i) through the chain rule its exact gradient."""
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 2, jitter=0.2, seed=5)
    Q = rng.normal(size=(len(v), 4, 4))
    Q = Q + np.swapaxes(Q, 1, 2)
    tq = TetraQuad(v, t, Q)
    assert len(bz.BERNSTEIN_INDICES) == 20 and list(bz.BERNSTEIN_INDICES) == sorted(set(bz.BERNSTEIN_INDICES))
    S = bz.packed_bernstein(tq.vertices, tq.tets, tq.quadrics)
    assert S.shape == (tq.n_tets, 20)
    full = bz.bernstein_coefficients(tq.vertices, tq.tets, tq.quadrics)
    for n, (i, j, k) in enumerate(bz.BERNSTEIN_INDICES):
        np.testing.assert_array_equal(S[:, n], full[:, i, j, k])
    lam = rng.dirichlet(np.ones(4), size=tq.n_tets)
    p = np.einsum("mi,mid->md", lam, tq.vertices[tq.tets])
    np.testing.assert_allclose(bz.bernstein_field(S, lam), tq.field(p, np.arange(tq.n_tets)), rtol=1e-10, atol=1e-12)
    # gradient: ∂C/∂λ_i = 3 Σ_jk S_ijk λ_j λ_k, ∇C = Σ_i (∂C/∂λ_i) ∇λ_i
    dC = 3.0 * np.einsum("mijk,mj,mk->mi", full, lam, lam)
    P = tq.vertices[tq.tets]
    G = np.linalg.inv(np.swapaxes(P[:, 1:] - P[:, :1], 1, 2))
    grad = np.einsum("mi,mid->md", dC[:, 1:] - dC[:, :1], G)
    np.testing.assert_allclose(grad, tq.gradient(p, np.arange(tq.n_tets)), rtol=1e-9, atol=1e-10)


def test_culling_keeps_every_tet_with_a_sign_change(rng):
    tq = constant_tetraquad(q.sphere((0.05, 0, 0), 0.6), n=8, jitter=0.2)
    keep = bz.may_contain_surface(tq.vertices, tq.tets, tq.quadrics)
    lam = rng.dirichlet((1, 1, 1, 1), size=(200,))
    pts = np.einsum("sk,mkd->msd", lam, tq.vertices[tq.tets])  # 200 samples per tet
    dist = np.linalg.norm(pts - [0.05, 0, 0], axis=2) - 0.6
    crosses = (dist.min(axis=1) < 0) & (dist.max(axis=1) > 0)
    assert keep[crosses].all()
    # tets far from the sphere are culled: a band remains
    centre_dist = np.abs(np.linalg.norm(tq.vertices[tq.tets].mean(axis=1) - [0.05, 0, 0], axis=1) - 0.6)
    assert not keep[centre_dist > 0.6].any()
    assert 0.05 < keep.mean() < 0.6


def test_gradient_hull_holds_the_gradient(rng):
    """∇C at points of the tet is a non-negative combination of the 10 hull vectors."""
    from scipy.optimize import nnls

    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 6, jitter=0.2, seed=2)
    base = q.pack(q.ellipsoid((0.05, 0.0, -0.05), (0.75, 0.6, 0.65)))
    k = base + 0.05 * rng.normal(size=(len(v), 10))
    tq = TetraQuad(v, t, q.unpack(k))
    ids = np.flatnonzero(bz.may_contain_surface(tq.vertices, tq.tets, tq.quadrics))[:60]
    hull = bz.gradient_hull(tq.vertices, tq.tets[ids], tq.quadrics)
    assert hull.shape == (len(ids), 10, 3)
    np.testing.assert_allclose(np.linalg.norm(hull, axis=2), 1.0, rtol=1e-5)
    lam = rng.dirichlet((1, 1, 1, 1), size=(len(ids), 5))
    p = np.einsum("msk,mkd->msd", lam, tq.vertices[tq.tets[ids]])
    g = tq.gradient(p.reshape(-1, 3), np.repeat(ids, 5), mode="exact").reshape(len(ids), 5, 3)
    for m in range(len(ids)):
        for s in range(5):
            w, resid = nnls(hull[m].T.astype(np.float64), g[m, s])
            assert resid <= 1e-5 * np.linalg.norm(g[m, s])


def test_chunked_culling_on_threads_matches_one_chunk(rng):
    """The culling computations over many small chunks (run on threads) give the same
    bits as one chunk on the calling thread."""
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 3, jitter=0.2, seed=2)
    Q = rng.normal(size=(len(v), 4, 4))
    Q = Q + np.swapaxes(Q, 1, 2)
    for fn in (bz.may_contain_surface, bz.packed_bernstein, bz.gradient_hull):
        np.testing.assert_array_equal(fn(v, t, Q, chunk=7), fn(v, t, Q, chunk=10**9))


def test_bernstein_range_bounds_the_field(rng):
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 3, jitter=0.2, seed=4)
    Q = rng.normal(size=(len(v), 4, 4))
    Q = Q + np.swapaxes(Q, 1, 2)
    tq = TetraQuad(v, t, Q)
    low, high = bz.bernstein_range(v, t, Q, chunk=5)
    lam = rng.dirichlet(np.ones(4), size=(len(t), 50))
    packed = bz.packed_bernstein(v, t, Q)
    field = bz.bernstein_field(packed[:, None], lam)
    assert np.all(field >= low[:, None] - 1e-9) and np.all(field <= high[:, None] + 1e-9)
    # ... and the field at the tets' corners reaches neither bound from outside
    corner = tq.field(v[t].reshape(-1, 3)).reshape(-1, 4)
    assert np.all(corner.min(axis=1) >= low - 1e-9) and np.all(corner.max(axis=1) <= high + 1e-9)
    np.testing.assert_array_equal(bz.may_contain_surface(v, t, Q), (low <= 0) & (high >= 0))
