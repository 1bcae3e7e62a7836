"""The GPU ray caster (real shaders on Mesa llvmpipe) against the CPU reference
(core.raycast) and analytic surfaces."""

from __future__ import annotations

import numpy as np
import pytest

from tetraquads.core import camera
from tetraquads.core import projected_tetrahedra as pr
from tetraquads.core import quadric as q
from tetraquads.core.bernstein import may_contain_surface
from tetraquads.core.raycast import raycast
from tetraquads.core.tetraquad import TetraQuad, constant_tetraquad, tet_grid
from tetraquads.shaders import offscreen
from tetraquads.shaders.draw import DrawOptions
from tetraquads.shaders.settings import CORE_NORMAL_MODES, NORMAL_MODES
from tetraquads.shaders.views import TetView, ViewState

pytestmark = pytest.mark.gpu

SIZE = 80
COVERAGE_LIMIT = 0.005
MEDIAN_LIMIT = 1e-5
P99_LIMIT = 1e-3


@pytest.fixture
def draw_module(gpu_ready):
    from tetraquads.shaders import draw

    return draw


def assert_matches(depth_gpu, hit_ref, depth_ref, label=""):
    hit_gpu = depth_gpu < 1.0
    disagree = float(np.mean(hit_gpu != hit_ref))
    both = hit_gpu & hit_ref
    assert both.sum() > 0.05 * hit_ref.size, f"{label}: too few hits to compare ({both.sum()})"
    err = np.abs(depth_gpu[both].astype(np.float64) - depth_ref[both])
    assert disagree <= COVERAGE_LIMIT, f"{label}: coverage disagreement {disagree:.4%}"
    assert np.median(err) <= MEDIAN_LIMIT, f"{label}: median depth error {np.median(err):.3g}"
    assert np.percentile(err, 99) <= P99_LIMIT, f"{label}: p99 depth error {np.percentile(err, 99):.3g}"


def sphere_depth(V, P, width, height, centre, radius):
    """Analytic first hit of the pixel rays with a sphere: (hit, window depth)."""
    p_near, _, d = camera.pixel_rays(V, P, width, height)
    oc = p_near - np.asarray(centre)
    b = (oc * d).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - radius**2)
    hit = disc > 0
    s = -b - np.sqrt(np.where(hit, disc, 0.0))
    depth = camera.window_depth(p_near + s[..., None] * d, V, P)
    return hit, np.where(hit, depth, 1.0)


def test_sphere_quadric_on_jittered_grid(draw_module):
    centre, radius = (0.1, -0.05, 0.0), 0.7
    tq = constant_tetraquad(q.sphere(centre, radius), n=6, jitter=0.2)
    V, P = camera.frame_bounds(*tq.bounds(), 1.0, margin=0.8)
    rgba, depth = offscreen.render_tetraquad(tq, V, P, SIZE, SIZE)
    assert rgba.shape == (SIZE, SIZE, 4) and depth.shape == (SIZE, SIZE)
    assert rgba.dtype == np.float32 and depth.dtype == np.float32
    hit, zd = sphere_depth(V, P, SIZE, SIZE, centre, radius)
    assert_matches(depth, hit, zd, "analytic sphere")
    ref = raycast(tq, V, P, SIZE, SIZE)
    assert_matches(depth, ref.hit, ref.depth, "CPU reference")
    # transparent, straight-alpha background; opaque surface
    assert np.all(rgba[~(depth < 1)] == 0.0)
    assert np.allclose(rgba[depth < 1, 3], 1.0)


def test_small_object_far_from_the_origin(draw_module):
    """Float32 on the GPU: a 0.2-unit sphere 60 units from the origin (scans and CAD
    parts sit anywhere) must still match the analytic sphere pixel for pixel; the
    quadric's constant term is ~10⁴ times the field values near the surface."""
    centre, radius = np.array([50.0, -30.0, 20.0]), 0.1
    tq = constant_tetraquad(q.sphere(centre, radius), centre - 0.15, centre + 0.15, n=5, jitter=0.2)
    V, P = camera.frame_bounds(*tq.bounds(), 1.0, margin=0.8)
    _, depth = offscreen.render_tetraquad(tq, V, P, SIZE, SIZE)
    hit, zd = sphere_depth(V, P, SIZE, SIZE, centre, radius)
    assert int(((depth < 1) != hit).sum()) <= 2  # at most silhouette rounding
    assert_matches(depth, hit, zd, "far sphere")


def varying_quadrics(rng, vertices):
    """Spatially varying general quadrics: an ellipsoid plus position-dependent terms
    with cross (xy, xz, yz) and linear coefficients."""
    base = q.pack(q.ellipsoid((0.05, 0.0, -0.05), (0.75, 0.6, 0.65)))
    A, B, C = (rng.normal(0, 1, 10) for _ in range(3))
    x, y, z = vertices.T
    k = base + 0.06 * (x[:, None] * A + y[:, None] * B + z[:, None] * C) + 0.02 * rng.normal(0, 1, (len(x), 10))
    return q.unpack(k)


@pytest.fixture(scope="module")
def general_tq():
    rng = np.random.default_rng(7)
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 5, jitter=0.2, seed=3)
    return TetraQuad(v, t, varying_quadrics(rng, v))


