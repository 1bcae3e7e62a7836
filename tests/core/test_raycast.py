"""core.raycast: the CPU reference ray caster, checked against analytic ray/quadric
intersections and against an independent march of the field C along each ray."""

from __future__ import annotations

import numpy as np
import pytest

from tetraquads.core import camera as cam
from tetraquads.core import quadric as q
from tetraquads.core import raycast as rc
from tetraquads.core.errors import TetraQuadError
from tetraquads.core.tetraquad import TetraQuad, constant_tetraquad, tet_grid

CENTER, RADIUS = np.array([0.1, -0.05, 0.08]), 0.62


@pytest.fixture(scope="module")
def sphere_tq():
    return constant_tetraquad(q.sphere(CENTER, RADIUS), n=6, jitter=0.2, seed=1)


def analytic_sphere(V, P, W, H, c=CENTER, r=RADIUS, far_root=False):
    """Nearest ray/sphere intersection from the near plane: (hit, points, disc)."""
    p_near, p_far, d = cam.pixel_rays(V, P, W, H)
    oc = p_near - c
    b = (oc * d).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - r * r)
    root = np.sqrt(np.maximum(disc, 0.0))
    s = np.where(-b - root >= 0, -b - root, -b + root) if not far_root else -b + root
    length = np.linalg.norm(p_far - p_near, axis=-1)
    hit = (disc > 0) & (s >= 0) & (s <= length)
    return hit, p_near + s[..., None] * d, disc


def check_against_sphere(res, V, P, W, H, **kw):
    hit, points, disc = analytic_sphere(V, P, W, H, **kw)
    assert res.hit.shape == (H, W)
    grazing = np.abs(disc) < 1e-9
    assert (res.hit == hit)[~grazing].all()
    assert hit.sum() > 50
    m = hit & res.hit
    np.testing.assert_allclose(res.points[m], points[m], atol=1e-10)
    np.testing.assert_allclose(res.depth[m], cam.window_depth(points[m], V, P), atol=1e-10)
    n = (points[m] - kw.get("c", CENTER)) / kw.get("r", RADIUS)
    np.testing.assert_allclose(res.normal_exact[m], n, atol=1e-9)
    np.testing.assert_allclose(res.normal_blended[m], n, atol=1e-9)
    return m


def check_no_hit_fill(res):
    miss = ~res.hit
    assert miss.any()
    assert (res.depth[miss] == 1.0).all() and (res.tet[miss] == -1).all()
    for a in (res.points, res.normal_exact, res.normal_blended):
        assert np.isnan(a[miss]).all() and np.isfinite(a[res.hit]).all()
    assert np.isnan(res.t[miss]).all()
    assert ((res.t[res.hit] >= 0) & (res.t[res.hit] <= 1)).all()
    assert ((res.depth[res.hit] > 0) & (res.depth[res.hit] < 1)).all()


def test_sphere_perspective(sphere_tq):
    W, H = 48, 36  # not square: rows and columns must not be swapped
    V, P = cam.frame_bounds(*sphere_tq.bounds(), aspect=W / H)
    res = rc.raycast(sphere_tq, V, P, W, H)
    check_against_sphere(res, V, P, W, H)
    check_no_hit_fill(res)
    # the hit tetrahedron contains the hit point
    m = res.hit
    lam = sphere_tq.barycentric(res.points[m], res.tet[m])
    assert (lam >= -1e-9).all()


def test_sphere_orthographic(sphere_tq):
    W, H = 40, 40
    V = cam.look_at((2.5, 1.0, -1.5), (0, 0, 0))
    P = cam.orthographic(0.9, 1.0, 0.5, 6.0)
    res = rc.raycast(sphere_tq, V, P, W, H)
    check_against_sphere(res, V, P, W, H)
    check_no_hit_fill(res)


def test_camera_inside_the_sphere_sees_its_far_side(sphere_tq):
    # rays start at the near plane inside C < 0: the first sign change is the exit
    W, H = 32, 32
    V = cam.look_at(CENTER + [0.1, 0.05, 0.0], CENTER + [1.0, 0.3, 0.2])
    P = cam.perspective(np.radians(60), 1.0, 0.01, 5.0)
    res = rc.raycast(sphere_tq, V, P, W, H)
    assert res.hit.all()
    check_against_sphere(res, V, P, W, H, far_root=True)


