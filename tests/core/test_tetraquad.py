"""core.tetraquad: validation (one test per fault, checking its message), orientation,
barycentric coordinates, point location, and the field C and its gradients."""

from __future__ import annotations

import re

import numpy as np
import pytest

from tetraquads.core import quadric as q
from tetraquads.core.errors import TetraQuadError
from tetraquads.core.tetraquad import TetraQuad, constant_tetraquad, orient_tets, tet_grid, tet_volumes

UNIT_TET = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])


def two_tets():
    """Two positively oriented tets sharing the face (1, 2, 3)."""
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    t = np.array([[0, 1, 2, 3], [4, 1, 3, 2]])
    assert (tet_volumes(v, t) > 0).all()
    return v, t


def sphere_quadrics(n):
    return np.broadcast_to(q.sphere((0.1, 0.2, 0.3), 0.5), (n, 4, 4)).copy()


def random_quadrics(rng, n):
    A = rng.normal(size=(n, 4, 4))
    return 0.5 * (A + np.swapaxes(A, 1, 2))


def raises(message):
    """pytest.raises(TetraQuadError) whose one-line message contains ``message``."""
    return pytest.raises(TetraQuadError, match=re.escape(message))


# -- validation -------------------------------------------------------------------------


def test_valid_construction_keeps_the_arrays():
    v, t = two_tets()
    Q = sphere_quadrics(5)
    tq = TetraQuad(v, t, Q, {"note": "x"})
    assert tq.vertices.dtype == np.float64 and tq.tets.dtype == np.int64 and tq.quadrics.dtype == np.float64
    assert (tq.n_vertices, tq.n_tets) == (5, 2)
    np.testing.assert_array_equal(tq.quadrics, Q)
    assert tq.metadata == {"note": "x"}
    np.testing.assert_array_equal(q.unpack(tq.packed_quadrics()), Q)
    lo, hi = tq.bounds()
    np.testing.assert_array_equal(lo, [0, 0, 0])
    np.testing.assert_array_equal(hi, [1, 1, 1])
    np.testing.assert_allclose(tq.volumes(), [1 / 6, 1 / 3])
    c = tq.copy()
    c.vertices[0, 0] = 9.0
    assert tq.vertices[0, 0] == 0.0


@pytest.mark.parametrize(
    "vertices, tets, quadrics, message",
    [
        (np.zeros((4, 2)), [[0, 1, 2, 3]], np.zeros((4, 4, 4)), "vertices must have shape (N, 3), got (4, 2)"),
        (np.zeros(12), [[0, 1, 2, 3]], np.zeros((4, 4, 4)), "vertices must have shape (N, 3), got (12,)"),
        (UNIT_TET, [[0, 1, 2]], np.zeros((4, 4, 4)), "tets must have shape (M, 4), got (1, 3)"),
        (UNIT_TET, [0, 1, 2, 3], np.zeros((4, 4, 4)), "tets must have shape (M, 4), got (4,)"),
        (UNIT_TET, [[0, 1, 2, 3]], np.zeros((4, 3, 3)), "quadrics must have shape (N, 4, 4), got (4, 3, 3)"),
        (UNIT_TET, [[0, 1, 2, 3]], np.zeros((4, 10)), "quadrics must have shape (N, 4, 4), got (4, 10)"),
        (np.zeros((0, 3)), np.zeros((0, 4), int), np.zeros((0, 4, 4)), "empty TetraQuad: 0 vertices and 0 tets"),
        (UNIT_TET, np.zeros((0, 4), int), np.zeros((4, 4, 4)), "empty TetraQuad: 4 vertices and 0 tets"),
        (UNIT_TET, [[0, 1, 2, 3]], np.zeros((3, 4, 4)), "quadrics must have one entry per vertex: 3 quadrics for 4 vertices"),
        (UNIT_TET, [[0, 1, 2, 4]], np.zeros((4, 4, 4)), "tet vertex indices out of range: tet 0 is [0, 1, 2, 4], valid indices are 0..3"),
        (UNIT_TET, [[0, -1, 2, 3]], np.zeros((4, 4, 4)), "tet vertex indices out of range: tet 0 is [0, -1, 2, 3]"),
    ],
)
def test_shape_count_and_index_faults(vertices, tets, quadrics, message):
    with raises(message) as info:
        TetraQuad(vertices, tets, quadrics)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_vertices(bad):
    v = UNIT_TET.copy()
    v[2, 1] = bad
    with raises("vertices contain NaN or infinite values (1 vertices, first at index 2)"):
        TetraQuad(v, [[0, 1, 2, 3]], sphere_quadrics(4))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_quadrics(bad):
    Q = sphere_quadrics(4)
    Q[3, 0, 0] = bad
    Q[1, 2, 3] = Q[1, 3, 2] = bad
    with raises("quadrics contain NaN or infinite values (2 quadrics, first at index 1)"):
        TetraQuad(UNIT_TET, [[0, 1, 2, 3]], Q)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("vertices", np.array([["a", "b", "c"]] * 4), "vertices must be a real numeric array, got dtype <U1"),
        ("vertices", UNIT_TET.astype(complex), "vertices must be a real numeric array, got dtype complex128"),
        ("vertices", UNIT_TET.astype(object), "vertices must be a real numeric array, got dtype object"),
        ("quadrics", sphere_quadrics(4).astype(complex), "quadrics must be a real numeric array, got dtype complex128"),
        ("tets", np.array([[0.0, 1.0, 2.0, 3.5]]), "tets must be an integer array, got dtype float64"),
        ("tets", np.array([[True, False, True, False]]), "tets must be an integer array, got dtype bool"),
        ("tets", np.array([["0", "1", "2", "3"]]), "tets must be an integer array, got dtype <U1"),
    ],
)
def test_wrong_dtypes(field, value, message):
    args = {"vertices": UNIT_TET, "tets": [[0, 1, 2, 3]], "quadrics": sphere_quadrics(4)}
    args[field] = value
    with raises(message):
        TetraQuad(**args)