CAMERAS = {
    "front": lambda: (camera.look_at((0.6, -3.2, 1.4), (0, 0, 0)), camera.perspective(np.radians(40), 1.0, 1.0, 6.0)),
    "below": lambda: (camera.look_at((-2.0, 1.5, -2.2), (0.1, 0, 0)), camera.perspective(np.radians(45), 1.0, 0.5, 8.0)),
    "ortho": lambda: (camera.look_at((3.0, 2.0, 1.0), (0, 0, 0)), camera.orthographic(1.1, 1.0, 0.5, 8.0)),
    # inside the tets' bounding box, just outside the surface: tets holding the surface
    # cross the near plane
    "inside_box": lambda: (camera.look_at((0.0, -0.75, 0.1), (0.3, 0.2, 0.1)), camera.perspective(np.radians(70), 1.0, 0.05, 5.0)),
    "inside_box_corner": lambda: (camera.look_at((0.92, -0.9, 0.55), (0, 0, 0)), camera.perspective(np.radians(70), 1.0, 0.05, 5.0)),
    # orthographic, the near plane cutting through the surface
    "ortho_cut": lambda: (camera.look_at((0.2, -3.0, 0.3), (0, 0, 0)), camera.orthographic(1.1, 1.0, 2.9, 6.0)),
    # inside the surface itself: the rays leave it
    "inside_surface": lambda: (camera.look_at((0.0, 0.0, 0.0), (1.0, 0.3, 0.2)), camera.perspective(np.radians(60), 1.0, 0.02, 5.0)),
}


@pytest.mark.parametrize("name", list(CAMERAS))
def test_general_quadrics_against_reference(draw_module, general_tq, name):
    V, P = CAMERAS[name]()
    _, depth = offscreen.render_tetraquad(general_tq, V, P, SIZE, SIZE)
    ref = raycast(general_tq, V, P, SIZE, SIZE)
    assert_matches(depth, ref.hit, ref.depth, name)


def test_inside_box_camera_really_uses_the_near_path(general_tq):
    V, P = CAMERAS["inside_box"]()
    proj = pr.classify_tetraquad(general_tq, P @ V)
    keep = may_contain_surface(general_tq.vertices, general_tq.tets, general_tq.quadrics)
    assert ((proj.case == pr.NEAR) & keep).sum() > 0


def test_model_matrix_and_non_square_image(draw_module, general_tq):
    from mathutils import Matrix

    M = np.array(Matrix.LocRotScale((0.3, -0.2, 0.1), Matrix.Rotation(0.6, 4, (1, 1, 0)).to_quaternion(), (1.2, 0.8, 1.0)))
    V = camera.look_at((0.5, -3.5, 1.5), (0.3, -0.2, 0.1))
    P = camera.perspective(np.radians(40), 1.5, 1.0, 7.0)
    from tetraquads.shaders.gpu_data import upload

    data = upload(general_tq)
    _, depth = offscreen.render_offscreen([(data, M, draw_module.DisplaySettings())], V, P, 90, 60)
    ref = raycast(general_tq, V, P, 90, 60, model_matrix=M)
    assert depth.shape == (60, 90)
    assert_matches(depth, ref.hit, ref.depth, "model matrix")


@pytest.mark.parametrize("mirror", ["model", "projection", "both"])
def test_mirrored_transforms(draw_module, general_tq, mirror):
    """The root pass culls back faces by winding: a mirroring model matrix or projection
    flips the winding on screen (draw.mirrored), and the image must not change."""
    from tetraquads.shaders.gpu_data import upload

    flip = np.diag([-1.0, 1.0, 1.0, 1.0])
    M = flip if mirror in ("model", "both") else np.eye(4)
    V = camera.look_at((0.5, -3.5, 1.5), (0.0, 0.0, 0.0))
    P = camera.perspective(np.radians(40), 1.0, 1.0, 7.0)
    if mirror in ("projection", "both"):
        P = flip @ P
    assert draw_module.mirrored(P @ V @ M, V @ M, True) == (mirror != "both")
    data = upload(general_tq)
    _, depth = offscreen.render_offscreen([(data, M, draw_module.DisplaySettings())], V, P, SIZE, SIZE)
    ref = raycast(general_tq, V, P, SIZE, SIZE, model_matrix=M)
    assert_matches(depth, ref.hit, ref.depth, f"mirrored {mirror}")


def test_empty_root_pass_draws_nothing(draw_module, general_tq):
    """A draw of zero tetrahedra leaves the target as it was (a zero element count must
    not mean "the whole batch")."""
    import gpu

    from tetraquads.shaders import batches, layout, program
    from tetraquads.shaders.gpu_data import upload

    data = upload(general_tq)
    order = TetView(data).order
    V = camera.look_at((0.5, -3.5, 1.5), (0.0, 0.0, 0.0))
    P = camera.perspective(np.radians(40), 1.0, 1.0, 7.0)
    MVP = P @ V
    params = layout.pack_params(V, MVP, draw_module.DisplaySettings(), (0, 0, SIZE, SIZE), False, True)
    ubo = gpu.types.GPUUniformBuf(gpu.types.Buffer("FLOAT", layout.PARAMS_FLOATS, params))
    target = offscreen.OffscreenTarget(SIZE, SIZE)
    counts = {}
    for count in (0, data.n_drawn):
        with target.framebuffer.bind():
            gpu.state.viewport_set(0, 0, SIZE, SIZE)
            target.framebuffer.clear(color=(-1.0, 0.0, 0.0, 0.0), depth=1.0)
            gpu.state.depth_test_set("LESS_EQUAL")
            gpu.state.depth_mask_set(True)
            draw_module._draw_tets(data, order, MVP, ubo, program.root_shader(), batches.face_batch(data.n_drawn), count)
            gpu.state.depth_test_set("NONE")
        rgba, depth = target.read()
        counts[count] = int((depth < 1.0).sum())
    assert counts[0] == 0 and counts[data.n_drawn] > 100


