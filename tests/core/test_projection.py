"""Projected-tetrahedra classification (core/projection.py), case by case, and the
exactness of the chords it produces under perspective."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from tetraquads.core import camera
from tetraquads.core import projection as pr
from tetraquads.core import quadric as q
from tetraquads.core.tetraquad import TetraQuad, constant_tetraquad, tet_grid

# With mvp = identity the clip position is (x, y, z, 1): screen = (x, y), depth = z
# (smaller z = nearer the viewer).
IDENTITY = np.eye(4)


def clip_of(points) -> np.ndarray:
    return q.homogeneous(np.asarray(points, dtype=np.float64))[None]


def ndc(clip):
    return clip[..., :3] / clip[..., 3:4]


def triangle_area(a, b, c):
    return 0.5 * abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))


def check_corners(clip: np.ndarray, proj: pr.Projection, m: int = 0) -> None:
    """Independent checks of one tet's corners: in/out project to the same screen point,
    in is nearer, both lie on the tet (weights ≥ 0, sum 1), and the triangles tile the
    projected convex hull without overlap."""
    c = clip[m]
    tris = proj.triangles(m)
    total = 0.0
    for tri in tris:
        screen = []
        for w_in, w_out in tri:
            assert np.all(w_in >= -1e-12) and np.all(w_out >= -1e-12)
            assert w_in.sum() == pytest.approx(1.0) and w_out.sum() == pytest.approx(1.0)
            a, b = ndc(w_in @ c), ndc(w_out @ c)
            np.testing.assert_allclose(a[:2], b[:2], atol=1e-12)
            assert a[2] <= b[2] + 1e-12
            screen.append(a[:2])
        total += triangle_area(*screen)
    hull = ConvexHull(ndc(c)[:, :2])
    assert total == pytest.approx(hull.volume, rel=1e-9)


def test_four_triangles_crossing_edges():
    # edge 0-1 along x at depth 0 (nearer), edge 2-3 along y at depth 0.5
    pts = [(-0.5, 0, 0), (0.5, 0, 0), (0, -0.5, 0.5), (0, 0.5, 0.5)]
    clip = clip_of(pts)
    proj = pr.classify(clip)
    assert proj.case[0] == pr.FOUR
    assert len(proj.triangles(0)) == 4
    # centre corner: c_in = midpoint of edge 0-1, c_out = midpoint of edge 2-3
    np.testing.assert_allclose(proj.w_in[0, 0], [0.5, 0.5, 0, 0])
    np.testing.assert_allclose(proj.w_out[0, 0], [0, 0, 0.5, 0.5])
    # lowest vertex first (vertex 2 at y = -0.5), then counter-clockwise: 1, 3, 0
    assert proj.order[0].tolist() == [2, 1, 3, 0]
    check_corners(clip, proj)


def test_three_triangles_inner_vertex_in_front():
    pts = [(-0.5, -0.5, 0.5), (0.5, -0.5, 0.5), (0, 0.5, 0.5), (0.0, 0.0, -0.5)]
    clip = clip_of(pts)
    proj = pr.classify(clip)
    assert proj.case[0] == pr.THREE_FRONT
    assert len(proj.triangles(0)) == 3
    assert proj.order[0, 2] == 3  # v3 after the sort is the inner vertex
    np.testing.assert_allclose(proj.w_in[0, 0], [0, 0, 0, 1])
    # partner: the point (0, 0) of the base triangle: barycentrics (1/4, 1/4, 1/2)
    np.testing.assert_allclose(proj.w_out[0, 0], [0.25, 0.25, 0.5, 0])
    assert not proj.corner_ok[0, 9:].any()  # the fourth triangle is dropped
    check_corners(clip, proj)


def test_three_triangles_inner_vertex_behind():
    pts = [(-0.5, -0.5, 0.0), (0.5, -0.5, 0.0), (0, 0.5, 0.0), (0.0, 0.0, 0.8)]
    clip = clip_of(pts)
    proj = pr.classify(clip)
    assert proj.case[0] == pr.THREE_BACK
    np.testing.assert_allclose(proj.w_out[0, 0], [0, 0, 0, 1])
    np.testing.assert_allclose(proj.w_in[0, 0], [0.25, 0.25, 0.5, 0])
    check_corners(clip, proj)


def test_degenerate_projection_is_dropped():
    # all four vertices project onto one line (a tet seen exactly edge-on in clip space)
    clip = np.array([[[0, 0, 0, 1], [1, 0, 0.2, 1], [0.3, 0, 0.5, 1], [0.6, 0, 0.9, 1]]], dtype=float)
    proj = pr.classify(clip)
    assert proj.case[0] == pr.DEGENERATE
    assert proj.triangles(0) == []


def test_near_plane_crossing_is_its_own_case():
    pts = [(-0.5, -0.5, 0.5), (0.5, -0.5, 0.5), (0, 0.5, 0.5), (0.0, 0.0, -1.5)]  # z < -w
    proj = pr.classify(clip_of(pts))
    assert proj.case[0] == pr.NEAR
    assert proj.triangles(0) == []


def random_tets(rng, n, spread=0.4):
    centres = rng.uniform(-0.5, 0.5, (n, 1, 3))
    return centres + rng.normal(0, spread / 3, (n, 4, 3))


def test_random_tets_tile_their_projection_under_perspective(rng):
    V = camera.look_at((0.3, -3.0, 1.2), (0, 0, 0))
    P = camera.perspective(np.radians(45), 1.3, 0.5, 10.0)
    pts = random_tets(rng, 300)
    clip = q.homogeneous(pts) @ (P @ V).T
    proj = pr.classify(clip)
    assert set(np.unique(proj.case)) <= {pr.FOUR, pr.THREE_FRONT, pr.THREE_BACK}
    assert (proj.case == pr.FOUR).any() and (proj.case == pr.THREE_FRONT).any() and (proj.case == pr.THREE_BACK).any()
    for m in range(len(pts)):
        check_corners(clip, proj, m)


def test_chords_are_exact_pixel_rays_under_perspective(rng):
    """Interpolating p_in perspective-correctly and p_out with the 1/w trick over each
    screen triangle gives exactly the ray/tet clipping of that pixel's ray."""
    V = camera.look_at((0.5, -2.5, 1.0), (0, 0, 0))
    P = camera.perspective(np.radians(50), 1.0, 0.3, 8.0)
    MVP = P @ V
    pts = random_tets(rng, 60, spread=0.8)
    clip = q.homogeneous(pts) @ MVP.T
    proj = pr.classify(clip)
    inv = np.linalg.inv(MVP)
    for m in range(len(pts)):
        c = clip[m]
        E = np.linalg.inv((pts[m, 1:] - pts[m, 0]).T)
        for tri in proj.triangles(m):
            w_in = np.array([a for a, _ in tri])
            w_out = np.array([b for _, b in tri])
            cl_in = w_in @ c  # (3,4) clip of the corners' p_in
            s = cl_in[:, :2] / cl_in[:, 3:]
            w_o = w_out @ c[:, 3]
            b = rng.dirichlet((2, 2, 2))  # screen-space barycentrics of a pixel
            pix = b @ s
            # perspective-correct (smooth) interpolation of p_in
            k = b / cl_in[:, 3]
            p_in = (k / k.sum()) @ (w_in @ pts[m])
            # no_perspective interpolation of p_out / w_out and 1 / w_out
            p_out = (b @ ((w_out @ pts[m]) / w_o[:, None])) / (b @ (1.0 / w_o))
            # reference: the pixel's ray clipped by the tet
            near = inv @ np.array([*pix, -1, 1])
            far = inv @ np.array([*pix, 1, 1])
            r0, r1 = near[:3] / near[3], far[:3] / far[3]
            l0 = E @ (r0 - pts[m, 0])
            l1 = E @ (r1 - pts[m, 0])
            l0 = np.array([1 - l0.sum(), *l0])
            l1 = np.array([1 - l1.sum(), *l1])
            d = l1 - l0
            s_in = max(-l0[i] / d[i] for i in range(4) if d[i] > 0)
            s_out = min(-l0[i] / d[i] for i in range(4) if d[i] < 0)
            scale = np.linalg.norm(r1 - r0)
            np.testing.assert_allclose(p_in, r0 + s_in * (r1 - r0), atol=1e-9 * scale)
            np.testing.assert_allclose(p_out, r0 + s_out * (r1 - r0), atol=1e-9 * scale)


