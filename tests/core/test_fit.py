"""core.fit: least-squares quadrics on analytic shapes with known answers."""

from __future__ import annotations

import dataclasses

import fit_reference

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tetraquads.core import fit as F
from tetraquads.core import quadric as Qm
from tetraquads.core.errors import BuildError
from tetraquads.core.sampling import Samples
from tetraquads.core.tetraquad import TetraQuad, tet_grid

#: parameters under which an exactly representable field must be recovered exactly:
#: data rows only (no prior pulling elsewhere), CG run to convergence
EXACT = dict(ridge=0.0, distance_weight=0.0, smoothness_weight=0.01, gradient_weight=0.1, gradient_fraction=1.0,
             max_iterations=3000, tolerance=1e-15)


def sphere_samples(n, center=(0.0, 0.0, 0.0), radius=0.6, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(center) + radius * d, d


def torus_samples(n, R=0.6, r=0.25, seed=0):
    """Area-uniform samples of the torus (rejection on the tube angle) with normals."""
    rng = np.random.default_rng(seed)
    out = []
    while sum(len(o) for o in out) < n:
        u, v, w = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 1, n)
        keep = w < (R + r * np.cos(v)) / (R + r)
        out.append(np.stack([u[keep], v[keep]], 1))
    uv = np.concatenate(out)[:n]
    u, v = uv[:, 0], uv[:, 1]
    nrm = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1)
    ring = np.stack([R * np.cos(u), R * np.sin(u), np.zeros_like(u)], 1)
    return ring + r * nrm, nrm


def torus_distance(p, R=0.6, r=0.25):
    return np.hypot(np.hypot(p[:, 0], p[:, 1]) - R, p[:, 2]) - r


def band(points, n=12, width=1.0, lower=-1.0, upper=1.0, jitter=0.15, seed=1):
    """Stand-in band: the tets of a jittered Kuhn grid whose centroid is within ``width``
    cells of a sample (compacted)."""
    v, t = tet_grid([lower] * 3, [upper] * 3, n, jitter=jitter, seed=seed)
    cell = (upper - lower) / n
    d, _ = cKDTree(points).query(v[t].mean(axis=1))
    t = t[d < width * cell]
    used = np.unique(t)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return v[used], remap[t]


def samples_per_vertex(v, t, points):
    tq = TetraQuad(v, t, np.zeros((len(v), 4, 4)))
    ids = tq.locate(points)
    return np.bincount(t[ids[ids >= 0]].ravel(), minlength=len(v))


# ---------------------------------------------------------------------------------------
# the local-frame basis