def test_a_reconstruction_loses_no_pixel(draw_module):
    """A real build (the demo's torus, fitted quadrics, many roots near tet faces) from
    a camera whose far plane is far: the early-depth path finds every pixel the CPU
    reference hits.  (With the pixel's ray taken from its far-plane point, whose float32
    unprojection cancels, the resolve lost 11-16 of ~39k pixels here.)  The build is not
    bit-reproducible across machines and thread counts (the solver's BLAS sums), so the
    image can differ between them, and a ray entering a tetrahedron through a face seen
    edge-on can miss it (about one pixel in 10^6, README Limits): at most one pixel in 10^4 may go either way; here
    1.3M pixels of fresh builds lost none, one CI machine's build lost one of ~40k."""
    import trimesh

    from tetraquads.core.build import build_from_mesh
    from tetraquads.core.params import BuildParams

    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.42, major_sections=96, minor_sections=48)
    tq = build_from_mesh(mesh.vertices, mesh.faces, BuildParams.from_dict(dict(samples=20_000, resolution=0.06, seed=0))).tetraquad
    W, H = 256, 192
    V, P = camera.frame_bounds(*tq.bounds(), W / H, margin=0.3)
    _, depth = offscreen.render_tetraquad(tq, V, P, W, H)
    ref = raycast(tq, V, P, W, H)
    lost = int((ref.hit & ~(depth < 1.0)).sum())
    extra = int((~ref.hit & (depth < 1.0)).sum())
    assert ref.hit.sum() > 10_000
    allowed = int(1e-4 * ref.hit.sum())
    assert lost <= allowed and extra <= allowed, f"{lost} lost, {extra} extra pixels (at most {allowed})"
    assert_matches(depth, ref.hit, ref.depth, "reconstruction")


def eye_normals(n_world, points, V):
    """World normals as the NORMAL shading shows them: in eye space, facing the viewer."""
    n_eye = n_world @ V[:3, :3].T
    p_eye = points @ V[:3, :3].T + V[:3, 3]
    return n_eye * np.where((n_eye * -p_eye).sum(-1) < 0, -1.0, 1.0)[..., None]


def gpu_normals(rgba, depth):
    """The NORMAL shading's image back to unit normals (NaN where no hit)."""
    n = rgba[..., :3].astype(np.float64) * 2 - 1
    return np.where((depth < 1)[..., None], n / np.linalg.norm(n, axis=-1, keepdims=True), np.nan)


@pytest.mark.parametrize("mode", NORMAL_MODES)
def test_normals_match_reference(draw_module, general_tq, mode):
    V, P = CAMERAS["front"]()
    s = draw_module.DisplaySettings(shading="NORMAL", normal_mode=mode)
    rgba, depth = offscreen.render_tetraquad(general_tq, V, P, SIZE, SIZE, settings=s)
    ref = raycast(general_tq, V, P, SIZE, SIZE)
    both = (depth < 1) & ref.hit
    n_eye = eye_normals(ref.normal(CORE_NORMAL_MODES[mode])[both], ref.points[both], V)
    cos = (gpu_normals(rgba, depth)[both] * n_eye).sum(1)
    assert np.median(cos) > 0.99999
    assert np.percentile(cos, 5) > 0.999


def test_smooth_normal_image_has_no_seams(draw_module, general_tq):
    """The GPU's normal images against the CPU reference's tets: the second differences
    of the normal across tet boundaries (core.normals.image_seams) are those of the CPU
    reference, and the smooth gradient's are far below the exact gradient's, whose
    jumps across tet faces they show."""
    from tetraquads.core.normals import image_seams

    V, P = CAMERAS["front"]()
    size = 120
    ref = raycast(general_tq, V, P, size, size)
    across = {}
    for mode in ("SMOOTH", "GRADIENT"):
        s = draw_module.DisplaySettings(shading="NORMAL", normal_mode=mode)
        rgba, depth = offscreen.render_tetraquad(general_tq, V, P, size, size, settings=s)
        tet = np.where((depth < 1) & ref.hit, ref.tet, -1)
        gpu_across, gpu_within = image_seams(gpu_normals(rgba, depth), tet, ref.points)
        cpu_across, _ = image_seams(eye_normals(ref.normal(CORE_NORMAL_MODES[mode]), ref.points, V), tet, ref.points)
        assert len(gpu_across) > 500 and len(gpu_within) > 500
        assert np.median(gpu_across) == pytest.approx(np.median(cpu_across), rel=0.02, abs=1e-3)
        across[mode] = float(np.median(gpu_across))
    assert across["SMOOTH"] < 0.25 * across["GRADIENT"], across


def test_normal_modes_differ(draw_module, general_tq):
    V, P = CAMERAS["front"]()
    images = [offscreen.render_tetraquad(general_tq, V, P, 48, 48,
                                         settings=draw_module.DisplaySettings(shading="NORMAL", normal_mode=mode))[0]
              for mode in NORMAL_MODES]
    for i in range(len(images)):
        for j in range(i):
            assert np.abs(images[i] - images[j]).max() > 1e-3, (NORMAL_MODES[i], NORMAL_MODES[j])