def test_corner_attributes_interpolate_the_quadrics(rng):
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 2, jitter=0.1)
    Q = q.unpack(rng.normal(size=(len(v), 10)))
    tq = TetraQuad(v, t, Q)
    V = camera.look_at((2.0, -3.0, 1.5), (0, 0, 0))
    P = camera.perspective(np.radians(40), 1.0, 0.5, 10.0)
    proj = pr.classify_tetraquad(tq, P @ V)
    p_in, p_out, Q_in, Q_out = pr.corner_attributes(tq, proj)
    m, c = 5, 0
    np.testing.assert_allclose(p_in[m, c], proj.w_in[m, c] @ v[t[m]])
    np.testing.assert_allclose(Q_out[m, c], np.einsum("k,kij->ij", proj.w_out[m, c], Q[t[m]]))


# ---------------------------------------------------------------------------------------
# culling


def test_bernstein_coefficients_reproduce_the_field(rng):
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 2, jitter=0.2)
    Q = q.unpack(rng.normal(size=(len(v), 10)))
    tq = TetraQuad(v, t, Q)
    S = pr.bernstein_coefficients(v, t, Q)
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
    assert len(pr.BERNSTEIN_INDICES) == 20 and list(pr.BERNSTEIN_INDICES) == sorted(set(pr.BERNSTEIN_INDICES))
    S = pr.packed_bernstein(tq.vertices, tq.tets, tq.quadrics)
    assert S.shape == (tq.n_tets, 20)
    full = pr.bernstein_coefficients(tq.vertices, tq.tets, tq.quadrics)
    for n, (i, j, k) in enumerate(pr.BERNSTEIN_INDICES):
        np.testing.assert_array_equal(S[:, n], full[:, i, j, k])
    lam = rng.dirichlet(np.ones(4), size=tq.n_tets)
    p = np.einsum("mi,mid->md", lam, tq.vertices[tq.tets])
    np.testing.assert_allclose(pr.bernstein_field(S, lam), tq.field(p, np.arange(tq.n_tets)), rtol=1e-10, atol=1e-12)
    # gradient: ∂C/∂λ_i = 3 Σ_jk S_ijk λ_j λ_k, ∇C = Σ_i (∂C/∂λ_i) ∇λ_i
    dC = 3.0 * np.einsum("mijk,mj,mk->mi", full, lam, lam)
    P = tq.vertices[tq.tets]
    G = np.linalg.inv(np.swapaxes(P[:, 1:] - P[:, :1], 1, 2))
    grad = np.einsum("mi,mid->md", dC[:, 1:] - dC[:, :1], G)
    np.testing.assert_allclose(grad, tq.gradient(p, np.arange(tq.n_tets)), rtol=1e-9, atol=1e-10)