def test_camera_inside_the_tets_outside_the_sphere(sphere_tq):
    W, H = 32, 24
    V = cam.look_at((0.9, -0.9, 0.85), CENTER)
    P = cam.perspective(np.radians(70), W / H, 0.05, 5.0)
    res = rc.raycast(sphere_tq, V, P, W, H)
    check_against_sphere(res, V, P, W, H)


def test_sphere_cut_by_the_near_plane(sphere_tq):
    # the near plane slices through the sphere: the rays that start inside C < 0 see
    # the far side, the others the near side
    W, H = 32, 32
    eye = CENTER + np.array([0.0, -1.2, 0.0])
    V = cam.look_at(eye, CENTER)
    P = cam.orthographic(0.7, 1.0, 0.9, 4.0)
    res = rc.raycast(sphere_tq, V, P, W, H)
    hit, points, disc = analytic_sphere(V, P, W, H)
    inside_start = np.linalg.norm(cam.pixel_rays(V, P, W, H)[0] - CENTER, axis=-1) < RADIUS
    assert inside_start.any() and (~inside_start & hit).any()
    check_against_sphere(res, V, P, W, H)


def random_field_tq(seed=0, n=4):
    """Spatially varying quadrics (cross and linear terms): a bumpy closed surface."""
    rng = np.random.default_rng(seed)
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), n, jitter=0.2, seed=seed)
    base = q.ellipsoid((0.05, 0.0, -0.05), (0.7, 0.55, 0.6))
    A = rng.normal(scale=0.08, size=(len(v), 4, 4))
    Q = base + 0.5 * (A + np.swapaxes(A, 1, 2))
    return TetraQuad(v, t, Q)


def march_field(tq, p_near, p_far, samples=1500, bisections=45):
    """Independent oracle: sample C along each ray (tq.field with point location), take
    the first sign change from the near end, refine by bisection on tq.field."""
    lo, hi = tq.bounds()
    d = p_far - p_near
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (lo - p_near) / d
        t1 = (hi - p_near) / d
    s_lo = np.clip(np.nanmax(np.minimum(t0, t1), axis=1), 0, 1)
    s_hi = np.clip(np.nanmin(np.maximum(t0, t1), axis=1), 0, 1)
    shrink = 1e-9 * (s_hi - s_lo)
    s_lo, s_hi = s_lo + shrink, s_hi - shrink
    s_hi = np.where(s_hi > s_lo, s_hi, s_lo)
    rays = s_hi > s_lo
    p_near, d, s_lo, s_hi = p_near[rays], d[rays], s_lo[rays], s_hi[rays]
    u = np.linspace(0, 1, samples)
    s = s_lo[:, None] + u[None] * (s_hi - s_lo)[:, None]
    pts = p_near[:, None] + s[..., None] * d[:, None]
    C = tq.field(pts.reshape(-1, 3)).reshape(s.shape)
    pos = C > 0
    valid = np.isfinite(C)
    change = (pos[:, 1:] != pos[:, :-1]) & valid[:, 1:] & valid[:, :-1]
    hit = change.any(axis=1)
    k = np.argmax(change, axis=1)
    rows = np.arange(len(s))
    a, b = s[rows, k], s[rows, np.minimum(k + 1, samples - 1)]
    pa = pos[rows, k]
    for _ in range(bisections):
        mid = 0.5 * (a + b)
        cm = tq.field(p_near + mid[:, None] * d)
        same = (cm > 0) == pa
        a = np.where(same, mid, a)
        b = np.where(same, b, mid)
    hit_all = np.zeros(len(rays), bool)
    points_all = np.full((len(rays), 3), np.nan)
    hit_all[rays] = hit
    points_all[rays] = p_near + (0.5 * (a + b))[:, None] * d
    return hit_all, points_all


CAMERAS = [
    ("front", lambda tq: cam.frame_bounds(*tq.bounds(), direction=(0.3, -1.0, 0.2))),
    ("above", lambda tq: cam.frame_bounds(*tq.bounds(), direction=(-0.2, 0.4, 1.0))),
    ("inside", lambda tq: (cam.look_at((0.85, 0.8, -0.8), (0, 0, 0)), cam.perspective(np.radians(60), 1.0, 0.02, 4.0))),
]