def test_integral_float_tets_are_accepted():
    tq = TetraQuad(UNIT_TET, np.array([[0.0, 1.0, 2.0, 3.0]]), sphere_quadrics(4))
    assert tq.tets.dtype == np.int64


def test_non_symmetric_quadric():
    Q = sphere_quadrics(4)
    Q[1, 0, 3] += 0.25
    with raises("quadrics must be symmetric: quadric 1 differs from its transpose by 0.25 (1 quadrics)"):
        TetraQuad(UNIT_TET, [[0, 1, 2, 3]], Q)
    Q = sphere_quadrics(4)
    Q[2, 0, 1] += 1e-13  # rounding-level asymmetry is tolerated
    TetraQuad(UNIT_TET, [[0, 1, 2, 3]], Q)


def test_zero_volume_tets():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1]])
    with raises("1 tets have zero volume (first: tet 1, vertices [0, 1, 2, 3])"):
        TetraQuad(v, [[0, 1, 2, 4], [0, 1, 2, 3]], sphere_quadrics(5))
    with raises("have zero volume"):  # a repeated vertex
        TetraQuad(v, [[0, 1, 1, 4]], sphere_quadrics(5))


def test_inverted_tets_are_rejected_and_from_arrays_flips_them():
    v, t = two_tets()
    bad = t.copy()
    bad[1, [2, 3]] = bad[1, [3, 2]]
    with raises("1 tets are inverted (negative volume; first: tet 1): each tet must list its corners in positive orientation"):
        TetraQuad(v, bad, sphere_quadrics(5))
    tq = TetraQuad.from_arrays(v, bad, sphere_quadrics(5))
    assert (tq.volumes() > 0).all()
    assert sorted(tq.tets[1]) == sorted(bad[1])  # same vertices, re-ordered
    np.testing.assert_array_equal(tq.tets[0], bad[0])
    with raises("are inverted"):
        TetraQuad.from_arrays(v, bad, sphere_quadrics(5), orient=False)


def test_from_arrays_checks_indices_before_orienting():
    with raises("tet vertex indices out of range: tet 0 is [0, 1, 2, 9]"):
        TetraQuad.from_arrays(UNIT_TET, [[0, 1, 2, 9]], sphere_quadrics(4))


def test_from_arrays_accepts_packed_quadrics(rng):
    v, t = two_tets()
    Q = random_quadrics(rng, 5)
    tq = TetraQuad.from_arrays(v, t, q.pack(Q))
    np.testing.assert_allclose(tq.quadrics, Q)


def test_orient_tets_flips_only_negative_ones(rng):
    v, t = tet_grid((0, 0, 0), (1, 1, 1), 2, jitter=0.2, seed=3)
    flip = rng.uniform(size=len(t)) < 0.5
    t2 = t.copy()
    t2[flip, 0], t2[flip, 1] = t[flip, 1], t[flip, 0]
    assert (tet_volumes(v, t2)[flip] < 0).all()
    fixed = orient_tets(v, t2)
    assert (tet_volumes(v, fixed) > 0).all()
    np.testing.assert_array_equal(fixed[~flip], t2[~flip])
    np.testing.assert_array_equal(np.sort(fixed, axis=1), np.sort(t2, axis=1))