def test_culling_keeps_every_tet_with_a_sign_change(rng):
    tq = constant_tetraquad(q.sphere((0.05, 0, 0), 0.6), n=8, jitter=0.2)
    keep = pr.may_contain_surface(tq.vertices, tq.tets, tq.quadrics)
    lam = rng.dirichlet((1, 1, 1, 1), size=(200,))
    pts = np.einsum("sk,mkd->msd", lam, tq.vertices[tq.tets])  # 200 samples per tet
    dist = np.linalg.norm(pts - [0.05, 0, 0], axis=2) - 0.6
    crosses = (dist.min(axis=1) < 0) & (dist.max(axis=1) > 0)
    assert keep[crosses].all()
    # tets far from the sphere are culled: a band remains
    centre_dist = np.abs(np.linalg.norm(tq.vertices[tq.tets].mean(axis=1) - [0.05, 0, 0], axis=1) - 0.6)
    assert not keep[centre_dist > 0.6].any()
    assert 0.05 < keep.mean() < 0.6


# ---------------------------------------------------------------------------------------
# boundary cases: a vertex on an edge of (or onto another vertex of) the others'
# triangle covers a non-zero area and must not be dropped


BOUNDARY_CASES = {
    # v3 exactly on the hull edge between two others (a face seen edge-on)
    "vertex_on_far_edge": [(-0.5, -0.5, 0.0), (0.5, -0.5, 0.0), (0, 0.5, 0.0), (0.25, 0.0, 0.5)],
    # on the hull edge through the lowest vertex, first and last in angle
    "vertex_on_first_ray": [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0.5, 0, 0.5)],
    "vertex_on_last_ray": [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0.5, -0.5)],
    # the nearer collinear vertex listed first
    "vertex_on_first_ray_near_first": [(0, 0, 0), (0.5, 0, 0.5), (1, 0, 0), (0, 1, 0)],
    # an edge parallel to the view ray: two projections coincide
    "coincident_with_lowest": [(0, 0, 0), (0, 0, 0.7), (1, 0.2, 0), (0.3, 1, 0)],
    "coincident_pair": [(-0.5, -0.5, 0.0), (0.5, -0.5, 0.0), (0, 0.5, 0.0), (0, 0.5, 0.7)],
    # three vertices collinear on screen with the middle one the fourth's partner
    "face_edge_on": [(0, 0, 0), (1, 0, 0.3), (0.5, 0, 0.8), (0.3, 0.6, 0.2)],
    # the crossing of v1v3 and v2v4 at an end point (t = 1): v3 on segment v2v4
    "crossing_at_end": [(0, -1, 0), (1, 0, 0.4), (0, 0.5, 0.2), (-1, 0, -0.3)],
}


@pytest.mark.parametrize("name", list(BOUNDARY_CASES))
@pytest.mark.parametrize("flip", [False, True])
def test_boundary_projections_tile_their_hull(name, flip):
    pts = np.asarray(BOUNDARY_CASES[name], dtype=float)
    if flip:  # the mirror image and another vertex order
        pts = pts[::-1] * [-1, 1, 1]
    clip = clip_of(pts)
    proj = pr.classify(clip)
    assert proj.case[0] in (pr.FOUR, pr.THREE_FRONT, pr.THREE_BACK), pr.CASE_NAMES[proj.case[0]]
    check_corners(clip, proj)