def test_phong_is_brighter_facing_the_light(draw_module):
    tq = constant_tetraquad(q.sphere((0, 0, 0), 0.7), n=5, jitter=0.1)
    V = camera.look_at((0, -3, 0), (0, 0, 0))
    P = camera.perspective(np.radians(40), 1.0, 1.0, 5.0)
    rgba, depth = offscreen.render_tetraquad(tq, V, P, 64, 64, settings=draw_module.DisplaySettings(color=(0.5, 0.5, 0.5, 1)))
    centre, rim = rgba[32, 32, 0], rgba[32, 32 + 13, 0]
    assert depth[32, 45] < 1 and centre > rim > 0.05


def cube_batch(shader, lo, hi):
    from gpu_extras.batch import batch_for_shader

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[(hi if (i >> k) & 1 else lo)[k] for k in range(3)] for i in range(8)], dtype=np.float32)
    faces = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    tris = [(a, b, c) for f in faces for (a, b, c) in ((f[0], f[1], f[2]), (f[0], f[2], f[3]))]
    return batch_for_shader(shader, "TRIS", {"pos": corners}, indices=tris)


def test_draw_depth_tests_against_a_cube_drawn_first(draw_module):
    """Viewport-like use: mathutils matrices, a cube drawn with a builtin shader first,
    then draw(); each pixel shows whichever surface is nearer."""
    import gpu
    from mathutils import Matrix

    from tetraquads.shaders.gpu_data import upload

    centre, radius = (0.0, 0.0, 0.0), 0.6
    tq = constant_tetraquad(q.sphere(centre, radius), n=5, jitter=0.15)
    Vn = camera.look_at((0.4, -3.0, 0.9), (0, 0, 0))
    Pn = camera.perspective(np.radians(40), 1.0, 1.0, 6.0)
    V, P = Matrix(Vn.tolist()), Matrix(Pn.tolist())
    lo, hi = (-0.1, -0.9, -0.1), (0.8, 0.1, 0.8)  # pokes through the sphere
    shader = gpu.shader.from_builtin("UNIFORM_COLOR")
    batch = cube_batch(shader, lo, hi)

    def before(view, projection):
        gpu.state.depth_test_set("LESS_EQUAL")
        gpu.state.depth_mask_set(True)
        with gpu.matrix.push_pop(), gpu.matrix.push_pop_projection():
            gpu.matrix.load_matrix(view)
            gpu.matrix.load_projection_matrix(projection)
            shader.bind()
            shader.uniform_float("color", (0.0, 0.0, 1.0, 1.0))
            batch.draw(shader)
        gpu.state.depth_test_set("NONE")
        gpu.state.depth_mask_set(False)

    settings = draw_module.DisplaySettings(color=(1.0, 0.0, 0.0, 1.0))
    data = upload(tq)
    rgba, depth = offscreen.render_offscreen([(data, Matrix.Identity(4), settings)], V, P, SIZE, SIZE, before=before)
    assert gpu.state.depth_test_get() == "NONE"  # state restored

    hit_s, z_s = sphere_depth(Vn, Pn, SIZE, SIZE, centre, radius)
    # cube depth: CPU slab test of the pixel rays
    p_near, _, d = camera.pixel_rays(Vn, Pn, SIZE, SIZE)
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (np.asarray(lo) - p_near) / d
        t1 = (np.asarray(hi) - p_near) / d
    t_enter = np.minimum(t0, t1).max(-1)
    t_exit = np.maximum(t0, t1).min(-1)
    hit_c = t_enter < t_exit
    z_c = np.where(hit_c, camera.window_depth(p_near + t_enter[..., None] * d, Vn, Pn), 1.0)
    cube_front = hit_c & (z_c < z_s - 1e-4)
    sphere_front = hit_s & (z_s < z_c - 1e-4)
    assert cube_front.sum() > 50 and sphere_front.sum() > 50
    is_blue = (rgba[..., 2] > 0.9) & (rgba[..., 0] < 0.1)
    is_red = rgba[..., 0] > 0.1
    assert is_blue[cube_front].mean() > 0.99
    assert is_red[sphere_front].mean() > 0.99
    expect = np.minimum(z_s, z_c)
    assert np.median(np.abs(depth - expect)[hit_s | hit_c]) < 1e-5


def test_wireframe_overlay_draws_edges(draw_module):
    tq = constant_tetraquad(q.sphere((0, 0, 0), 0.6), n=4, jitter=0.1)
    V, P = camera.frame_bounds(*tq.bounds(), 1.0)
    plain, _ = offscreen.render_tetraquad(tq, V, P, 64, 64)
    s = draw_module.DisplaySettings(show_wireframe=True, wire_color=(0.0, 1.0, 0.0, 1.0))
    wired, _ = offscreen.render_tetraquad(tq, V, P, 64, 64, settings=s)
    green = (wired[..., 1] > 0.9) & (wired[..., 0] < 0.2)
    assert green.sum() > 30 and not ((plain[..., 1] > 0.9) & (plain[..., 0] < 0.2)).any()


def test_front_to_back_order(gpu_ready):
    from tetraquads.shaders.gpu_data import upload

    tq = constant_tetraquad(q.sphere((0, 0, 0), 0.6), n=5)
    data = upload(tq)
    view = TetView(data)
    view.sort(np.array([0.1, 1.0, -0.05]))
    assert sorted(view.tet_ids.tolist()) == sorted(np.flatnonzero(
        may_contain_surface(tq.vertices, tq.tets, tq.quadrics)).tolist())
    y = tq.vertices[tq.tets[view.tet_ids]].mean(axis=1)[:, 1]
    assert np.all(np.diff(y) >= -1e-12)  # ascending along the bucket direction (0, 1, 0)