# -- procedural grids -----------------------------------------------------------------


def test_tet_grid_is_conforming_and_fills_the_box():
    lo, hi = np.array([-1.0, 0.0, 2.0]), np.array([1.0, 3.0, 2.5])
    v, t = tet_grid(lo, hi, 3, jitter=0.2, seed=1)
    assert len(t) == 6 * 27 and len(v) == 64
    vol = tet_volumes(v, t)
    assert (vol > 0).all()
    np.testing.assert_allclose(vol.sum(), np.prod(hi - lo), rtol=1e-12)
    faces = np.sort(t[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    _, counts = np.unique(faces, axis=0, return_counts=True)
    assert set(counts.tolist()) == {1, 2}
    assert (counts == 1).sum() == 6 * 2 * 9  # boundary: two triangles per boundary square
    boundary = np.isclose(v, lo).any(axis=1) | np.isclose(v, hi).any(axis=1)
    grid_v, _ = tet_grid(lo, hi, 3)
    np.testing.assert_array_equal(v[boundary], grid_v[boundary])  # jitter only moves interior vertices
    assert not np.allclose(v[~boundary], grid_v[~boundary])


# -- barycentric coordinates and location --------------------------------------------


def test_barycentric_coordinates_recover_the_weights(rng):
    v, t = tet_grid((0, 0, 0), (1, 1, 1), 2, jitter=0.2, seed=4)
    tq = TetraQuad(v, t, sphere_quadrics(len(v)))
    ids = rng.integers(0, len(t), 100)
    lam = rng.dirichlet(np.ones(4), 100)
    p = np.einsum("pk,pkd->pd", lam, v[t[ids]])
    np.testing.assert_allclose(tq.barycentric(p, ids), lam, atol=1e-12)


def test_barycentric_gradients_are_dual_to_the_edges():
    v, t = tet_grid((0, 0, 0), (1, 2, 1), 2, jitter=0.2, seed=5)
    tq = TetraQuad(v, t, sphere_quadrics(len(v)))
    g = tq.barycentric_gradients()  # (M, 4, 3)
    tv = v[t]  # (M, 4, 3)
    # λ_i(v_j) − λ_i(v_0) = ∇λ_i · (v_j − v_0) = δ_ij − δ_i0
    d = np.einsum("mid,mjd->mij", g, tv - tv[:, :1])
    expected = np.eye(4)[None] - np.eye(4)[:, :1][None]
    np.testing.assert_allclose(d, np.broadcast_to(expected, d.shape), atol=1e-12)
    np.testing.assert_allclose(g.sum(axis=1), 0.0, atol=1e-12)


def test_locate_inside_and_outside(rng):
    v, t = tet_grid((0, 0, 0), (1, 1, 1), 4, jitter=0.2, seed=6)
    tq = TetraQuad(v, t, sphere_quadrics(len(v)))
    ids = rng.integers(0, len(t), 300)
    lam = rng.dirichlet(np.ones(4), 300) * 0.98 + 0.005  # strictly inside
    p = np.einsum("pk,pkd->pd", lam, v[t[ids]])
    found = tq.locate(p)
    np.testing.assert_array_equal(found, ids)
    outside = np.array([[1.5, 0.5, 0.5], [-0.01, 0.5, 0.5], [0.5, 0.5, 7.0]])
    np.testing.assert_array_equal(tq.locate(outside), [-1, -1, -1])
    assert np.isnan(tq.field(outside)).all()
    assert np.isnan(tq.gradient(outside)).all()


def test_locate_points_on_shared_faces_and_vertices():
    v, t = tet_grid((0, 0, 0), (1, 1, 1), 2)
    tq = TetraQuad(v, t, sphere_quadrics(len(v)))
    p = np.array([[0.5, 0.5, 0.5], [0.25, 0.25, 0.25], [1.0, 1.0, 1.0]])
    found = tq.locate(p)
    assert (found >= 0).all()
    assert (tq.barycentric(p, found) >= -1e-9).all()


# -- the field ----------------------------------------------------------------------


def test_constant_quadric_field_is_that_quadric(rng):
    Q = q.ellipsoid((0.1, 0.0, -0.1), (0.6, 0.4, 0.5))
    tq = constant_tetraquad(Q, n=3, jitter=0.2)
    p = rng.uniform(-0.95, 0.95, (200, 3))
    np.testing.assert_allclose(tq.field(p), q.evaluate(Q, p), atol=1e-13)
    for mode in ("exact", "blended"):
        np.testing.assert_allclose(tq.gradient(p, mode=mode), q.gradient(Q, p), atol=1e-12)


def test_field_at_vertices_is_the_vertex_quadric(rng):
    v, t = tet_grid((0, 0, 0), (1, 1, 1), 2, jitter=0.2, seed=7)
    Q = random_quadrics(rng, len(v))
    tq = TetraQuad(v, t, Q)
    ids = np.repeat(np.arange(len(t)), 4)
    corners = t.ravel()
    np.testing.assert_allclose(tq.field(v[corners], ids), q.evaluate(Q[corners], v[corners]), atol=1e-12)


def random_points_in_tets(rng, grid_seed, count):
    """A TetraQuad of random quadrics on a jittered grid and ``count`` random points in
    random tets: (tq, Q, tet ids, barycentric coordinates, points)."""
    v, t = tet_grid((0, 0, 0), (1, 1, 1), 2, jitter=0.2, seed=grid_seed)
    Q = random_quadrics(rng, len(v))
    tq = TetraQuad(v, t, Q)
    ids = rng.integers(0, len(t), count)
    lam = rng.dirichlet(np.ones(4), count)
    return tq, Q, ids, lam, np.einsum("pk,pkd->pd", lam, v[t[ids]])


def test_field_is_the_barycentric_blend(rng):
    tq, Q, ids, lam, p = random_points_in_tets(rng, 8, 50)
    t = tq.tets
    ph = np.concatenate([p, np.ones((50, 1))], axis=1)
    expected = [ph[k] @ sum(lam[k, i] * Q[t[ids[k], i]] for i in range(4)) @ ph[k] for k in range(50)]
    np.testing.assert_allclose(tq.field(p, ids), expected, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(tq.field(p), expected, rtol=1e-10, atol=1e-12)  # located


def test_exact_gradient_matches_finite_differences(rng):
    tq, _, ids, _, p = random_points_in_tets(rng, 9, 100)
    h = 1e-6
    fd = np.stack(
        [(tq.field(p + h * e, ids) - tq.field(p - h * e, ids)) / (2 * h) for e in np.eye(3)], axis=1
    )
    np.testing.assert_allclose(tq.gradient(p, ids, mode="exact"), fd, rtol=1e-6, atol=1e-6)


def test_blended_gradient_differs_from_exact_by_the_barycentric_term(rng):
    tq, Q, ids, lam, p = random_points_in_tets(rng, 10, 60)
    t = tq.tets
    exact = tq.gradient(p, ids, mode="exact")
    blended = tq.gradient(p, ids, mode="blended")
    # blended = 2 Q(p)[0:3, :] p̂ (the thesis's blended-quadric normal)
    Qp = np.einsum("pk,pkij->pij", lam, Q[t[ids]])
    np.testing.assert_allclose(blended, q.gradient(Qp, p), atol=1e-10)
    # exact − blended = Σ_i (p̂ Q_i p̂ᵀ) ∇λ_i
    vals = q.evaluate(Q[t[ids]], p[:, None, :])
    extra = np.einsum("pk,pkd->pd", vals, tq.barycentric_gradients()[ids])
    np.testing.assert_allclose(exact - blended, extra, atol=1e-9)
    assert np.linalg.norm(extra, axis=1).min() > 1e-3  # they really differ here
    with pytest.raises(ValueError, match="mode must be"):
        tq.gradient(p, ids, mode="seed")


def test_field_is_continuous_across_shared_faces(rng):
    v, t = tet_grid((0, 0, 0), (1, 1, 1), 3, jitter=0.2, seed=11)
    tq = TetraQuad(v, t, random_quadrics(rng, len(v)))
    local = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    faces = np.sort(t[:, local].reshape(-1, 3), axis=1)
    owner = np.repeat(np.arange(len(t)), 4)
    order = np.lexsort(faces.T[::-1])
    fs, os_ = faces[order], owner[order]
    same = (fs[1:] == fs[:-1]).all(axis=1)
    pairs = np.flatnonzero(same)
    assert len(pairs) > 100
    w = rng.dirichlet(np.ones(3), len(pairs))
    p = np.einsum("pk,pkd->pd", w, v[fs[pairs]])
    a = tq.field(p, os_[pairs])
    b = tq.field(p, os_[pairs + 1])
    np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-12)
    assert np.abs(a).max() > 1e-2  # not trivially zero


def test_inverse_edges_matches_lapack(rng):
    from tetraquads.core.tetraquad import inverse_edges

    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 3, jitter=0.25, seed=9)
    E = np.swapaxes(v[t][:, 1:] - v[t][:, :1], 1, 2)
    np.testing.assert_allclose(inverse_edges(v, t), np.linalg.inv(E), rtol=1e-10, atol=1e-12)
    flat = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    with pytest.raises(np.linalg.LinAlgError):
        inverse_edges(flat, np.array([[0, 1, 2, 3]]))


# ---------------------------------------------------------------------------------------
# the origin: arrays relative to a point far away


def _random_tq(rng, n=3):
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), n, jitter=0.2, seed=4)
    A = rng.normal(size=(len(v), 4, 4))
    return TetraQuad(v, t, 0.5 * (A + np.swapaxes(A, 1, 2)))