@pytest.mark.parametrize("name, make", CAMERAS, ids=[c[0] for c in CAMERAS])
def test_varying_quadrics_match_a_march_of_the_field(name, make):
    tq = random_field_tq()
    W = H = 20
    V, P = make(tq)
    res = rc.raycast(tq, V, P, W, H)
    p_near, p_far, _ = cam.pixel_rays(V, P, W, H)
    hit, points = march_field(tq, p_near.reshape(-1, 3), p_far.reshape(-1, 3))
    hit, points = hit.reshape(H, W), points.reshape(H, W, 3)
    assert hit.sum() > 20
    assert (hit != res.hit).sum() <= 1  # a near-tangent ray may differ
    m = hit & res.hit
    np.testing.assert_allclose(res.points[m], points[m], atol=1e-8)
    np.testing.assert_allclose(res.depth[m], cam.window_depth(points[m], V, P), atol=1e-8)
    np.testing.assert_allclose(tq.field(res.points[m].reshape(-1, 3), res.tet[m]), 0.0, atol=1e-10)
    g = tq.gradient(res.points[m], res.tet[m], mode="exact")
    np.testing.assert_allclose(res.normal_exact[m], g / np.linalg.norm(g, axis=1, keepdims=True), atol=1e-10)
    gb = tq.gradient(res.points[m], res.tet[m], mode="blended")
    np.testing.assert_allclose(res.normal_blended[m], gb / np.linalg.norm(gb, axis=1, keepdims=True), atol=1e-10)
    angle = np.degrees(np.arccos(np.clip((res.normal_exact[m] * res.normal_blended[m]).sum(-1), -1, 1)))
    assert angle.max() > 0.5  # spatially varying quadrics: the two normals differ


def test_screen_space_culling_drops_no_candidate(monkeypatch):
    # the same picture when every tet is a candidate for every pixel
    tq = random_field_tq(seed=3, n=3)
    W, H = 16, 12
    for V, P in (
        cam.frame_bounds(*tq.bounds(), aspect=W / H),
        (cam.look_at((0.5, -0.6, 0.4), (0, 0.1, 0)), cam.perspective(np.radians(80), W / H, 0.05, 3.0)),
    ):
        fast = rc.raycast(tq, V, P, W, H)
        with monkeypatch.context() as mp:
            full = lambda clip, w, h: (np.zeros(len(clip), int), np.full(len(clip), w - 1), np.zeros(len(clip), int), np.full(len(clip), h - 1))  # noqa: E731
            mp.setattr(rc, "projected_bounds", full)
            slow = rc.raycast(tq, V, P, W, H)
        np.testing.assert_array_equal(fast.hit, slow.hit)
        np.testing.assert_array_equal(fast.depth, slow.depth)
        assert fast.hit.any()


def test_model_matrix_equals_transformed_tetraquad(rng):
    tq = random_field_tq(seed=5, n=3)
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    for mirror in (1.0, -1.0):
        M = np.eye(4)
        M[:3, :3] = R @ np.diag([1.3, 0.8, mirror * 1.1])
        M[:3, 3] = [0.4, -0.2, 1.0]
        Minv = np.linalg.inv(M)
        vw = tq.vertices @ M[:3, :3].T + M[:3, 3]
        Qw = Minv.T @ tq.quadrics @ Minv
        Qw = 0.5 * (Qw + np.swapaxes(Qw, 1, 2))
        tw = TetraQuad.from_arrays(vw, tq.tets, Qw)
        V, P = cam.frame_bounds(*tw.bounds())
        a = rc.raycast(tq, V, P, 24, 24, model_matrix=M)
        b = rc.raycast(tw, V, P, 24, 24)
        assert a.hit.sum() > 15
        np.testing.assert_array_equal(a.hit, b.hit)
        np.testing.assert_allclose(a.depth, b.depth, atol=1e-12)
        np.testing.assert_allclose(a.normal_exact[a.hit], b.normal_exact[b.hit], atol=1e-9)
        # hit points are on the object's surface: C(M⁻¹ p) = 0
        p_obj = a.points[a.hit] @ Minv[:3, :3].T + Minv[:3, 3]
        np.testing.assert_allclose(tq.field(p_obj), 0.0, atol=1e-9)
        # normals are outward in world space
        n_fd = np.stack([
            tq.field((a.points[a.hit] + 1e-6 * e) @ Minv[:3, :3].T + Minv[:3, 3])
            - tq.field((a.points[a.hit] - 1e-6 * e) @ Minv[:3, :3].T + Minv[:3, 3])
            for e in np.eye(3)], axis=1)
        n_fd /= np.linalg.norm(n_fd, axis=1, keepdims=True)
        np.testing.assert_allclose(a.normal_exact[a.hit], n_fd, atol=1e-5)