def test_affine_dependence_signs():
    s = np.array([[(0, 0), (1, 0), (0, 1), (0.25, 0.25)]], dtype=float)
    lam = pr.affine_dependence(s)
    np.testing.assert_allclose(lam.sum(), 0, atol=1e-15)
    np.testing.assert_allclose(lam[0] @ s[0], 0, atol=1e-15)
    # the inner vertex has the sign of its own; |λ_i| / 2 = area of the other three
    assert np.sign(lam[0]).tolist() in ([1, 1, 1, -1], [-1, -1, -1, 1])
    assert abs(lam[0, 3]) / 2 == pytest.approx(0.5)


def test_only_zero_area_is_degenerate():
    cases = [
        [(0, 0, 0), (0, 0, 1), (0, 0, 2), (0, 0, 3)],  # all on the view ray
        [(0, 0, 0), (0, 0, 1), (1, 1, 0), (1, 1, 1)],  # two coincident pairs
        [(0, 0, 0), (1, 1, 0.2), (2, 2, 0.1), (0.5, 0.5, 0.9)],  # one screen line
    ]
    for pts in cases:
        proj = pr.classify(clip_of(pts))
        assert proj.case[0] == pr.DEGENERATE and proj.triangles(0) == []


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _box_chord(p0, d, lo, hi):
    """Length of the segment p0 + s d, s ∈ [0, 1], inside the box [lo, hi] (slab test)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (np.asarray(lo) - p0) / d
        b = (np.asarray(hi) - p0) / d
    s0 = np.clip(np.nanmax(np.minimum(a, b), axis=-1), 0, 1)
    s1 = np.clip(np.nanmin(np.maximum(a, b), axis=-1), 0, 1)
    return np.maximum(s1 - s0, 0) * np.linalg.norm(d, axis=-1)


AXIS_CAMERAS = {
    "persp_y": (lambda: camera.look_at((0.0, -6.0, 3.0), (0, 0, 3.0)), lambda: camera.perspective(np.radians(40), 1.0, 1.0, 20.0)),
    "persp_x": (lambda: camera.look_at((6.0, 0.0, 3.0), (0, 0, 3.0)), lambda: camera.perspective(np.radians(40), 1.0, 1.0, 20.0)),
    "persp_z": (lambda: camera.look_at((0.0, 0.0, 9.0), (0, 0, 3.0), up=(0, 1, 0)), lambda: camera.perspective(np.radians(40), 1.0, 1.0, 20.0)),
    "persp_diag": (lambda: camera.look_at((4.0, -4.0, 3.0), (0, 0, 3.0)), lambda: camera.perspective(np.radians(40), 1.0, 1.0, 20.0)),
    "ortho_y": (lambda: camera.look_at((0.0, -6.0, 3.0), (0, 0, 3.0)), lambda: camera.orthographic(1.3, 1.0, 1.0, 20.0)),
    "ortho_z": (lambda: camera.look_at((0.0, 0.0, 9.0), (0, 0, 3.0), up=(0, 1, 0)), lambda: camera.orthographic(1.3, 1.0, 1.0, 20.0)),
    "ortho_diag": (lambda: camera.look_at((4.0, -4.0, 3.0), (0, 0, 3.0)), lambda: camera.orthographic(1.6, 1.0, 1.0, 20.0)),
}


@pytest.mark.parametrize("name", list(AXIS_CAMERAS))
def test_axis_aligned_grid_projections_tile_every_ray(name, rng):
    """Kuhn grid (no jitter) seen along an axis or a face diagonal: many tets have edges
    or faces parallel to the rays.  For pixel rays through the grid, the chords of all
    projected triangles covering the pixel add up to the ray's length inside the box —
    no gaps (dropped tets) and no overlaps."""
    lo, hi = (-1, -1, 2), (1, 1, 4)
    v, t = tet_grid(lo, hi, 4, jitter=0.0)
    view, projm = AXIS_CAMERAS[name][0](), AXIS_CAMERAS[name][1]()
    mvp = projm @ view
    clip = q.homogeneous(v) @ mvp.T
    proj = pr.classify(clip[t])
    # pixels: random screen points, plus ones on the projected grid lines
    pix = rng.uniform(-0.6, 0.6, (600, 2))
    inv = np.linalg.inv(mvp)
    near = np.c_[pix, -np.ones(len(pix)), np.ones(len(pix))] @ inv.T
    far = np.c_[pix, np.ones(len(pix)), np.ones(len(pix))] @ inv.T
    r0, r1 = near[:, :3] / near[:, 3:], far[:, :3] / far[:, 3:]
    expected = _box_chord(r0, r1 - r0, lo, hi)
    assert (expected > 0).mean() > 0.5
    total = np.zeros(len(pix))
    c = clip[t]
    for tri in range(4):
        k = slice(3 * tri, 3 * tri + 3)
        ok = proj.corner_ok[:, 3 * tri]
        w_in, w_out = proj.w_in[ok, k], proj.w_out[ok, k]  # (m, 3, 4)
        cm, vm = c[ok], v[t[ok]]
        cl_in = np.einsum("mck,mkj->mcj", w_in, cm)
        s = cl_in[..., :2] / cl_in[..., 3:]
        # screen barycentrics of every pixel in every triangle (m, P, 3)
        d = _cross2(s[:, 1] - s[:, 0], s[:, 2] - s[:, 0])
        live = np.abs(d) > 1e-14
        dd = np.where(live, d, 1.0)[:, None]
        e1 = s[:, None, 1] - pix[None]
        e2 = s[:, None, 2] - pix[None]
        e0 = s[:, None, 0] - pix[None]
        b0 = _cross2(e1, e2) / dd
        b1 = _cross2(e2, e0) / dd
        b2 = 1 - b0 - b1
        b = np.stack([b0, b1, b2], -1)
        inside = live[:, None] & (b > 0).all(-1)
        kk = b / cl_in[:, None, :, 3]
        kk /= kk.sum(-1, keepdims=True)
        p_in = np.einsum("mpc,mck,mkd->mpd", kk, w_in, vm)
        w_o = np.einsum("mck,mk->mc", w_out, cm[..., 3])
        # p_out / w_out and 1 / w_out are screen-affine
        p_out = np.einsum("mpc,mcd->mpd", b, np.einsum("mck,mkd->mcd", w_out, vm) / w_o[..., None])
        p_out /= np.einsum("mpc,mc->mp", b, 1.0 / w_o)[..., None]
        total += np.where(inside, np.linalg.norm(p_out - p_in, axis=-1), 0.0).sum(axis=0)
    np.testing.assert_allclose(total, expected, atol=1e-9)


# ---------------------------------------------------------------------------------------
# back-facing culling data


def test_gradient_hull_holds_the_gradient(rng):
    """∇C at points of the tet is a non-negative combination of the 10 hull vectors."""
    from scipy.optimize import nnls

    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 6, jitter=0.2, seed=2)
    base = q.pack(q.ellipsoid((0.05, 0.0, -0.05), (0.75, 0.6, 0.65)))
    k = base + 0.05 * rng.normal(size=(len(v), 10))
    tq = TetraQuad(v, t, q.unpack(k))
    ids = np.flatnonzero(pr.may_contain_surface(tq.vertices, tq.tets, tq.quadrics))[:60]
    hull = pr.gradient_hull(tq.vertices, tq.tets[ids], tq.quadrics)
    assert hull.shape == (len(ids), 10, 3)
    np.testing.assert_allclose(np.linalg.norm(hull, axis=2), 1.0, rtol=1e-5)
    lam = rng.dirichlet((1, 1, 1, 1), size=(len(ids), 5))
    p = np.einsum("msk,mkd->msd", lam, tq.vertices[tq.tets[ids]])
    g = tq.gradient(p.reshape(-1, 3), np.repeat(ids, 5), mode="exact").reshape(len(ids), 5, 3)
    for m in range(len(ids)):
        for s in range(5):
            w, resid = nnls(hull[m].T.astype(np.float64), g[m, s])
            assert resid <= 1e-5 * np.linalg.norm(g[m, s])


@pytest.mark.parametrize("int64_keys", [True, False])
def test_faces_met_once_are_the_boundary(int64_keys, rng):
    from tetraquads.core.tetrahedralize import boundary_faces

    v, t = tet_grid((0, 0, 0), (1, 1, 1), 3, jitter=0.1, seed=1)
    t = t[rng.permutation(len(t))]
    m, f = pr.faces_met_once(t, int64_keys=int64_keys)
    faces = np.sort(np.stack([np.delete(t[mm], ff) for mm, ff in zip(m, f)]), axis=1)
    uniq, counts = boundary_faces(t)
    np.testing.assert_array_equal(np.unique(faces, axis=0), uniq[counts == 1])
    assert len(faces) == (counts == 1).sum() == 6 * 2 * 3 * 3  # 2 triangles per cell face


def test_positive_on_boundary():
    tq = constant_tetraquad(q.sphere((0, 0, 0), 0.6), n=5, jitter=0.1)
    assert pr.positive_on_boundary(tq.vertices, tq.tets, tq.quadrics)
    neg = TetraQuad(tq.vertices, tq.tets, -tq.quadrics)  # C < 0 outside
    assert not pr.positive_on_boundary(neg.vertices, neg.tets, neg.quadrics)
    big = constant_tetraquad(q.sphere((0, 0, 0), 1.2), n=5, jitter=0.0)  # pokes out of the box
    assert not pr.positive_on_boundary(big.vertices, big.tets, big.quadrics)


@pytest.mark.parametrize("eye", [(0.3, -3.0, 1.2, 1.0), (0.0, 0.6, -0.8, 0.0), (0.62, 0.05, 0.0, 1.0)])
def test_facing_away_means_c_rises_along_every_ray(rng, eye):
    tq = constant_tetraquad(q.sphere((0.05, 0, 0), 0.6), n=8, jitter=0.2)
    ids = np.flatnonzero(pr.may_contain_surface(tq.vertices, tq.tets, tq.quadrics))
    P = tq.vertices[tq.tets[ids]]
    centres = P.mean(axis=1)
    radii = np.linalg.norm(P - centres[:, None], axis=2).max(axis=1)
    hull = pr.gradient_hull(tq.vertices, tq.tets[ids], tq.quadrics)
    away = pr.facing_away(centres, radii, hull, np.asarray(eye))
    assert 0.2 < away.mean() < 0.8  # about the far half of the band
    lam = rng.dirichlet((1, 1, 1, 1), size=(len(ids), 20))
    p = np.einsum("msk,mkd->msd", lam, P)
    e = np.asarray(eye)
    d = p - e[:3] if e[3] else np.broadcast_to(e[:3], p.shape)
    g = tq.gradient(p.reshape(-1, 3), np.repeat(ids, 20), mode="exact").reshape(p.shape)
    slope = np.einsum("msd,msd->ms", g, d)
    assert (slope[away] > 0).all()
    if np.linalg.norm(e[:3]) > 2.0 or e[3] == 0.0:
        assert (slope[~away] < 0).any(axis=1).mean() > 0.5  # the kept ones mostly face the eye somewhere
    else:  # an eye in the band: the tets around it are kept, farther ones still culled
        around = np.linalg.norm(centres - e[:3], axis=1) <= radii
        assert around.any() and not away[around].any() and away.mean() > 0.1


@pytest.mark.parametrize("shape", ["blob", "flat", "one_tet"])
def test_covering_hull_holds_every_point_with_its_margin(shape, rng):
    """The cover of the screen passes: a closed mesh wound outward whose every face
    plane has each point at least ``margin`` inside (so its projection holds theirs with
    room for rounding), and no farther out than the margin's cube allows."""
    if shape == "blob":
        pts = rng.normal(size=(2000, 3)) * [1.0, 2.0, 0.5]
    elif shape == "flat":  # coplanar points: no volume of their own
        pts = np.c_[rng.uniform(-1, 1, size=(50, 2)), np.zeros(50)]
    else:
        pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    margin = 1e-3
    v, f = pr.covering_hull(pts, margin)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    # signed distance of every point to every face plane (outward normals): <= -margin
    dist = np.einsum("fd,pd->pf", n, pts) - np.einsum("fd,fd->f", n, a)[None]
    assert dist.max() <= -margin * (1 - 1e-9)
    # closed and outward: the divergence theorem gives the hull's positive volume
    volume = np.einsum("fd,fd->f", a, np.cross(b, c)).sum() / 6.0
    expect = ConvexHull(v).volume
    assert volume == pytest.approx(expect, rel=1e-9)
    # every edge shared by exactly two faces, in opposite directions
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len({tuple(e) for e in edges}) == len(edges)
    assert {tuple(e) for e in edges} == {tuple(e[::-1]) for e in edges}
    # not looser than the margin: every hull vertex within margin·√3 of a point's cube
    nearest = np.abs(v[:, None, :] - pts[None]).max(axis=2).min(axis=1)
    assert nearest.max() <= margin * (1 + 1e-9)