def test_two_views_drawn_alternately_keep_their_own_order(draw_module, general_tq):
    """Two views of one upload from opposite sides, drawn in turns: each keeps its own
    draw order and culling (no re-sort, no re-upload when the other view has drawn),
    and each image is the one that view gives alone."""
    from tetraquads.shaders.gpu_data import upload

    data = upload(general_tq)
    cameras = [CAMERAS["front"](), (camera.look_at((-0.6, 3.2, -1.4), (0, 0, 0)), camera.perspective(np.radians(40), 1.0, 1.0, 6.0))]
    alone = [offscreen.render_tetraquad(general_tq, V, P, SIZE, SIZE)[1] for V, P in cameras]
    states = [ViewState(), ViewState()]
    uploads = None
    for turn in range(3):
        for k, (V, P) in enumerate(cameras):
            _, depth = offscreen.render_offscreen([(data, np.eye(4), draw_module.DisplaySettings())], V, P, SIZE, SIZE,
                                                  views=states[k])
            np.testing.assert_array_equal(depth < 1, alone[k] < 1)
            np.testing.assert_allclose(depth, alone[k], atol=1e-6)
        counts = [states[k].of(data, 0).uploads for k in range(2)]
        if turn == 0:
            uploads = counts
        assert counts == uploads, "a view re-uploaded its draw order after the other view drew"
    front, back = (states[k].of(data, 0).tet_ids for k in range(2))
    assert not np.array_equal(front, back)  # opposite directions: different orders
    assert (alone[0] < 1).sum() > 300 and (alone[1] < 1).sum() > 300


def test_lambda_map_gives_barycentric_coordinates(rng):
    from tetraquads.shaders.prepare import lambda_map

    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 2, jitter=0.2, seed=8)
    v = v + [40.0, -25.0, 10.0]  # away from the origin: the map carries v0
    rows = lambda_map(v, t).astype(np.float64)
    assert rows.shape == (len(t), 3, 4) and lambda_map(v, t).dtype == np.float32
    lam = rng.dirichlet(np.ones(4), size=len(t))
    p = np.einsum("mi,mid->md", lam, v[t])
    back = np.einsum("mkd,md->mk", rows[:, :, :3], p - rows[:, :, 3])
    np.testing.assert_allclose(back, lam[:, 1:], atol=2e-5)
    np.testing.assert_allclose(rows[:, :, 3], v[t[:, 0]], rtol=1e-7)


def test_upload_bytes_per_tet(gpu_ready):
    from tetraquads.shaders.gpu_data import upload

    tq = constant_tetraquad(q.sphere((0, 0, 0), 0.6), n=8)
    full = upload(tq, cull=False)
    culled = upload(tq)
    # per drawn tet 16 B of indices + 80 B of Bernstein form + 48 B of barycentric map +
    # 24 B of edge-node indices in the upload + 4 B of draw order in each view that
    # draws it, per vertex 64 B (position + quadric, with the smooth-gradient node in
    # their free slots), per drawn edge 16 B (smooth-gradient node), padded to the
    # texture rows
    n_edges = len(full.prepared.gradient_nodes)
    assert full.nbytes + TetView(full).nbytes >= 172 * tq.n_tets + 64 * tq.n_vertices + 16 * n_edges
    assert culled.n_drawn < full.n_drawn and culled.nbytes < full.nbytes
    assert culled.nbytes + TetView(culled).nbytes >= 172 * culled.n_drawn + 64 * culled.n_vertices
    assert culled.bytes_per_tet <= 72
    culled.free()
    assert culled.nbytes == 0


# ---------------------------------------------------------------------------------------
# tetrahedra seen edge-on: an axis-aligned Kuhn grid (no jitter) viewed exactly along an
# axis or a face diagonal has many tets with an edge or a face parallel to the rays


def _persp():
    return camera.perspective(np.radians(40), 1.0, 1.0, 20.0)


EDGE_ON_CAMERAS = {
    "persp_y": lambda: (camera.look_at((0.0, -6.0, 3.0), (0, 0, 3.0)), _persp()),
    "persp_x": lambda: (camera.look_at((6.0, 0.0, 3.0), (0, 0, 3.0)), _persp()),
    "persp_z": lambda: (camera.look_at((0.0, 0.0, 9.0), (0, 0, 3.0), up=(0, 1, 0)), _persp()),
    "persp_diag": lambda: (camera.look_at((4.0, -4.0, 3.0), (0, 0, 3.0)), _persp()),
    "ortho_y": lambda: (camera.look_at((0.0, -6.0, 3.0), (0, 0, 3.0)), camera.orthographic(1.2, 1.0, 1.0, 20.0)),
    "ortho_x": lambda: (camera.look_at((6.0, 0.0, 3.0), (0, 0, 3.0)), camera.orthographic(1.2, 1.0, 1.0, 20.0)),
    "ortho_z": lambda: (camera.look_at((0.0, 0.0, 9.0), (0, 0, 3.0), up=(0, 1, 0)), camera.orthographic(1.2, 1.0, 1.0, 20.0)),
    "ortho_diag": lambda: (camera.look_at((4.0, -4.0, 3.0), (0, 0, 3.0)), camera.orthographic(1.2, 1.0, 1.0, 20.0)),
}


def interior(hit):
    """Pixels whose 3×3 neighbourhood is all hit (away from the silhouette)."""
    p = np.pad(hit, 1)
    out = np.ones_like(hit)
    for dy in range(3):
        for dx in range(3):
            out &= p[dy : dy + hit.shape[0], dx : dx + hit.shape[1]]
    return out