def test_basis_is_the_quadric_form_and_its_gradient(rng):
    Q = Qm.unpack(rng.normal(size=10))
    u = rng.normal(size=(50, 3))
    np.testing.assert_allclose(F.basis(u) @ Qm.pack(Q), Qm.evaluate(Q, u), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(F.basis_gradient(u) @ Qm.pack(Q), Qm.gradient(Q, u), rtol=1e-12, atol=1e-12)


def test_local_frames_round_trip_and_preserve_the_field(rng):
    v = rng.normal(size=(20, 3))
    h = rng.uniform(0.01, 2.0, 20)
    c = rng.normal(size=(20, 10))
    Q = F.to_quadrics(c, v, h)
    np.testing.assert_allclose(F.from_quadrics(Q, v, h), c, rtol=1e-9, atol=1e-9)
    p = rng.normal(size=(20, 3))
    u = (p - v) / h[:, None]
    np.testing.assert_allclose(Qm.evaluate(Q, p), h * np.einsum("nk,nk->n", F.basis(u), c), rtol=1e-9, atol=1e-9)


def test_moment_kernels_reproduce_the_direct_normal_matrix(rng):
    u = rng.normal(size=(30, 3))
    nrm = rng.normal(size=(30, 3))
    psi, dpsi = F.basis(u), F.basis_gradient(u)
    m4 = F._monomials(u, F._MONO4)
    direct_v = np.einsum("ki,kj->ij", psi, psi)
    direct_g = np.einsum("kdi,kdj->ij", dpsi, dpsi)
    direct_r = np.einsum("kdi,kd->i", dpsi, nrm)
    np.testing.assert_allclose(np.einsum("ka,aij->ij", m4, F._K_VAL), direct_v, rtol=1e-10)
    np.testing.assert_allclose(np.einsum("ka,aij->ij", m4, F._K_GRAD), direct_g, rtol=1e-10, atol=1e-10)
    m1 = F._monomials(u, F._MONO1)
    np.testing.assert_allclose(np.einsum("kb,kd,bdi->i", m1, nrm, F._K_RHS), direct_r, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("extra", [{}, {"gradient_fraction": 0.34, "smoothness_weight": 0.05}])
def test_normal_equations_equal_those_of_the_stacked_rows(extra):
    """N and r assembled per vertex pair equal AᵀA and Aᵀb of the explicit rows."""
    p, nrm = sphere_samples(3000, radius=0.5, seed=3)
    v, t = band(p, n=8)
    params = dataclasses.replace(F.FitParams(), distance_weight=0.3, **extra)
    h = F.vertex_scales(v, F.tet_edges(t), len(v))
    s = F._locate(v, t, p, nrm)
    _, dist, near = F._plane_prior(v, h, p, nrm, params.distance_neighbours)
    A, b = fit_reference.global_system(v, t, h, s, dist, near, params)
    N, r = F._normal_equations(v, t, h, s, dist, near, params)
    AtA = (A.T @ A).toarray()
    scale = np.abs(AtA).max()
    np.testing.assert_allclose(N.toarray(), AtA, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(r, A.T @ b, rtol=0, atol=1e-12 * np.abs(A.T @ b).max())
    on = F._diagonal_positions(N)
    assert len(on) == len(v)
    blocks = np.stack([AtA[10 * i : 10 * i + 10, 10 * i : 10 * i + 10] for i in range(len(v))])
    np.testing.assert_allclose(N.data[on], blocks, rtol=0, atol=1e-12 * scale)


def test_single_precision_normal_equations_round_the_double_ones():
    """Held in float32 (the default tolerance's precision), the assembled blocks are the
    float64 ones rounded: within a few float32 ulps of the largest entry, the same
    pattern, the same right-hand side; the ridge reaches the preconditioner's float64
    diagonal in full."""
    p, nrm = sphere_samples(3000, radius=0.5, seed=3)
    v, t = band(p, n=8)
    params = F.FitParams()
    assert F.matrix_dtype(params) == np.float32
    assert F.matrix_dtype(dataclasses.replace(params, tolerance=1e-8)) == np.float64
    h = F.vertex_scales(v, F.tet_edges(t), len(v))
    s = F._locate(v, t, p, nrm)
    _, dist, near = F._plane_prior(v, h, p, nrm, params.distance_neighbours)
    N64, r64 = F._normal_equations(v, t, h, s, dist, near, params)
    N32, r32 = F._normal_equations(v, t, h, s, dist, near, params, dtype=np.float32)
    assert N32.dtype == np.float32 and N64.dtype == np.float64
    np.testing.assert_array_equal(N32.indices, N64.indices)
    np.testing.assert_array_equal(N32.indptr, N64.indptr)
    np.testing.assert_array_equal(r32, r64)
    scale = np.abs(N64.data).max()
    assert np.abs(N32.data - N64.data).max() <= 8 * np.finfo(np.float32).eps * scale
    ridge = 1e-9 * scale  # below float32's resolution of the diagonal
    on = F._diagonal_positions(N32)
    before = N32.data[on].astype(np.float64)
    _, diagonal = F._ridge_operator(N32, ridge)
    np.testing.assert_allclose(diagonal - before, np.broadcast_to(ridge * np.eye(10), before.shape), rtol=0, atol=1e-12 * scale)
    exact = N64.data[F._diagonal_positions(N64)] + ridge * np.eye(10)
    assert np.abs(diagonal - exact).max() <= 8 * np.finfo(np.float32).eps * scale


# ---------------------------------------------------------------------------------------
# exact recovery


@pytest.mark.parametrize("method", ["local", "global"])
def test_sphere_is_recovered_to_machine_precision(method):
    center, radius = (0.05, -0.1, 0.02), 0.6
    p, n = sphere_samples(3000, center, radius)
    v, t = band(p)
    Qs = Qm.sphere(center, radius)
    res = F.fit(v, t, Samples.of(p, n), F.FitParams(method=method, **EXACT))
    # every vertex the samples determine carries the sphere's quadric (a local fit needs
    # a dozen samples in the star to pin all 10 coefficients down well)
    seen = samples_per_vertex(v, t, p) >= (12 if method == "local" else 1)
    assert seen.mean() > 0.5
    err = np.abs(res.quadrics[seen] - Qs).max()
    assert err < (1e-7 if method == "local" else 1e-10), err
    tq = TetraQuad(res.vertices, res.tets, res.quadrics)
    # C and ∇C at the samples are the sphere's (signed distance-like, |∇C| = 1)
    assert np.abs(tq.field(p)).max() < 1e-10
    np.testing.assert_allclose(tq.gradient(p), n, atol=1e-9)
    assert res.residual["rms_value"] < 1e-11
    assert res.residual["rms_normal_error"] < 1e-9


def test_local_fit_uses_each_vertex_star_only():
    """Two spheres far apart: each vertex's quadric is the sphere whose samples are in its star."""
    p1, n1 = sphere_samples(2000, (-0.5, 0, 0), 0.3, seed=1)
    p2, n2 = sphere_samples(2000, (0.5, 0, 0), 0.25, seed=2)
    p, n = np.concatenate([p1, p2]), np.concatenate([n1, n2])
    v, t = band(p, n=16)
    Q = F.fit_local(v, t, Samples.of(p, n), F.FitParams(method="local", **EXACT))
    seen = samples_per_vertex(v, t, p) >= 12
    left = v[:, 0] < 0
    assert np.abs(Q[seen & left] - Qm.sphere((-0.5, 0, 0), 0.3)).max() < 1e-7
    assert np.abs(Q[seen & ~left] - Qm.sphere((0.5, 0, 0), 0.25)).max() < 1e-7


def test_default_parameters_stay_close_on_the_sphere():
    p, n = sphere_samples(3000)
    v, t = band(p)
    tq = TetraQuad(v, t, F.fit_global(v, t, Samples.of(p, n)))
    r = F.fit_residual(tq, p, n)
    assert r["rms_value"] < 1e-3 * 0.6
    assert r["rms_normal_error"] < 0.02
    assert abs(r["mean_gradient_norm"] - 1.0) < 0.02


def test_ellipsoid_zero_set_is_close():
    """An ellipsoid's |∇| is not constant, so ∇C = n is only approximately met: the zero set
    must still lie within 3e-3 × its 1.8 diagonal of the ellipsoid (mean within 5e-4)."""
    from tetraquads.core.extract import extract_zero_set

    radii = np.array([0.7, 0.45, 0.3])
    rng = np.random.default_rng(3)
    d = rng.normal(size=(6000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * radii
    n = p / radii**2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    v, t = band(p, n=14)
    res = F.fit(v, t, Samples.of(p, n), F.FitParams(method="global"))
    tq = TetraQuad(res.vertices, res.tets, res.quadrics)
    verts, faces = extract_zero_set(tq, subdivisions=2)
    assert len(faces) > 100
    E = Qm.ellipsoid((0, 0, 0), radii)
    dist = np.abs(Qm.evaluate(E, verts)) / np.linalg.norm(Qm.gradient(E, verts), axis=1)
    diag = np.linalg.norm(2 * radii)
    assert dist.max() < 3e-3 * diag, dist.max() / diag
    assert dist.mean() < 5e-4 * diag, dist.mean() / diag
    assert abs(res.residual["mean_gradient_norm"] - 1.0) < 0.1


@pytest.mark.parametrize("method,mean_tol,max_tol", [("global", 2e-3, 1e-2), ("local", 4e-3, 2e-2)])
def test_torus_within_stated_error(method, mean_tol, max_tol):
    """A torus (R = 0.6, r = 0.25) is not a quadric: on a 14³-cell band the zero set stays
    within the stated distance of it (mean and max, ÷ the torus's 1.78 diagonal)."""
    from tetraquads.core.extract import extract_zero_set

    p, n = torus_samples(8000)
    v, t = band(p, n=14)
    res = F.fit(v, t, Samples.of(p, n), F.FitParams(method=method))
    tq = TetraQuad(res.vertices, res.tets, res.quadrics)
    verts, faces = extract_zero_set(tq, subdivisions=2)
    diag = np.linalg.norm([1.7, 1.7, 0.5])
    d = np.abs(torus_distance(verts)) / diag
    assert len(faces) > 100
    assert d.mean() < mean_tol, d.mean()
    assert d.max() < max_tol, d.max()
    # and the field is signed-distance-like: negative inside the tube, positive outside
    inside = np.array([[0.8, 0, 0], [0, -0.6, 0.2], [-0.4, 0.0, 0.0]])  # 0.05 inside
    outside = np.array([[0.9, 0, 0], [0, 0.6, 0.3], [-0.3, 0.0, 0.0]])  # 0.05 outside
    np.testing.assert_allclose(tq.field(inside), -0.05, atol=0.01)
    np.testing.assert_allclose(tq.field(outside), 0.05, atol=0.01)


def test_no_spurious_sheets_away_from_the_data():
    """A wide band (2.5 cells) around a torus: every piece of the extracted zero set lies
    near the torus, none in the empty parts of the band."""
    from tetraquads.core.extract import extract_zero_set

    p, n = torus_samples(6000, seed=4)
    v, t = band(p, n=14, width=2.5)
    res = F.fit(v, t, Samples.of(p, n), F.FitParams(method="global"))
    tq = TetraQuad(res.vertices, res.tets, res.quadrics)
    verts, faces = extract_zero_set(tq, subdivisions=2)
    cell = 2.0 / 14
    d = np.abs(torus_distance(verts))
    assert d.max() < 0.1 * cell, d.max()
    # the field at band vertices far from the data has the sign of the true distance
    true = torus_distance(res.vertices)
    far = np.abs(true) > 1.5 * cell
    assert far.sum() > 50
    C = np.einsum("ni,nij,nj->n", Qm.homogeneous(res.vertices), res.quadrics, Qm.homogeneous(res.vertices))
    assert (np.sign(C[far]) == np.sign(true[far])).all()


def test_noise_weights_follow_the_measured_noise():
    params = F.FitParams()
    assert F.noise_weights(params, 0.0, 0.1) == params
    h = 0.1
    for rho in (0.5, 3.0):
        w = F.noise_weights(params, rho * params.noise_tolerance * h, h)
        assert np.isclose(w.gradient_weight, params.gradient_weight * (1 + rho**2))
        assert np.isclose(w.smoothness_weight, params.smoothness_weight + params.noise_smoothing * rho**2)
        assert w.value_weight == params.value_weight


def test_a_noisy_scan_is_averaged_not_interpolated():
    """A sphere scanned with noise σ (without normals): fitted with the measured noise,
    the zero set runs through the middle of the noise (mean error a fraction of σ, no
    sheet farther than σ) and C stays a signed distance; fitted as if exact, the value
    rows pull C to 0 throughout the noise shell (|∇C| collapses, a sheet strays)."""
    from tetraquads.core.extract import extract_zero_set
    from tetraquads.core.sampling import estimate_normals, normal_neighbours

    rng = np.random.default_rng(5)
    p, _ = sphere_samples(20_000, radius=0.6, seed=2)
    sigma = 0.012
    q = p + rng.normal(scale=sigma, size=p.shape)
    v, t = band(p, n=12)
    k, noise = normal_neighbours(q)
    assert 0.8 * sigma < noise < 1.2 * sigma
    samples = Samples(q, estimate_normals(q, k=k))
    errors = {}
    for measured in (0.0, noise):
        res = F.fit(v, t, samples, noise=measured)
        verts, _ = extract_zero_set(TetraQuad(res.vertices, res.tets, res.quadrics))
        d = np.abs(np.linalg.norm(verts, axis=1) - 0.6)
        errors[measured] = (d.mean(), d.max(), res.residual["mean_gradient_norm"])
    mean, top, grad = errors[noise]
    assert mean < 0.2 * sigma and top < sigma and grad > 0.85, errors
    mean0, top0, grad0 = errors[0.0]
    assert mean0 > 1.5 * mean and grad0 < 0.7, errors


def test_no_kinks_where_the_surface_passes_near_a_vertex():
    """∇C = Σ λ_k ∇C_k + Σ (C_k − C) ∇λ_k: where the corners' quadrics disagree, the
    second sum jumps from tet to tet, and a vertex lying on the surface becomes a cone
    point.  The continuity rows keep the zero set's normal within a few degrees of the
    torus's everywhere; without them it is tens of degrees off at such points."""
    from tetraquads.core.extract import extract_zero_set

    p, n = torus_samples(8000, seed=3)
    v, t = band(p, n=10)
    worst = {}
    for weight in (0.0, F.FitParams().continuity_weight):
        res = F.fit(v, t, Samples(p, n), F.FitParams(continuity_weight=weight))
        tq = TetraQuad(res.vertices, res.tets, res.quadrics)
        verts, _ = extract_zero_set(tq, subdivisions=3)
        u = np.arctan2(verts[:, 1], verts[:, 0])
        true = verts - 0.6 * np.stack([np.cos(u), np.sin(u), 0 * u], 1)
        true /= np.linalg.norm(true, axis=1, keepdims=True)
        g = tq.gradient(verts)
        cos = np.einsum("ij,ij->i", g / np.linalg.norm(g, axis=1, keepdims=True), true)
        worst[weight] = float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max())
    assert worst[F.FitParams().continuity_weight] < 12.0 < 20.0 < worst[0.0], worst


def star_prism():
    """A five-pointed star prism (radii 1 and 0.45, height 0.6): sharp convex tips and
    concave creases; (vertices, faces) outward."""
    k = np.arange(10)
    rad = np.where(k % 2 == 0, 1.0, 0.45)
    ring = np.stack([rad * np.cos(np.pi * k / 5), rad * np.sin(np.pi * k / 5)], 1)
    v = np.concatenate([np.c_[ring, np.full(10, -0.3)], np.c_[ring, np.full(10, 0.3)], [[0, 0, -0.3], [0, 0, 0.3]]])
    j = (k + 1) % 10
    f = np.concatenate([np.stack([k, j, j + 10], 1), np.stack([k, j + 10, k + 10], 1),
                        np.stack([np.full(10, 20), j, k], 1), np.stack([np.full(10, 21), k + 10, j + 10], 1)])
    return v, f


def _zero_set_pieces(tq):
    """(components of the extracted zero set, its vertices)."""
    from tetraquads.core.extract import extract_zero_set, zero_set_components

    verts, faces = extract_zero_set(tq)
    label = zero_set_components(faces, len(verts))
    return len(np.unique(label[np.unique(faces)])), verts


def _star_band_and_bubble():
    """20k samples of the star prism, its band (20 cells), and the band vertex farthest
    outside the samples (winding number < 1/4), where a test puts a bubble."""
    from tetraquads.core.sampling import sample_surface, winding_numbers

    v, f = star_prism()
    p, n = sample_surface(v, f, 20_000, seed=1)
    bv, bt = band(p, n=20, lower=-1.2, upper=1.2)
    d, _ = cKDTree(p).query(bv)
    bubble = int(np.argmax(np.where(winding_numbers(p, n, bv) < 0.25, d, 0.0)))
    return p, n, bv, bt, bubble


def test_unsupported_pieces_of_the_zero_set_are_repaired():
    """Beyond the star's sharp tips the quadrics of the two faces extrapolate into empty
    space; with the prior's signs there (the winding number's where the tangent planes
    are in doubt) the fit leaves no piece of zero set beyond them.  A piece that no
    sample lies on — a bubble put into the solved field at the vertex farthest outside
    the samples — is regularised away by the repair, and the surface still runs
    through the samples."""
    from tetraquads.core.support import sample_groups, unsupported_tets

    p, n, bv, bt, bubble = _star_band_and_bubble()
    res = F.fit(bv, bt, Samples(p, n), F.FitParams(repair_rounds=0))
    assert _zero_set_pieces(TetraQuad(res.vertices, res.tets, res.quadrics))[0] == 1
    params = F.FitParams()
    _, info, _, system = F._fit_once(bv, bt, p, n, params, params.method)
    system.c = system.c.copy()
    system.c.reshape(len(bv), 10)[bubble, 9] = -3.0  # C(v) = h c₉ at the vertex: −3 edges
    groups = sample_groups(system.samples.points)
    h = system.h
    before = TetraQuad(bv, bt, F.to_quadrics(system.c.reshape(len(bv), 10), bv, h))
    assert unsupported_tets(before, system.samples.tet, groups)[1] == 2
    Q, _ = F._repair(bv, bt, system, params, info)
    count, verts = _zero_set_pieces(TetraQuad(bv, bt, Q))
    assert count == 1 and info["repair_rounds"] >= 1 and info["zero_set_components"] == 1
    d, _ = cKDTree(p).query(verts)
    assert np.quantile(d, 0.99) < 0.25 * 2.4 / 20, np.quantile(d, 0.99)  # a quarter cell


def test_a_piece_the_data_hold_goes_in_later_repair_rounds():
    """A piece of zero set that no sample lies on but the normal equations ask for (their
    right side made that of the field with a bubble, as samples around a pinched-off
    tip hold it): one round's smoothness rows leave it, the later rounds' heavier rows
    remove it, and the surface still runs through the samples."""
    p, n, bv, bt, bubble = _star_band_and_bubble()
    pieces = {}
    for rounds in (1, 4):
        params = F.FitParams(repair_rounds=rounds)
        _, info, _, system = F._fit_once(bv, bt, p, n, params, params.method)
        c = system.c.copy()
        c.reshape(len(bv), 10)[bubble, 9] = -3.0  # C(v) = h c₉ at the vertex: −3 edges
        system.c = c
        system.rhs = (system.N @ c.ravel().astype(system.N.dtype)).astype(np.float64)
        Q, _ = F._repair(bv, bt, system, params, info)
        pieces[rounds], verts = _zero_set_pieces(TetraQuad(bv, bt, Q))
        assert info["repair_rounds"] == rounds and info["zero_set_components"] == pieces[rounds]
    assert pieces == {1: 2, 4: 1}, pieces
    far = cKDTree(p).query(verts)[0]
    assert np.quantile(far, 0.99) < 0.25 * 2.4 / 20, np.quantile(far, 0.99)  # a quarter cell


def test_the_solver_stops_at_its_tolerance_with_the_converged_surface():
    """The global fit ends at its tolerance, not at its iteration cap, and its field at
    the samples is that of the fit solved to machine precision (to 1e-3 of an edge)."""
    p, n = torus_samples(6000, seed=6)
    v, t = band(p, n=12)
    params = F.FitParams()
    res = F.fit(v, t, Samples(p, n), params)
    assert res.residual["iterations"] < params.max_iterations
    assert res.residual["relative_residual"] <= params.tolerance
    exact = F.fit(v, t, Samples(p, n), F.FitParams(tolerance=1e-12, max_iterations=5000))
    C = TetraQuad(res.vertices, res.tets, res.quadrics).field(p)
    C_exact = TetraQuad(exact.vertices, exact.tets, exact.quadrics).field(p)
    assert np.abs(C - C_exact).max() < 1e-3 * (2.0 / 12)


def test_refinement_reduces_the_residual():
    """A torus on a too-coarse band: each round of refinement lowers the residual."""
    p, n = torus_samples(6000, seed=5)
    v, t = band(p, n=8)
    res = F.fit(v, t, Samples.of(p, n), F.FitParams(method="global", refinement_steps=2, refine_fraction=0.3, refine_threshold=0.0))
    h = res.history
    assert len(h) == 3
    assert h[1]["tets"] > h[0]["tets"] and h[2]["tets"] > h[1]["tets"]
    assert h[1]["rms_value"] < 0.9 * h[0]["rms_value"]
    assert h[2]["rms_value"] < h[1]["rms_value"]
    assert res.residual is h[-1]
    # the refined mesh is a valid TetraQuad covering the same samples
    tq = TetraQuad(res.vertices, res.tets, res.quadrics)
    assert res.residual["outside_samples"] == 0
    assert np.isclose(tq.volumes().sum(), TetraQuad(v, t, np.zeros((len(v), 4, 4))).volumes().sum())


@pytest.mark.parametrize("method", ["local", "global"])
def test_reported_residual_matches_the_fitted_tetraquad(method):
    """The residual the fit reports (from its rows) equals fit_residual on the result."""
    p, n = torus_samples(4000, seed=2)
    v, t = band(p, n=10)
    res = F.fit(v, t, Samples.of(p, n), F.FitParams(method=method))
    direct = F.fit_residual(TetraQuad(res.vertices, res.tets, res.quadrics), p, n)
    assert direct["outside_samples"] == res.residual["outside_samples"] == 0
    for key in ("rms_value", "max_value", "rms_value_rel", "rms_normal_error", "mean_gradient_norm"):
        assert np.isclose(res.residual[key], direct[key], rtol=1e-6, atol=1e-12), key


def test_fit_residual_measures_independently():
    p, n = sphere_samples(500)
    v, t = band(p)
    Q = np.broadcast_to(Qm.sphere((0, 0, 0), 0.5), (len(v), 4, 4)).copy()  # radius off by 0.1
    r = F.fit_residual(TetraQuad(v, t, Q), p, n)
    expected = (0.6**2 - 0.5**2) / (2 * 0.5)  # C of the r=0.5 sphere at |p| = 0.6
    assert np.isclose(r["rms_value"], expected) and np.isclose(r["max_value"], expected)
    assert r["rms_normal_error"] < 1e-12
    assert np.isclose(r["mean_gradient_norm"], 0.6 / 0.5)
    far = np.array([[5.0, 5.0, 5.0]])
    assert F.fit_residual(TetraQuad(v, t, Q), far, far)["outside_samples"] == 1


# ---------------------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize(
    "change,message",
    [
        (dict(method="cubic"), "fit method must be 'local' or 'global'"),
        (dict(gradient_weight=-1.0), "gradient_weight must be a finite number"),
        (dict(ridge=float("nan")), "ridge must be a finite number"),
        (dict(value_weight=0.0, gradient_weight=0.0), "cannot both be 0"),
        (dict(refine_fraction=0.0), "refine_fraction must be in"),
        (dict(refinement_steps=-1), "refinement_steps must be"),
        (dict(noise_tolerance=0.0), "noise_tolerance must be a positive number"),
        (dict(noise_smoothing=-1.0), "noise_smoothing must be a finite number"),
    ],
)
def test_bad_parameters_are_refused_in_one_line(change, message):
    p, n = sphere_samples(200)
    v, t = band(p)
    with pytest.raises(BuildError, match=message) as exc:
        F.fit(v, t, Samples.of(p, n), F.FitParams(**change))
    assert "\n" not in str(exc.value)


def test_bad_samples_are_refused():
    p, n = sphere_samples(200)
    v, t = band(p)
    with pytest.raises(BuildError, match="no surface samples"):
        F.fit(v, t, Samples.of(np.zeros((0, 3)), np.zeros((0, 3))))
    with pytest.raises(BuildError, match="199 normals for 200 samples"):
        F.fit(v, t, Samples.of(p, n[:-1]))
    bad = p.copy()
    bad[3, 1] = np.nan
    with pytest.raises(BuildError, match="NaN or infinite"):
        F.fit(v, t, Samples.of(bad, n))
    with pytest.raises(BuildError, match="no surface sample lies inside the band"):
        F.fit(v, t, Samples.of(p + 10.0, n))


@pytest.mark.parametrize("threads", ["1", "3"])
def test_the_threaded_product_is_the_matrix_product(monkeypatch, threads):
    """N @ x over consecutive block rows on threads equals scipy's product, bit for bit
    (each row's sum is the same sum), for a block count that does not split evenly."""
    import scipy.sparse as sp

    from tetraquads.core.threads import worker_count

    monkeypatch.setenv("OMP_NUM_THREADS", threads)
    rng = np.random.default_rng(4)
    N = sp.random(10 * 37, 10 * 37, density=0.05, random_state=5, format="csr").tobsr(blocksize=(10, 10))
    x = rng.normal(size=N.shape[1])
    with F._RowParts(N) as product:
        assert len(product.parts) == min(worker_count(), 37)
        np.testing.assert_array_equal(product(x), N @ x)


@pytest.mark.parametrize("extra", [{}, {"gradient_fraction": 0.34}])
def test_rows_and_normal_equations_on_threads_are_those_of_one_thread(monkeypatch, extra):
    """Formed in many small chunks on three threads, the sample rows and the normal
    equations are bit for bit those of one thread: the chunks are summed in their order,
    whichever thread finishes first."""
    p, nrm = sphere_samples(3000, radius=0.5, seed=3)
    v, t = band(p, n=8)
    params = dataclasses.replace(F.FitParams(), **extra)
    h = F.vertex_scales(v, F.tet_edges(t), len(v))
    s = F._locate(v, t, p, nrm)
    _, dist, near = F._plane_prior(v, h, p, nrm, params.distance_neighbours)
    monkeypatch.setattr(F, "ROW_CHUNK", 97)
    monkeypatch.setattr(F, "GRAM_CHUNK_BYTES", 8 * 1600 * 61)  # 61 samples' Gram blocks per chunk
    out = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("OMP_NUM_THREADS", threads)
        rows = F._sample_rows(v, t, h, s)
        out[threads] = rows, F._normal_equations(v, t, h, s, dist, near, params, rows, F.matrix_dtype(params))
    (rows1, (N1, r1)), (rows3, (N3, r3)) = out["1"], out["3"]
    for a, b in zip(rows1, rows3):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(N1.data, N3.data)
    np.testing.assert_array_equal(N1.indices, N3.indices)
    np.testing.assert_array_equal(r1, r3)
    monkeypatch.setattr(F, "GRAM_CHUNK_BYTES", 32 * 1024**2)  # one chunk: the same sums up to rounding
    N, _ = F._normal_equations(v, t, h, s, dist, near, params, rows1, F.matrix_dtype(params))
    assert np.abs(N.data - N1.data).max() <= 8 * np.finfo(np.float32).eps * np.abs(N.data).max()


def test_plane_prior_sign_beyond_a_sharp_tip_follows_the_winding_number():
    """Beyond the 30° tip of a wedge whose samples within 0.02 of the tip edge carry the
    other face's normal (as normals estimated from a noisy scan can), the tangent planes
    put vertices on the tip's sides inside; the prior puts them outside, at least their
    distance to the nearest sample less the spacing; a vertex deep inside stays inside."""
    import trimesh

    from tetraquads.core.sampling import sample_surface

    half = np.tan(np.radians(15.0))
    corners = np.array([[1.0, 0.0], [0.0, half], [0.0, -half]])
    wedge = trimesh.convex.convex_hull(np.r_[np.c_[corners, np.full(3, -0.3)], np.c_[corners, np.full(3, 0.3)]])
    p, nrm = sample_surface(np.asarray(wedge.vertices), np.asarray(wedge.faces), 30000, seed=2)
    near_tip = (np.hypot(p[:, 0] - 1.0, p[:, 1]) < 0.02) & (np.abs(nrm[:, 2]) < 0.5)
    nrm = nrm.copy()
    nrm[near_tip, 1] *= -1.0  # the other side face's normal
    zs = np.linspace(-0.2, 0.2, 9)
    query = np.concatenate([np.c_[np.full(9, 1.0 + a), np.full(9, b), zs] for a in (0.02, 0.03, 0.04)
                            for b in (-0.03, -0.02, 0.02, 0.03)] + [[[0.3, 0.0, 0.0]]])
    h = np.full(len(query), 0.01)
    k = F.FitParams().distance_neighbours
    r, idx = cKDTree(p).query(query, k=k)
    w = 1.0 / (r * r + h[:, None] ** 2)
    planes = np.einsum("nk,nkd,nkd->n", w / w.sum(axis=1, keepdims=True), nrm[idx], query[:, None] - p[idx])
    assert (planes[:-1] < 0).sum() >= 10  # the planes alone would put these inside
    _, dist, near = F._plane_prior(query, h, p, nrm, k)
    np.testing.assert_allclose(near, r[:, 0])
    spacing = np.median(cKDTree(p).query(p, k=2)[0][:, 1])
    assert (dist[:-1] > 0).all() and (dist[:-1] >= r[:-1, 0] - 1.5 * spacing).all()
    assert dist[-1] < -0.05


def test_plane_prior_by_a_hole_keeps_the_planes_distance():
    """Over the rim of an open box's hole, where the winding number is between ¼ and ¾,
    the prior keeps the tangent planes' sign and distance (the surface may go on across
    the hole, nearer than any sample); beside the closed part's sharp edge it is the
    nearest sample's distance less the spacing."""
    import trimesh

    from tetraquads.core.sampling import sample_surface, winding_numbers

    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    p, nrm = sample_surface(np.asarray(box.vertices), np.asarray(box.faces), 30000, seed=4)
    keep = p[:, 2] < 0.49  # the top face removed
    p, nrm = p[keep], nrm[keep]
    x, z = np.meshgrid(np.linspace(0.30, 0.60, 13), np.linspace(0.40, 0.70, 13))
    query = np.r_[np.c_[x.ravel(), np.zeros(x.size), z.ravel()], [[0.56, -0.56, -0.2]]]
    h = np.full(len(query), 0.01)
    k = F.FitParams().distance_neighbours
    tree = cKDTree(p)
    r, idx = tree.query(query, k=k)
    w = 1.0 / (r * r + h[:, None] ** 2)
    planes = np.einsum("nk,nkd,nkd->n", w / w.sum(axis=1, keepdims=True), nrm[idx], query[:, None] - p[idx])
    side = tree.query(query, k=F.SIDE_NEIGHBOURS)[1]
    heights = np.einsum("nkd,nkd->nk", nrm[side], query[:, None] - p[side])
    doubt = ((heights > 0).any(axis=1) & (heights < 0).any(axis=1)) | (np.abs(planes) < F.BESIDE * r[:, 0])
    wn = winding_numbers(p, nrm, query)
    by_hole = doubt & (wn >= 0.25) & (wn <= 0.75)
    assert by_hole.sum() >= 3 and not by_hole[-1] and doubt[-1]
    _, dist, _ = F._plane_prior(query, h, p, nrm, k)
    np.testing.assert_allclose(dist[by_hole], planes[by_hole], rtol=1e-12)
    spacing = np.median(tree.query(p, k=2)[0][:, 1])
    np.testing.assert_allclose(dist[-1], r[-1, 0] - spacing, rtol=0.05)
    assert abs(planes[-1]) < dist[-1]