def _selected(v, t, keep, Q):
    """The TetraQuad of the tets ``keep`` of a grid (vertices renumbered)."""
    t = t[keep]
    used, local = np.unique(t, return_inverse=True)
    return TetraQuad(v[used], local.reshape(t.shape), Q[used])


def _constant_field(n_vertices, value):
    """Per-vertex quadrics with only the constant term: C = Σ λ_i value_i."""
    Q = np.zeros((n_vertices, 4, 4))
    Q[:, 3, 3] = value
    return Q


def test_first_entries_positive_accepts_a_band_around_a_closed_surface():
    """A band of tets around a sphere: C > 0 on its outer boundary, C < 0 on its inner one
    (reached only after crossing the surface): accepted, although C is not positive on
    the whole boundary; negated (C < 0 outside) or cut open, refused."""
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 14, jitter=0.15, seed=3)
    r = np.linalg.norm(v[t].mean(axis=1), axis=1)
    band = (r > 0.4) & (r < 0.95)
    Q = np.broadcast_to(q.sphere((0.02, -0.01, 0.03), 0.7), (len(v), 4, 4)).copy()
    tq = _selected(v, t, band, Q)
    faces, sign = pr.boundary_face_signs(tq.vertices, tq.tets, tq.quadrics)
    assert (sign > 0).any() and (sign < 0).any() and not (sign == 0).any()
    assert not pr.positive_on_boundary(tq.vertices, tq.tets, tq.quadrics)
    assert pr.first_entries_positive(tq.vertices, tq.tets, tq.quadrics)
    assert not pr.first_entries_positive(tq.vertices, tq.tets, -tq.quadrics)
    cut = _selected(v, t, band & (v[t].mean(axis=1)[:, 2] > 0.1), Q)  # the surface leaves the band
    assert not pr.first_entries_positive(cut.vertices, cut.tets, cut.quadrics)
    # the whole grid: one positive component, like positive_on_boundary
    full = _selected(v, t, np.ones(len(t), bool), Q)
    assert pr.positive_on_boundary(full.vertices, full.tets, full.quadrics)
    assert pr.first_entries_positive(full.vertices, full.tets, full.quadrics)