@pytest.mark.parametrize("offset", [1e-3, 7.5, 1e6, 1e12])
def test_the_origin_moves_the_field_without_touching_its_arrays(rng, offset):
    base = _random_tq(rng)
    origin = np.array([offset, -0.5 * offset, 0.25 * offset])
    far = TetraQuad(base.vertices, base.tets, base.quadrics, {}, origin)
    assert far.has_origin and not base.has_origin
    np.testing.assert_array_equal(far.vertices, base.vertices)
    x = rng.uniform(-0.9, 0.9, (300, 3))
    p = x + origin  # the points of the far TetraQuad's coordinates
    x_seen = p - origin  # what it evaluates: x up to the rounding of p
    ids = base.locate(x_seen)
    np.testing.assert_array_equal(far.locate(p), ids)
    np.testing.assert_array_equal(far.field(p), base.field(x_seen))
    np.testing.assert_array_equal(far.gradient(p), base.gradient(x_seen))
    np.testing.assert_array_equal(far.barycentric(p, ids), base.barycentric(x_seen, ids))
    lo, hi = far.bounds()
    np.testing.assert_array_equal(lo, base.vertices.min(0) + origin)
    np.testing.assert_array_equal(far.positions(), base.vertices + origin)
    assert far.diagonal() == base.diagonal()
    view = far.at_origin()
    assert not view.has_origin and view.vertices is far.vertices
    np.testing.assert_array_equal(view.field(x), base.field(x))
    copy = far.copy()
    np.testing.assert_array_equal(copy.origin, origin)
    assert copy.origin is not far.origin