def assert_no_holes(depth, ref, label):
    """No GPU hole inside the CPU reference's hits and no stray GPU pixel inside its
    empty area (silhouettes excepted), then the usual coverage and depth limits."""
    hit_gpu = depth < 1.0
    inside = interior(ref.hit)
    assert inside.sum() > 0.05 * ref.hit.size
    missing = int((inside & ~hit_gpu).sum())
    extra = int((interior(~ref.hit) & hit_gpu).sum())
    assert missing == 0 and extra == 0, f"{label}: {missing} holes, {extra} stray pixels inside"
    assert_matches(depth, ref.hit, ref.depth, label)


@pytest.fixture(scope="module")
def edge_on_tqs():
    rng = np.random.default_rng(11)
    sphere_tq = constant_tetraquad(q.sphere((0, 0, 3), 0.7), (-1, -1, 2), (1, 1, 4), 4, 0.0)
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 5, jitter=0.0)
    shift = np.eye(4)
    shift[2, 3] = 3.0  # moved to the sphere's box, quadrics with it
    general = TetraQuad(v + [0, 0, 3], t, q.transform(varying_quadrics(rng, v), shift))
    return {"sphere": sphere_tq, "general": general}


@pytest.mark.parametrize("shape", ["sphere", "general"])
@pytest.mark.parametrize("name", list(EDGE_ON_CAMERAS))
def test_edge_on_tets_leave_no_holes(draw_module, edge_on_tqs, name, shape):
    tq = edge_on_tqs[shape]
    V, P = EDGE_ON_CAMERAS[name]()
    _, depth = offscreen.render_tetraquad(tq, V, P, SIZE, SIZE)
    assert_no_holes(depth, raycast(tq, V, P, SIZE, SIZE), f"{name}/{shape}")


# ---------------------------------------------------------------------------------------
# the early-depth scheme (root test, full solve of the nearest tet with a root, composite)


def test_root_pass_in_parts_draws_the_same(draw_module, general_tq, monkeypatch):
    """The root pass split in parts with a flush between them (software rasterisers,
    draw.ROOT_PASS_PARTS) gives the same image bit for bit, also into a viewport offset
    in the bound framebuffer (the flush binds another framebuffer in between)."""
    import gpu

    from tetraquads.shaders.gpu_data import upload

    V, P = CAMERAS["front"]()
    data = upload(general_tq)
    calls = []
    flush = draw_module._flush
    monkeypatch.setattr(draw_module, "_flush", lambda: (calls.append(1), flush()))

    def render():
        target = offscreen.OffscreenTarget(70, 60)
        with target.framebuffer.bind():
            target.framebuffer.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
            gpu.state.viewport_set(9, 4, 48, 48)
            draw_module.draw([(data, np.eye(4), draw_module.DisplaySettings())], V, P, (48, 48), to_framebuffer_space=False)
        return target.read()

    monkeypatch.setattr(draw_module, "SPLIT_ROOT_MIN_TETS", 10**9)
    rgba_1, depth_1 = render()
    assert not calls
    monkeypatch.setattr(draw_module, "SPLIT_ROOT_MIN_TETS", 0)
    monkeypatch.setattr(draw_module, "ROOT_PASS_PARTS", 3)
    rgba_3, depth_3 = render()
    assert len(calls) == (2 if gpu.platform.device_type_get() == "SOFTWARE" else 0)
    assert (depth_1 < 1).sum() > 300
    np.testing.assert_array_equal(depth_1, depth_3)
    np.testing.assert_array_equal(rgba_1, rgba_3)


def test_draw_into_a_viewport_offset(draw_module, general_tq):
    """draw() into a sub-rectangle of the bound framebuffer: the composite reads its hit
    target at the viewport's offset."""
    import gpu

    from tetraquads.shaders.gpu_data import upload

    V, P = CAMERAS["front"]()
    _, ref = offscreen.render_tetraquad(general_tq, V, P, 48, 48)
    data = upload(general_tq)
    target = offscreen.OffscreenTarget(80, 70)
    with target.framebuffer.bind():
        target.framebuffer.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
        gpu.state.viewport_set(20, 6, 48, 48)
        draw_module.draw([(data, np.eye(4), draw_module.DisplaySettings())], V, P, (48, 48), to_framebuffer_space=False)
    _, depth = target.read()  # row 0 = top: viewport rows 6..53 from the bottom
    sub = depth[70 - 6 - 48 : 70 - 6, 20:68]
    assert (ref < 1).sum() > 100
    np.testing.assert_array_equal(sub < 1, ref < 1)
    np.testing.assert_allclose(sub, ref, atol=1e-6)
    outside = np.ones_like(depth, dtype=bool)
    outside[70 - 6 - 48 : 70 - 6, 20:68] = False
    assert np.all(depth[outside] == 1.0)


# ---------------------------------------------------------------------------------------
# back-facing culling in the root pass


@pytest.mark.parametrize("name", ["front", "below", "ortho"])
def test_backface_culling_changes_nothing(draw_module, general_tq, name):
    from tetraquads.shaders.gpu_data import upload

    assert upload(general_tq).cull_ok  # C > 0 on the box: culling applies
    V, P = CAMERAS[name]()
    s = draw_module.DisplaySettings(shading="NORMAL")
    rgba_1, depth_1 = offscreen.render_tetraquad(general_tq, V, P, SIZE, SIZE, settings=s,
                                                 options=DrawOptions(backface_culling="OFF"))
    rgba_2, depth_2 = offscreen.render_tetraquad(general_tq, V, P, SIZE, SIZE, settings=s)
    np.testing.assert_array_equal(depth_1 < 1, depth_2 < 1)
    np.testing.assert_allclose(depth_1, depth_2, atol=1e-6)
    ref = raycast(general_tq, V, P, SIZE, SIZE)
    assert_matches(depth_2, ref.hit, ref.depth, name)