def test_model_matrix_errors(sphere_tq):
    V, P = cam.frame_bounds(*sphere_tq.bounds())
    with pytest.raises(TetraQuadError, match="model matrix must be a finite 4x4 matrix, got shape \\(3, 3\\)"):
        rc.raycast(sphere_tq, V, P, 4, 4, model_matrix=np.eye(3))
    M = np.eye(4)
    M[3, 0] = 0.5
    with pytest.raises(TetraQuadError, match="model matrix must be affine"):
        rc.raycast(sphere_tq, V, P, 4, 4, model_matrix=M)
    with pytest.raises(TetraQuadError, match="model matrix is singular"):
        rc.raycast(sphere_tq, V, P, 4, 4, model_matrix=np.diag([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(TetraQuadError, match="image size must be positive, got 0x4"):
        rc.raycast(sphere_tq, V, P, 0, 4)


def test_nothing_in_view(sphere_tq):
    V = cam.look_at((5.0, 0.0, 0.0), (10.0, 0.0, 0.0))  # looking away
    P = cam.perspective(np.radians(40), 1.0, 0.1, 20.0)
    res = rc.raycast(sphere_tq, V, P, 8, 8)
    assert not res.hit.any() and (res.depth == 1.0).all() and (res.tet == -1).all()
    V = cam.look_at((5.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    P = cam.perspective(np.radians(40), 1.0, 0.1, 3.0)  # far plane before the mesh
    assert not rc.raycast(sphere_tq, V, P, 8, 8).hit.any()


def test_tangent_roots_are_not_hits():
    # C = (z − 0.1)² touches zero on a plane without changing sign: no surface
    Q = np.zeros((4, 4))
    Q[2, 2], Q[2, 3], Q[3, 2], Q[3, 3] = 1.0, -0.1, -0.1, 0.01
    tq = constant_tetraquad(Q, n=3)
    V, P = cam.frame_bounds(*tq.bounds())
    assert not rc.raycast(tq, V, P, 12, 12).hit.any()
    # the same plane as a signed field is a surface
    tq = constant_tetraquad(q.plane((0, 0, 1), 0.1), n=3)
    V, P = cam.frame_bounds(*tq.bounds(), direction=(0.2, -0.3, 1.0))
    assert not rc.raycast(constant_tetraquad(Q, n=3), V, P, 12, 12).hit.any()
    res = rc.raycast(tq, V, P, 12, 12)
    p_near, p_far, _ = cam.pixel_rays(V, P, 12, 12)
    s = (0.1 - p_near[..., 2]) / (p_far[..., 2] - p_near[..., 2])
    x = p_near + s[..., None] * (p_far - p_near)
    np.testing.assert_array_equal(res.hit, (np.abs(x[..., :2]) <= 1).all(axis=-1) & (s > 0) & (s < 1))
    assert res.hit.sum() > 25
    np.testing.assert_allclose(res.points[res.hit][:, 2], 0.1, atol=1e-12)


# -- the cubic root nearest the viewer ---------------------------------------------------


def cubic_from_roots(*roots, scale=1.0):
    """Coefficients (F0..F3) of scale·Π(t − r)."""
    c = np.poly(roots)[::-1] * scale  # ascending powers
    return np.concatenate([c, np.zeros(4 - len(c))])


@pytest.mark.parametrize(
    "coefficients, expected",
    [
        (cubic_from_roots(0.3, 0.5, 0.8), 0.8),
        (cubic_from_roots(0.3, 0.5, 0.8, scale=-2.0), 0.8),
        (cubic_from_roots(0.3, 0.7, 0.7), 0.3),  # tangent root at 0.7 is skipped
        (cubic_from_roots(0.5, 0.5), np.nan),  # only a tangent root
        (cubic_from_roots(0.2, 0.6), 0.6),  # quadratic (F3 = 0)
        (cubic_from_roots(0.25), 0.25),  # linear
        (cubic_from_roots(-0.5, 1.5, 2.0), np.nan),  # roots outside [0, 1]
        (cubic_from_roots(0.4, 0.4, 0.4), 0.4),  # triple root changes sign (to ~eps^⅓)
        (np.array([1.0, 0.0, 0.0, 0.0]), np.nan),
        (np.zeros(4), np.nan),
        (cubic_from_roots(1e-3, 0.9990, 0.9995), 0.9995),  # close roots near t = 1
    ],
)
def test_nearest_root_cases(coefficients, expected):
    t = rc.nearest_root(coefficients[None])[0]
    if np.isnan(expected):
        assert np.isnan(t)
    else:
        assert abs(t - expected) < 1e-5 if np.allclose(coefficients, cubic_from_roots(0.4, 0.4, 0.4)) else 1e-9


def test_nearest_root_matches_numpy_roots(rng):
    F = rng.normal(size=(3000, 4))
    t = rc.nearest_root(F)
    for f, got in zip(F, t):
        r = np.roots(f[::-1])
        r = np.sort(r[(np.abs(r.imag) < 1e-12) & (r.real >= 0) & (r.real <= 1)].real)
        if len(r) >= 2 and np.min(np.diff(r)) < 1e-5:
            continue  # (nearly) double root: not a well-posed comparison
        if len(r) == 0:
            assert np.isnan(got)
        else:
            assert abs(got - r[-1]) < 1e-9


def test_nearest_root_keeps_the_shape():
    F = np.broadcast_to(cubic_from_roots(0.3, 0.5, 0.8), (2, 3, 4))
    t = rc.nearest_root(F)
    assert t.shape == (2, 3)
    np.testing.assert_allclose(t, 0.8, atol=1e-12)


def test_clip_ray_tets_entry_and_exit():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    tq = TetraQuad(v, [[0, 1, 2, 3]], np.zeros((4, 4, 4)))
    near = np.array([[0.2, 0.2, -1.0], [0.2, 0.2, -1.0], [2.0, 2.0, -1.0], [0.1, 0.1, 0.1]])
    far = np.array([[0.2, 0.2, 2.0], [0.2, 0.2, 0.3], [2.0, 2.0, 2.0], [0.1, 0.1, 0.2]])
    ids = np.zeros(4, int)
    s_in, s_out = rc.clip_ray_tets(tq.barycentric(near, ids), tq.barycentric(far, ids))
    # ray 0 enters at z = 0 and leaves at z = 0.6 (the face x + y + z = 1)
    np.testing.assert_allclose([s_in[0], s_out[0]], [1 / 3, 1.6 / 3])
    np.testing.assert_allclose([s_in[1], s_out[1]], [1 / 1.3, 1.0])  # ends inside: far clip
    assert s_in[2] >= s_out[2]  # misses
    np.testing.assert_allclose([s_in[3], s_out[3]], [0.0, 1.0])  # starts inside


@pytest.mark.parametrize("offset", [1e6, 1e11, 1e12])
def test_a_far_origin_renders_as_at_the_origin_with_the_camera_moved(sphere_tq, offset):
    """The TetraQuad relative to an origin 1e12 away, seen from a camera moved by the
    same offset: the same image as at the origin (hit for hit; depth to the float64
    rounding of a view matrix 1e12 from the world's origin), and hit points on the
    analytic sphere there.  Folded into world coordinates, the same field is noise."""
    origin = np.array([offset, -0.75 * offset, 0.5 * offset])
    far = TetraQuad(sphere_tq.vertices, sphere_tq.tets, sphere_tq.quadrics, {}, origin)
    V0, P = cam.frame_bounds(*sphere_tq.bounds(), 1.0, margin=0.8)
    T = np.eye(4)
    T[:3, 3] = -origin
    V = V0 @ T  # the camera moved by the origin: world p ↦ V0 (p − origin)
    near_image = rc.raycast(sphere_tq, V0, P, 32, 32)
    far_image = rc.raycast(far, V, P, 32, 32)
    assert near_image.hit.sum() > 100
    np.testing.assert_array_equal(far_image.hit, near_image.hit)
    hit = near_image.hit
    # the view matrix 1e12 away is itself rounded to its float64 spacing there (1.2e-4):
    # the eye moves by that much, and the image with it; folded, the error would be O(1)
    eye_rounding = np.spacing(offset)
    np.testing.assert_allclose(far_image.depth[hit], near_image.depth[hit], atol=1e-9 + 2 * eye_rounding)
    np.testing.assert_allclose(far_image.normal_exact[hit], near_image.normal_exact[hit], atol=1e-6 + 10 * eye_rounding)
    radius = np.linalg.norm(far_image.points[hit] - (CENTER + origin), axis=1)
    np.testing.assert_allclose(radius, RADIUS, atol=4 * eye_rounding + 1e-9)
    # a model matrix moves the origin with it (rotation, then the translation)
    M = np.eye(4)
    M[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    M[:3, 3] = [5.0, 0.0, 0.0]
    moved = rc.raycast(far, V @ np.linalg.inv(M), P, 32, 32, model_matrix=M)
    np.testing.assert_array_equal(moved.hit, near_image.hit)
    np.testing.assert_allclose(moved.depth[hit], near_image.depth[hit], atol=1e-9 + 2 * eye_rounding)