def test_rebased_keeps_the_field(rng):
    tq = _random_tq(rng)
    moved = tq.rebased([0.3, -0.2, 0.1])
    np.testing.assert_array_equal(moved.origin, [0.3, -0.2, 0.1])
    np.testing.assert_allclose(moved.positions(), tq.vertices, atol=1e-15)
    p = rng.uniform(-0.9, 0.9, (200, 3))
    np.testing.assert_allclose(moved.field(p), tq.field(p), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(moved.gradient(p), tq.gradient(p), rtol=1e-12, atol=1e-12)
    back = moved.rebased(np.zeros(3))
    np.testing.assert_allclose(back.quadrics, tq.quadrics, atol=1e-13)
    assert tq.rebased(np.zeros(3)) is tq  # no change, no copy


def test_a_far_origin_keeps_what_folding_would_lose(rng):
    """A unit sphere 1e11 away: relative to its origin the field is the sphere's to
    float64 rounding; folded into the coordinates 1e11 away the same quadric is noise."""
    local = constant_tetraquad(q.sphere((0.0, 0.0, 0.0), 0.6), n=4)
    origin = np.array([1e11, 2e11, -3e11])
    far = TetraQuad(local.vertices, local.tets, local.quadrics, {}, origin)
    surface = rng.normal(size=(100, 3))
    surface *= 0.6 / np.linalg.norm(surface, axis=1, keepdims=True)
    inside = 0.5 * surface
    # the points themselves are rounded to 1.5e-5 at 1e11: the field sees that rounding
    assert np.abs(far.field(surface + origin)).max() < 1e-4
    assert (far.field(inside + origin) < -0.1).all()
    folded = far.rebased(np.zeros(3))
    assert np.abs(folded.field(surface + origin)).max() > 1.0


@pytest.mark.parametrize("origin, message", [
    ([0.0, 1.0], "origin must have shape (3,)"),
    ([np.nan, 0.0, 0.0], "origin contains NaN"),
    ([2e15, 0.0, 0.0], "vertices reach"),
    (["a", "b", "c"], "origin must be a real numeric array"),
])
def test_bad_origins_are_refused(rng, origin, message):
    base = _random_tq(rng, n=1)
    with pytest.raises(TetraQuadError, match=re.escape(message)):
        TetraQuad(base.vertices, base.tets, base.quadrics, {}, np.array(origin))