@pytest.mark.parametrize("name", ["front", "below", "ortho"])
def test_backface_culling_on_a_band(draw_module, name):
    """A band of tets around a closed surface (C < 0 on its inner boundary, as the
    build's bands): rays enter with C > 0 before their first root, so the culling
    applies (core.topology.first_entries_positive) and changes nothing."""
    from tetraquads.shaders.gpu_data import upload

    band = _sphere_band()
    data = upload(band)
    assert data.cull_ok
    V, P = CAMERAS[name]()
    depth_1, depth_2, view = _render_culled_and_not(draw_module, data, V, P)
    assert view.n_front < 0.75 * data.n_drawn  # the culling is live
    np.testing.assert_array_equal(depth_1 < 1, depth_2 < 1)
    np.testing.assert_allclose(depth_1, depth_2, atol=1e-6)
    ref = raycast(band, V, P, SIZE, SIZE)
    assert_matches(depth_2, ref.hit, ref.depth, f"band {name}")


def test_backface_culling_is_guarded(draw_module):
    """C < 0 outside (the first hits are where C rises through 0): culling those tets
    would show the sphere's far side, so the upload refuses it; forced on, it does."""
    from tetraquads.shaders.gpu_data import upload

    tq = constant_tetraquad(q.sphere((0, 0, 0), 0.6), n=5, jitter=0.15)
    neg = TetraQuad(tq.vertices, tq.tets, -tq.quadrics)
    V, P = camera.frame_bounds(*neg.bounds(), 1.0, margin=0.8)
    data = upload(neg)
    assert not data.cull_ok
    _, depth = offscreen.render_offscreen([(data, np.eye(4), draw_module.DisplaySettings())], V, P, 64, 64)
    ref = raycast(neg, V, P, 64, 64)
    assert_matches(depth, ref.hit, ref.depth, "guarded")
    # forced: the culling is live in the root pass
    _, forced = offscreen.render_offscreen([(data, np.eye(4), draw_module.DisplaySettings())], V, P, 64, 64,
                                           options=DrawOptions(backface_culling="FORCE"))
    both = (forced < 1) & ref.hit
    assert both.sum() > 0.9 * ref.hit.sum()
    assert (forced[both] - ref.depth[both] > 1e-3).mean() > 0.05  # behind the true first hits


def _sphere_band():
    """A band of tets around a sphere (C < 0 on its inner wall) with a hollow inside."""
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 10, jitter=0.15, seed=5)
    r = np.linalg.norm(v[t].mean(axis=1), axis=1)
    t = t[(r > 0.35) & (r < 0.95)]
    used, local = np.unique(t, return_inverse=True)
    return TetraQuad(v[used], local.reshape(t.shape), np.broadcast_to(q.sphere((0.03, 0, -0.02), 0.66), (len(used), 4, 4)).copy())


def _render_culled_and_not(draw_module, data, V, P, size=SIZE, culling="AUTO"):
    """Depth without the culling, with it (``culling``: AUTO or FORCE), and the view's
    state of the culled render (its n_front, n_near)."""
    s = draw_module.DisplaySettings(shading="NORMAL")
    _, depth_1 = offscreen.render_offscreen([(data, np.eye(4), s)], V, P, size, size,
                                            options=DrawOptions(backface_culling="OFF"))
    views = ViewState()
    _, depth_2 = offscreen.render_offscreen([(data, np.eye(4), s)], V, P, size, size, views=views,
                                            options=DrawOptions(backface_culling=culling))
    return depth_1, depth_2, views.of(data, 0)


def test_backface_culling_with_the_eye_in_the_band(draw_module):
    """The eye inside the box, in the band outside the sphere, the near plane crossing
    tets: every ray starts with C > 0 (shaders.culling.RayStarts), so the culling stays
    on, is live, and changes nothing; the near-plane draw takes only the tets that may
    cross the near plane."""
    from tetraquads.shaders.gpu_data import upload

    band = _sphere_band()
    data = upload(band)
    V = camera.look_at((0.0, -0.85, 0.05), (0.2, 0.0, 0.0))
    P = camera.perspective(np.radians(60), 1.0, 0.02, 5.0)
    MVP = P @ V @ data.frame
    assert draw_module.crosses_near_plane(data.bounds, MVP)
    assert data.culling_sound_from(draw_module.near_polygon(MVP))
    depth_1, depth_2, view = _render_culled_and_not(draw_module, data, V, P)
    assert view.n_front < 0.75 * data.n_drawn  # the culling is live
    assert 0 < view.n_near < 0.5 * data.n_drawn
    np.testing.assert_array_equal(depth_1 < 1, depth_2 < 1)
    np.testing.assert_allclose(depth_1, depth_2, atol=1e-6)
    ref = raycast(band, V, P, SIZE, SIZE)
    assert_matches(depth_2, ref.hit, ref.depth, "eye in the band")


