"""core.normals: the smooth gradient, its continuity across tet faces against the exact
gradient's jumps, and its agreement with the true normal of a fitted surface."""

from __future__ import annotations

import numpy as np
import pytest

from tetraquads.core import normals as nm
from tetraquads.core import quadric as q
from tetraquads.core.raycast import raycast
from tetraquads.core.tetraquad import TET_EDGES, TetraQuad, constant_tetraquad, tet_grid
from tetraquads.core.topology import faces_met_once, shared_faces


def varying_tq(seed=7):
    """Vertex quadrics that disagree: an ellipsoid plus position-dependent and random terms,
    on a jittered grid (the exact gradient jumps across every face the surface crosses)."""
    rng = np.random.default_rng(seed)
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 6, jitter=0.2, seed=3)
    base = q.pack(q.ellipsoid((0.05, 0.0, -0.05), (0.75, 0.6, 0.65)))
    A, B, C = (rng.normal(0, 1, 10) for _ in range(3))
    x, y, z = v.T
    k = base + 0.06 * (x[:, None] * A + y[:, None] * B + z[:, None] * C) + 0.02 * rng.normal(0, 1, (len(x), 10))
    return TetraQuad(v, t, q.unpack(k))


@pytest.fixture(scope="module")
def torus_fit():
    """A TetraQuad built from a torus mesh, and the torus's exact normal."""
    import trimesh

    from tetraquads.core.build import build_from_mesh
    from tetraquads.core.params import BuildParams

    R, r = 1.0, 0.42
    mesh = trimesh.creation.torus(major_radius=R, minor_radius=r, major_sections=128, minor_sections=48)
    params = BuildParams.from_dict(dict(samples=30_000, resolution=0.04, seed=0))
    tq = build_from_mesh(mesh.vertices, mesh.faces, params).tetraquad

    def normal(p):
        ring = p * [1.0, 1.0, 0.0]
        centre = R * ring / np.linalg.norm(ring, axis=1, keepdims=True)
        return nm.unit(p - centre)

    return tq, normal


def test_shared_faces_pair_the_interior_faces(rng):
    v, t = tet_grid((0, 0, 0), (1, 1, 1), 3, jitter=0.2, seed=2)
    m_a, f_a, m_b, f_b = shared_faces(t)
    corners = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    face_a = np.sort(t[m_a[:, None], corners[f_a]], axis=1)
    face_b = np.sort(t[m_b[:, None], corners[f_b]], axis=1)
    assert (face_a == face_b).all() and (m_a < m_b).all()
    assert 2 * len(m_a) + len(faces_met_once(t)[0]) == 4 * len(t)
    for keys in (True, False):
        assert all((x == y).all() for x, y in zip(shared_faces(t, int64_keys=keys), (m_a, f_a, m_b, f_b)))


def test_smooth_gradient_is_the_exact_one_where_tets_agree(rng):
    """One quadric everywhere: ∇C is one linear field, the recovery reproduces it."""
    Q = q.ellipsoid((0.1, -0.2, 0.05), (0.8, 0.6, 0.7))
    tq = constant_tetraquad(Q, n=5, jitter=0.2, seed=4)
    smooth = nm.SmoothGradient.of(tq)
    ids = rng.integers(0, tq.n_tets, 500)
    lam = rng.dirichlet(np.ones(4), 500)
    p = np.einsum("pk,pkd->pd", lam, tq.vertices[tq.tets[ids]])
    np.testing.assert_allclose(smooth.at(lam, ids), q.gradient(Q, p), atol=1e-11)


def test_smooth_gradient_interpolates_its_nodes(rng):
    tq = varying_tq()
    smooth = nm.SmoothGradient.of(tq)
    ids = rng.integers(0, tq.n_tets, 50)
    nodes = smooth.nodes(ids)
    for k in range(4):
        lam = np.zeros((50, 4))
        lam[:, k] = 1.0
        np.testing.assert_allclose(smooth.at(lam, ids), nodes[:, k], atol=1e-12)
    for e, (a, b) in enumerate(TET_EDGES):
        lam = np.zeros((50, 4))
        lam[:, [a, b]] = 0.5
        np.testing.assert_allclose(smooth.at(lam, ids), nodes[:, 4 + e], atol=1e-12)


