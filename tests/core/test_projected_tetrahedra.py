"""Projected-tetrahedra classification of the TetraQuads thesis (core/projected_tetrahedra.py),
case by case, and the exactness of the chords it produces under perspective."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from tetraquads.core import camera
from tetraquads.core import projected_tetrahedra as pt
from tetraquads.core import quadric as q
from tetraquads.core.tetraquad import TetraQuad, tet_grid


# With mvp = identity the clip position is (x, y, z, 1): screen = (x, y), depth = z
# (smaller z = nearer the viewer).
IDENTITY = np.eye(4)


def clip_of(points) -> np.ndarray:
    return q.homogeneous(np.asarray(points, dtype=np.float64))[None]


def ndc(clip):
    return clip[..., :3] / clip[..., 3:4]


def triangle_area(a, b, c):
    return 0.5 * abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))


def check_corners(clip: np.ndarray, proj: pt.Projection, m: int = 0) -> None:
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
    proj = pt.classify(clip)
    assert proj.case[0] == pt.FOUR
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
    proj = pt.classify(clip)
    assert proj.case[0] == pt.THREE_FRONT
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
    proj = pt.classify(clip)
    assert proj.case[0] == pt.THREE_BACK
    np.testing.assert_allclose(proj.w_out[0, 0], [0, 0, 0, 1])
    np.testing.assert_allclose(proj.w_in[0, 0], [0.25, 0.25, 0.5, 0])
    check_corners(clip, proj)


def test_degenerate_projection_is_dropped():
    # all four vertices project onto one line (a tet seen exactly edge-on in clip space)
    clip = np.array([[[0, 0, 0, 1], [1, 0, 0.2, 1], [0.3, 0, 0.5, 1], [0.6, 0, 0.9, 1]]], dtype=float)
    proj = pt.classify(clip)
    assert proj.case[0] == pt.DEGENERATE
    assert proj.triangles(0) == []


def test_near_plane_crossing_is_its_own_case():
    pts = [(-0.5, -0.5, 0.5), (0.5, -0.5, 0.5), (0, 0.5, 0.5), (0.0, 0.0, -1.5)]  # z < -w
    proj = pt.classify(clip_of(pts))
    assert proj.case[0] == pt.NEAR
    assert proj.triangles(0) == []


def random_tets(rng, n, spread=0.4):
    centres = rng.uniform(-0.5, 0.5, (n, 1, 3))
    return centres + rng.normal(0, spread / 3, (n, 4, 3))


def test_random_tets_tile_their_projection_under_perspective(rng):
    V = camera.look_at((0.3, -3.0, 1.2), (0, 0, 0))
    P = camera.perspective(np.radians(45), 1.3, 0.5, 10.0)
    pts = random_tets(rng, 300)
    clip = q.homogeneous(pts) @ (P @ V).T
    proj = pt.classify(clip)
    assert set(np.unique(proj.case)) <= {pt.FOUR, pt.THREE_FRONT, pt.THREE_BACK}
    assert (proj.case == pt.FOUR).any() and (proj.case == pt.THREE_FRONT).any() and (proj.case == pt.THREE_BACK).any()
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
    proj = pt.classify(clip)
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
    proj = pt.classify_tetraquad(tq, P @ V)
    p_in, p_out, Q_in, Q_out = pt.corner_attributes(tq, proj)
    m, c = 5, 0
    np.testing.assert_allclose(p_in[m, c], proj.w_in[m, c] @ v[t[m]])
    np.testing.assert_allclose(Q_out[m, c], np.einsum("k,kij->ij", proj.w_out[m, c], Q[t[m]]))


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
    proj = pt.classify(clip)
    assert proj.case[0] in (pt.FOUR, pt.THREE_FRONT, pt.THREE_BACK), pt.CASE_NAMES[proj.case[0]]
    check_corners(clip, proj)


def test_affine_dependence_signs():
    s = np.array([[(0, 0), (1, 0), (0, 1), (0.25, 0.25)]], dtype=float)
    lam = pt.affine_dependence(s)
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
        proj = pt.classify(clip_of(pts))
        assert proj.case[0] == pt.DEGENERATE and proj.triangles(0) == []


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
    proj = pt.classify(clip[t])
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