@pytest.mark.parametrize("eye, target", [((0.05, 0.02, 0.0), (1.0, 0.2, 0.1)), ((0.0, -0.5, 0.0), (0.0, 1.0, 0.0))])
def test_backface_culling_refused_where_rays_start_inside(draw_module, eye, target):
    """The eye in the band's hollow (no tet there, but the rays meet C < 0 first) or in
    the band inside the sphere: the first hits are where C rises through 0, so the
    culling is refused; forced on, it loses them."""
    from tetraquads.shaders.gpu_data import upload

    band = _sphere_band()
    data = upload(band)
    V = camera.look_at(eye, target)
    P = camera.perspective(np.radians(60), 1.0, 0.02, 5.0)
    assert data.cull_ok and not data.culling_sound_from(draw_module.near_polygon(P @ V @ data.frame))
    depth_1, depth_2, _ = _render_culled_and_not(draw_module, data, V, P)
    np.testing.assert_array_equal(depth_1, depth_2)
    ref = raycast(band, V, P, SIZE, SIZE)
    assert_matches(depth_2, ref.hit, ref.depth, "eye inside")
    _, forced = offscreen.render_offscreen([(data, np.eye(4), draw_module.DisplaySettings())], V, P, SIZE, SIZE,
                                           options=DrawOptions(backface_culling="FORCE"))
    assert ((forced < 1) != ref.hit).mean() > 0.05 or (np.abs(forced - ref.depth)[(forced < 1) & ref.hit] > 1e-3).mean() > 0.05


@pytest.mark.parametrize("shape", ["band", "general"])
def test_backface_culling_from_random_eyes_in_the_box(draw_module, general_tq, shape):
    """Eyes anywhere in the box, looking anywhere: wherever the culling is kept
    (GPUTetraQuad.culling_sound_from) the image is the one without it; some are kept, some
    refused."""
    from tetraquads.shaders.gpu_data import upload

    tq = _sphere_band() if shape == "band" else general_tq
    data = upload(tq)
    rng = np.random.default_rng(21)
    lo, hi = tq.bounds()
    kept = refused = wrong_if_forced = 0
    sound = data.culling_sound_from
    for _ in range(14):
        eye = rng.uniform(lo, hi)
        target = eye + rng.normal(size=3)
        V = camera.look_at(eye, target)
        P = camera.perspective(np.radians(65), 1.0, 0.02, 6.0)
        if sound(draw_module.near_polygon(P @ V @ data.frame)):
            kept += 1
            depth_1, depth_2, _ = _render_culled_and_not(draw_module, data, V, P, size=48)
            np.testing.assert_array_equal(depth_1 < 1, depth_2 < 1)
            np.testing.assert_allclose(depth_1, depth_2, atol=1e-6)
        else:  # refused: forced on, the culling would (mostly) show something else
            refused += 1
            depth_1, depth_2, _ = _render_culled_and_not(draw_module, data, V, P, size=48, culling="FORCE")
            wrong_if_forced += int(((depth_1 < 1) != (depth_2 < 1)).sum() > 20)
    assert kept >= 2 and refused >= 2 and wrong_if_forced >= 1, (kept, refused, wrong_if_forced)


@pytest.mark.parametrize("name", ["inside_box", "inside_box_corner", "ortho_cut", "inside_surface"])
def test_near_pass_list_holds_every_near_tet(gpu_ready, general_tq, name):
    """PreparedTetraQuad.near_tets lists every drawn tet the classification calls NEAR (a
    vertex in front of the near plane or behind the eye), and few others."""
    from tetraquads.shaders.gpu_data import upload

    data = upload(general_tq)
    V, P = CAMERAS[name]()
    ids = data.prepared.near_tets(P @ V @ data.frame)
    n = len(ids)
    proj = pr.classify_tetraquad(general_tq, P @ V)
    near = np.flatnonzero(proj.case == pr.NEAR)
    drawn_near = np.intersect1d(near, data.uploaded_ids)
    listed = data.uploaded_ids[ids]
    assert n == len(listed) and set(drawn_near) <= set(listed)
    assert len(listed) <= len(drawn_near) + max(2, len(drawn_near) // 20)
    if name == "inside_box_corner":
        return
    assert len(drawn_near) > 0


# ---------------------------------------------------------------------------------------
# zero sets on the tets' shared faces: an unjittered Kuhn grid with a plane through a
# grid plane (every root lies on a face shared by two tets, at t = 0 of one chord and
# t = 1 of the other) and a sphere through grid vertices; oblique cameras, so the float32
# chords of both neighbours round independently


def _face_roots_tqs():
    lo, hi = (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)
    return {
        "plane": constant_tetraquad(q.plane((0.0, 0.0, 1.0), 0.0), lo, hi, 4, 0.0),
        "tilted_plane": constant_tetraquad(q.plane((1.0, 1.0, 1.0), 0.0), lo, hi, 4, 0.0),
        "sphere": constant_tetraquad(q.sphere((0.0, 0.0, 0.0), 1.0), (-1.5, -1.5, -1.5), (1.5, 1.5, 1.5), 6, 0.0),
    }


FACE_CAMERAS = {
    "above": (2.3, -3.1, 4.2),
    "below": (-1.7, 2.9, -4.4),
    "side": (4.2, 1.3, 2.4),
    "low": (3.6, -3.0, 1.6),
}


@pytest.mark.parametrize("shape", ["plane", "tilted_plane", "sphere"])
@pytest.mark.parametrize("name", list(FACE_CAMERAS))
def test_roots_on_shared_faces_leave_no_holes(draw_module, shape, name):
    tq = _face_roots_tqs()[shape]
    V = camera.look_at(FACE_CAMERAS[name], (0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))
    P = camera.perspective(np.radians(45), 1.0, 0.5, 20.0)
    size = 96
    _, depth = offscreen.render_tetraquad(tq, V, P, size, size)
    assert_no_holes(depth, raycast(tq, V, P, size, size), f"{shape}/{name}")