def test_first_entries_positive_reads_the_nesting_of_the_boundary():
    """Piecewise-linear fields from per-vertex constants on a block with a cavity: the
    cavity's boundary may be negative (a ray reaches it only through C = 0) but a
    separate block with C < 0 on its boundary is met first by some rays: refused."""
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 8, jitter=0.0)
    c = v[t].mean(axis=1)
    cavity = (np.abs(c) < 0.5).all(axis=1)
    value = np.where((np.abs(v) < 0.51).all(axis=1), -1.0, 1.0)  # −1 on the cavity's wall
    block = _selected(v, t, ~cavity, _constant_field(len(v), value))
    faces, sign = pr.boundary_face_signs(block.vertices, block.tets, block.quadrics)
    assert set(sign.tolist()) == {-1, 1}
    assert pr.first_entries_positive(block.vertices, block.tets, block.quadrics)
    # all +1: the cavity's wall positive too, fine
    plus = _selected(v, t, ~cavity, _constant_field(len(v), np.ones(len(v))))
    assert pr.first_entries_positive(plus.vertices, plus.tets, plus.quadrics)
    # the wall negative, the outside negative too: refused
    minus = _selected(v, t, ~cavity, _constant_field(len(v), -np.ones(len(v))))
    assert not pr.first_entries_positive(minus.vertices, minus.tets, minus.quadrics)
    # a second, separate block beside the first with C = −1 on its boundary: refused
    v2, t2 = tet_grid((1.5, -1, -1), (2.5, 1, 1), 3, jitter=0.0)
    both = TetraQuad(
        np.concatenate([block.vertices, v2]), np.concatenate([block.tets, t2 + len(block.vertices)]),
        np.concatenate([block.quadrics, _constant_field(len(v2), -np.ones(len(v2)))]),
    )
    assert not pr.first_entries_positive(both.vertices, both.tets, both.quadrics)
    # ... and accepted with C = +1 there
    both.quadrics[len(block.vertices):, 3, 3] = 1.0
    assert pr.first_entries_positive(both.vertices, both.tets, both.quadrics)