def test_surface_points_on_faces_are_on_the_surface_and_both_faces():
    tq = varying_tq()
    p, a, b = nm.surface_points_on_faces(tq, per_face=3, seed=1)
    assert len(p) > 500
    assert np.abs(tq.field(p, a)).max() < 1e-9 and np.abs(tq.field(p, b)).max() < 1e-9
    for ids in (a, b):
        lam = tq.barycentric(p, ids)
        assert (lam >= -1e-9).all() and (np.abs(lam).min(axis=1) < 1e-9).all()  # on a face of each


def test_smooth_normal_is_continuous_where_the_exact_gradient_jumps():
    """The jump of each mode's normal across shared faces, at the same surface points:
    the smooth and blended normals agree from both sides to rounding, the exact gradient
    does not (it is discontinuous across faces)."""
    jumps = nm.normal_jumps(varying_tq(), per_face=3)
    assert len(jumps["exact"]) > 500
    assert np.median(jumps["exact"]) > 0.2 and np.percentile(jumps["exact"], 95) > 1.0
    bound = 1e-4  # degrees
    assert jumps["smooth"].max() < bound and jumps["blended"].max() < bound
    assert np.percentile(jumps["exact"], 25) > 100 * bound


def test_smooth_normal_is_continuous_on_a_fitted_surface(torus_fit):
    tq, _ = torus_fit
    jumps = nm.normal_jumps(tq, ("smooth", "exact"), per_face=2)
    assert len(jumps["exact"]) > 2000
    assert jumps["smooth"].max() < 1e-4
    assert np.median(jumps["exact"]) > 0.1


def test_smooth_normal_is_faithful_to_the_true_surface(torus_fit):
    """Against the torus's exact normal at points of the fitted zero set: the smooth
    normal about as close as the exact gradient, the blended-quadric one much farther."""
    tq, normal = torus_fit
    p, ids = nm.surface_points_in_tets(tq, per_tet=2, seed=2)
    smooth = nm.SmoothGradient.of(tq)
    off = {mode: nm.angles(nm.shading_normals(tq, p, ids, mode, smooth), normal(p)) for mode in nm.NORMAL_MODES}
    med = {mode: float(np.median(a)) for mode, a in off.items()}
    p95 = {mode: float(np.percentile(a, 95)) for mode, a in off.items()}
    assert med["smooth"] <= 1.25 * med["exact"] and p95["smooth"] <= 1.25 * p95["exact"], (med, p95)
    assert med["blended"] > 2.0 * med["smooth"], med
    # and close to the drawn surface's own normal, ∇C
    to_exact = nm.angles(nm.shading_normals(tq, p, ids, "smooth", smooth), tq.gradient(p, ids))
    assert np.median(to_exact) < 2.0 * med["exact"]


def test_shading_normals_refuses_an_unknown_mode():
    tq = constant_tetraquad(q.sphere((0, 0, 0), 0.5), n=2)
    with pytest.raises(ValueError, match="normal mode"):
        nm.shading_normals(tq, np.zeros((1, 3)), [0], "phong")


def test_raycast_gives_the_smooth_normal():
    from tetraquads.core import camera as cam

    tq = varying_tq()
    V, P = cam.look_at((0.6, -3.2, 1.4), (0, 0, 0)), cam.perspective(np.radians(40), 1.0, 1.0, 6.0)
    res = raycast(tq, V, P, 40, 40)
    hit = res.hit
    assert hit.sum() > 300
    expected = nm.shading_normals(tq, res.points[hit], res.tet[hit], "smooth")
    np.testing.assert_allclose(res.normal("smooth")[hit], expected, atol=1e-12)
    assert np.isnan(res.normal_smooth[~hit]).all()
    assert nm.angles(res.normal("smooth")[hit], res.normal("exact")[hit]).max() > 0.1


def test_image_seams_find_the_exact_gradients_jumps():
    """On the CPU reference's images: across tet boundaries the exact gradient's second
    differences are far above its own within a tet, the smooth normal's are not."""
    from tetraquads.core import camera as cam

    tq = varying_tq()
    V, P = cam.look_at((0.6, -3.2, 1.4), (0, 0, 0)), cam.perspective(np.radians(40), 1.0, 1.0, 6.0)
    res = raycast(tq, V, P, 120, 120)
    seams = {mode: nm.image_seams(res.normal(mode), res.tet, res.points) for mode in ("smooth", "exact")}
    across_exact, within_exact = seams["exact"]
    across_smooth, within_smooth = seams["smooth"]
    assert len(across_exact) > 500 and len(within_exact) > 500
    assert np.median(across_exact) > 3.0 * np.median(within_exact)
    assert np.median(across_smooth) < 0.5 * np.median(across_exact)