def test_chunked_culling_on_threads_matches_one_chunk(rng):
    """The culling computations over many small chunks (run on threads) give the same
    bits as one chunk on the calling thread; a failing chunk raises."""
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 3, jitter=0.2, seed=2)
    Q = rng.normal(size=(len(v), 4, 4))
    Q = Q + np.swapaxes(Q, 1, 2)
    for fn in (pr.may_contain_surface, pr.packed_bernstein, pr.gradient_hull):
        np.testing.assert_array_equal(fn(v, t, Q, chunk=7), fn(v, t, Q, chunk=10**9))
    seen = []
    pr._over_chunks(45, 10, seen.append)
    assert sorted((p.start, p.stop) for p in seen) == [(0, 10), (10, 20), (20, 30), (30, 40), (40, 45)]

    def job(part):
        if part.start == 20:
            raise ValueError("chunk 20")

    with pytest.raises(ValueError, match="chunk 20"):
        pr._over_chunks(45, 10, job)


# ---------------------------------------------------------------------------------------
# where rays may start with the back-facing culling sound (the near plane in the box)


def _square(centre, half, normal_axis=1):
    """A small square (4, 3) around ``centre``, normal to axis ``normal_axis``."""
    a, b = [k for k in range(3) if k != normal_axis]
    out = np.tile(np.asarray(centre, dtype=np.float64), (4, 1))
    for row, (sa, sb) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
        out[row, a] += sa * half
        out[row, b] += sb * half
    return out


def _ray_starts(tq):
    low, _ = pr.bernstein_range(tq.vertices, tq.tets, tq.quadrics)
    return pr.RayStarts(*tq.bounds(), tq.vertices, tq.tets[low <= 0.0])


def test_bernstein_range_bounds_the_field(rng):
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 3, jitter=0.2, seed=4)
    Q = rng.normal(size=(len(v), 4, 4))
    Q = Q + np.swapaxes(Q, 1, 2)
    tq = TetraQuad(v, t, Q)
    low, high = pr.bernstein_range(v, t, Q, chunk=5)
    lam = rng.dirichlet(np.ones(4), size=(len(t), 50))
    packed = pr.packed_bernstein(v, t, Q)
    field = pr.bernstein_field(packed[:, None], lam)
    assert np.all(field >= low[:, None] - 1e-9) and np.all(field <= high[:, None] + 1e-9)
    # ... and the field at the tets' corners reaches neither bound from outside
    corner = tq.field(v[t].reshape(-1, 3)).reshape(-1, 4)
    assert np.all(corner.min(axis=1) >= low - 1e-9) and np.all(corner.max(axis=1) <= high + 1e-9)
    np.testing.assert_array_equal(pr.may_contain_surface(v, t, Q), (low <= 0) & (high >= 0))


def test_ray_starts_outside_a_ball_only():
    tq = constant_tetraquad(q.sphere((0.0, 0.0, 0.0), 0.6), n=8, jitter=0.15)
    starts = _ray_starts(tq)
    assert starts.plane_is_safe(_square((0.0, -0.97, 0.0), 0.01))  # in the box, outside the ball
    assert starts.plane_is_safe(_square((0.0, -1.5, 0.0), 0.3))  # outside the box
    assert not starts.plane_is_safe(_square((0.0, 0.0, 0.0), 0.01))  # in the ball
    assert not starts.plane_is_safe(_square((0.0, -0.6, 0.0), 0.01))  # on the sphere
    assert starts.plane_is_safe(_square((0.0, -0.97, 0.0), 0.6))  # wide, but its plane misses the ball
    assert not starts.plane_is_safe(_square((0.0, -0.9, 0.0), 0.5, normal_axis=0))  # reaching into it
    assert not starts.plane_is_safe(np.full((4, 3), np.nan))
    # a tilted plane: voxels it meets, not its whole bounding box
    tilted = np.array([[-0.95, -0.95, -0.2], [-0.2, -0.95, -0.95], [-0.2, -0.8, -0.95], [-0.95, -0.8, -0.2]])
    assert starts.plane_is_safe(tilted)


def test_ray_starts_refuse_the_hole_of_a_band():
    """A band around a sphere with a hollow inside (no tets there, C < 0 on the band's
    inner wall): a ray starting in the hollow meets C < 0 first, although no tet is
    there; outside the sphere, inside the band, it is safe."""
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 10, jitter=0.15, seed=5)
    r = np.linalg.norm(v[t].mean(axis=1), axis=1)
    t = t[(r > 0.35) & (r < 0.95)]
    used, local = np.unique(t, return_inverse=True)
    band = TetraQuad(v[used], local.reshape(t.shape), np.broadcast_to(q.sphere((0.0, 0, 0.0), 0.66), (len(used), 4, 4)).copy())
    assert pr.first_entries_positive(band.vertices, band.tets, band.quadrics)
    starts = _ray_starts(band)
    assert not starts.plane_is_safe(_square((0.02, 0.03, 0.0), 0.01))  # in the hollow
    assert not starts.plane_is_safe(_square((0.0, -0.5, 0.0), 0.01))  # in the band, inside the sphere
    assert starts.plane_is_safe(_square((0.0, -0.9, 0.0), 0.01))  # in the band, outside the sphere
    assert starts.plane_is_safe(_square((0.95, -0.95, 0.95), 0.01))  # a corner of the box, outside the band
    # with C > 0 everywhere (no tet where C may be <= 0) every start is safe, the
    # hollow too
    plus = TetraQuad(band.vertices, band.tets, np.broadcast_to(q.sphere((0.0, 0, 0.0), 0.1), (len(used), 4, 4)).copy())
    low, _ = pr.bernstein_range(plus.vertices, plus.tets, plus.quadrics)
    assert (low > 0).all()
    assert _ray_starts(plus).plane_is_safe(_square((0.02, 0.03, 0.0), 0.01))


def test_ray_starts_paint_every_touched_voxel(rng):
    """The painted boxes against a direct per-voxel check (random boxes, some past the
    grid): a voxel is marked exactly when a box touches it."""
    lo, hi = np.zeros(3), np.array([1.0, 0.5, 0.25])
    pts = rng.uniform(-0.1, 1.1, size=(40, 4, 3)) * hi
    pts = np.minimum(pts, pts[:, :1] + 0.1)  # small boxes
    v = pts.reshape(-1, 3)
    t = np.arange(len(v)).reshape(-1, 4)
    starts = pr.RayStarts(lo, hi, v, t, resolution=16)
    assert starts.shape == (16, 8, 4)
    box_lo, box_hi = pts.min(axis=1), pts.max(axis=1)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in starts.shape], indexing="ij"), axis=-1).reshape(-1, 3)
    cell_lo = lo + idx * starts.voxel
    cell_hi = cell_lo + starts.voxel
    touched = ((box_lo[None] <= cell_hi[:, None]) & (box_hi[None] >= cell_lo[:, None])).all(axis=2).any(axis=1)
    touched = touched.reshape(starts.shape)
    assert touched.any() and not touched.all()
    assert not (starts.safe & touched).any()  # every touched voxel is refused
    # untouched voxels next to the outside are safe (the box's own faces)
    free_face = ~touched[0]
    assert starts.safe[0][free_face].all()
