"""Surface sampling, PCA normals and the normalisation of core.sampling (no bpy)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from tetraquads.core import quadric as Qm
from tetraquads.core.errors import BuildError
from tetraquads.core.sampling import (
    Normalization,
    estimate_normals,
    noise_level,
    normal_neighbours,
    outliers,
    sample_surface,
    winding_numbers,
)


def _box(extents=(1.0, 2.0, 3.0)):
    m = trimesh.creation.box(extents=extents)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _sphere_points(n, rng, center=(0.0, 0.0, 0.0), radii=(1.0, 1.0, 1.0)):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    radii = np.asarray(radii, dtype=np.float64)
    p = d * radii + np.asarray(center, dtype=np.float64)
    # analytic outward normal of the ellipsoid Σ (x_k/r_k)² = 1 at p: ∝ (p − c)/r²
    n_true = (p - center) / radii**2
    return p, n_true / np.linalg.norm(n_true, axis=1, keepdims=True)


# ---------------------------------------------------------------------------------------
# sample_surface


def test_samples_lie_on_the_faces_with_their_outward_normals():
    v, f = _box((1.0, 2.0, 3.0))
    p, n = sample_surface(v, f, 20_000, seed=3)
    assert p.shape == n.shape == (20_000, 3)
    half = np.array([0.5, 1.0, 1.5])
    # every sample is on the box surface: on some face |x_k| = half_k, inside the others
    on_face = np.isclose(np.abs(p), half, rtol=0, atol=1e-12)
    assert on_face.any(axis=1).all()
    assert (np.abs(p) <= half + 1e-12).all()
    # the normal is the unit outward axis of that face
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    axis = np.argmax(on_face, axis=1)
    expected = np.zeros_like(n)
    expected[np.arange(len(p)), axis] = np.sign(p[np.arange(len(p)), axis])
    np.testing.assert_allclose(n, expected, atol=1e-12)


def test_samples_are_area_uniform():
    v, f = _box((1.0, 2.0, 3.0))
    p, n = sample_surface(v, f, 60_000, seed=0)
    axis = np.argmax(np.abs(n), axis=1)
    share = np.bincount(axis, minlength=3) / len(p)
    # face pairs normal to x, y, z have areas 2·(2·3), 2·(1·3), 2·(1·2) out of 22
    expected = np.array([12.0, 6.0, 4.0]) / 22.0
    sigma = np.sqrt(expected * (1 - expected) / len(p))
    assert (np.abs(share - expected) < 5 * sigma).all(), (share, expected)
    # and uniform within a face: the x = +0.5 face splits evenly into its two halves
    face = (axis == 0) & (p[:, 0] > 0)
    upper = (p[face, 2] > 0).mean()
    assert abs(upper - 0.5) < 5 * np.sqrt(0.25 / face.sum())


def test_sampling_is_deterministic_per_seed():
    v, f = _box()
    a = sample_surface(v, f, 1000, seed=7)
    b = sample_surface(v, f, 1000, seed=7)
    c = sample_surface(v, f, 1000, seed=8)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[0], c[0])


def test_degenerate_faces_are_never_sampled():
    v, f = _box()
    # add a zero-area face (a repeated vertex) far away from the box
    v2 = np.vstack([v, [[50.0, 50.0, 50.0]]])
    f2 = np.vstack([f, [[8, 8, 0]]])
    p, _ = sample_surface(v2, f2, 5000, seed=1)
    assert np.abs(p).max() <= 1.5 + 1e-12


@pytest.mark.parametrize(
    "vertices, faces, words",
    [
        (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), "empty"),
        (np.eye(3), None, "no faces"),
        (np.eye(3), np.zeros((0, 3), dtype=np.int64), "no faces"),
        (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]]), "NaN"),
        (np.array([[0, 0, 0], [1, 0, 0], [np.inf, 1, 0]]), np.array([[0, 1, 2]]), "infinite"),
        (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float), np.array([[0, 1, 2]]), "zero surface area"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float), np.array([[0, 1, 2]]), "single triangle"),
        (
            np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float),
            np.array([[0, 1, 2], [0, 2, 3]]),
            "flat",
        ),
        (np.eye(3), np.array([[0, 1, 5]]), "out of range"),
    ],
)
def test_bad_meshes_are_refused_in_one_line(vertices, faces, words):
    with pytest.raises(BuildError) as err:
        sample_surface(vertices, faces, 100)
    msg = str(err.value)
    assert words in msg and "\n" not in msg


def test_flat_mesh_allowed_on_request():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    p, n = sample_surface(v, [[0, 1, 2], [0, 2, 3]], 100, allow_flat=True)
    np.testing.assert_allclose(p[:, 2], 0.0)
    np.testing.assert_allclose(np.abs(n[:, 2]), 1.0)


def test_bad_count_is_refused():
    v, f = _box()
    with pytest.raises(BuildError, match="at least 1"):
        sample_surface(v, f, 0)


# ---------------------------------------------------------------------------------------
# estimate_normals


@pytest.mark.parametrize("radii", [(1.0, 1.0, 1.0), (2.0, 0.7, 1.2)])
def test_pca_normals_match_the_analytic_ones_and_point_outward(radii, rng):
    p, n_true = _sphere_points(8000, rng, center=(3.0, -1.0, 0.5), radii=radii)
    n = estimate_normals(p, k=16)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    dot = np.einsum("ij,ij->i", n, n_true)
    assert (dot > 0).all(), f"{(dot <= 0).sum()} normals point inward"
    assert np.mean(dot > 0.98) > 0.99, np.quantile(dot, [0.001, 0.01, 0.1])


def test_normals_of_several_components_all_point_outward(rng):
    a, na = _sphere_points(3000, rng, center=(0.0, 0.0, 0.0), radii=(1.0, 1.0, 1.0))
    b, nb = _sphere_points(3000, rng, center=(5.0, 0.0, 0.0), radii=(0.5, 1.0, 1.5))
    n = estimate_normals(np.vstack([a, b]), k=12)
    dot = np.einsum("ij,ij->i", n, np.vstack([na, nb]))
    assert (dot > 0).all()


def test_normals_of_many_small_components(rng):
    parts, truth = [], []
    for i in range(40):
        centre = (3.0 * (i % 8), 3.0 * (i // 8), 0.0)
        a, na = _sphere_points(150, rng, center=centre, radii=(0.5, 0.7, 0.6))
        parts.append(a)
        truth.append(na)
    n = estimate_normals(np.vstack(parts), k=10)
    dot = np.einsum("ij,ij->i", n, np.vstack(truth))
    assert (dot > 0).mean() > 0.995


def _noisy_scan(rng, sigma, n=20_000, outlier_count=100):
    """Points of a torus (diagonal ≈ 3.4) with Gaussian noise σ and uniform outliers in
    its box; (points, true normals of the clean points, outlier mask)."""
    m = trimesh.creation.torus(1.0, 0.35, major_sections=64, minor_sections=32)
    p, n = sample_surface(m.vertices, m.faces, n, seed=3)
    p = p + rng.normal(scale=sigma, size=p.shape)
    lo, hi = m.bounds
    out = rng.uniform(lo - 0.1, hi + 0.1, size=(outlier_count, 3))
    return np.vstack([p, out]), n, np.r_[np.zeros(len(p), bool), np.ones(outlier_count, bool)]


def test_outliers_of_a_noisy_scan_are_found_and_its_points_kept(rng):
    p, _, truth = _noisy_scan(rng, 0.005)
    bad = outliers(p)
    far = truth.copy()
    # outliers that landed in the noise shell of the surface are harmless: count the rest
    torus_distance = np.abs(np.hypot(np.hypot(p[:, 0], p[:, 1]) - 1.0, p[:, 2]) - 0.35)
    far &= torus_distance > 0.05
    assert bad[far].mean() > 0.9
    assert bad[~truth].mean() < 0.01
    # uneven density: a sparsely sampled half keeps its points
    sparse = p[~truth][(p[~truth][:, 0] < 0) | (rng.random((~truth).sum()) < 0.1)]
    assert outliers(sparse).mean() < 0.01


def test_outliers_that_vouch_for_each_other_are_found(rng):
    # 1 % stray points through the box: many have other stray points as their nearest
    # neighbours, so the local density ratio alone keeps them
    p, _, truth = _noisy_scan(rng, 0.005, n=50_000, outlier_count=500)
    torus_distance = np.abs(np.hypot(np.hypot(p[:, 0], p[:, 1]) - 1.0, p[:, 2]) - 0.35)
    far = truth & (torus_distance > 0.05)
    assert outliers(p, sparse_ratio=np.inf)[far].mean() < 0.9  # the local tests alone
    bad = outliers(p)
    assert bad[far].mean() > 0.97
    assert bad[~truth].mean() < 0.01


def test_noise_level_and_normals_of_a_noisy_scan(rng):
    clean, _, _ = _noisy_scan(rng, 0.0, n=10_000, outlier_count=0)
    assert noise_level(clean) < 0.003
    for sigma in (0.015, 0.03):  # 8 σ above the sample spacing (0.037)
        p, n_true, truth = _noisy_scan(rng, sigma, n=10_000, outlier_count=0)
        k, noise = normal_neighbours(p)
        assert 0.5 * sigma < noise < 1.5 * sigma
        assert k > 16
        dot = np.einsum("ij,ij->i", estimate_normals(p, k=k), n_true)
        assert (dot > 0).mean() > 0.999  # consistently outward
        assert np.median(dot) > 0.97
    assert normal_neighbours(clean)[0] == 16  # a clean sampling keeps the default


@pytest.mark.parametrize(
    "mesh, sides",
    [
        # a plate 6 σ thick, its sides ~8 spacings apart: the wide neighbourhood the noise
        # asks for (radius ~0.05) reaches across it from a point the noise moved inwards
        (trimesh.creation.box(extents=(1.0, 0.7, 0.06)), lambda p, n: (n[:, 2] > 0.9, n[:, 2] < -0.9)),
        # a tube with a wall 6 σ thick: two curved sides, one concave, facing each other
        (trimesh.creation.annulus(0.44, 0.5, 0.6, sections=128),
         lambda p, n: ((np.abs(n[:, 2]) < 0.1) & (np.hypot(p[:, 0], p[:, 1]) > 0.47),
                       (np.abs(n[:, 2]) < 0.1) & (np.hypot(p[:, 0], p[:, 1]) < 0.47))),
    ],
    ids=["plate", "tube"],
)
def test_normals_of_a_noisy_thin_wall_point_out_of_both_sides(mesh, sides):
    sigma = 0.01
    p, n_true = sample_surface(mesh.vertices, mesh.faces, 30_000, seed=4)
    noisy = p + np.random.default_rng(5).normal(scale=sigma, size=p.shape)
    k, noise = normal_neighbours(noisy)
    assert 0.8 * sigma < noise < 1.25 * sigma  # the other side's points are no noise
    dot = np.einsum("ij,ij->i", estimate_normals(noisy, k=k), n_true)
    # the orientation does not hop across the wall: both sides point outward
    outward = [float((dot[side] > 0).mean()) for side in sides(p, n_true)]
    assert min(outward) > 0.98, outward
    assert (dot > 0).mean() > 0.98
    assert np.median(dot) > 0.98


def test_normals_of_a_mesh_sample_agree_with_its_face_normals():
    m = trimesh.creation.torus(1.0, 0.35, major_sections=64, minor_sections=32)
    p, n_face = sample_surface(m.vertices, m.faces, 20_000, seed=2)
    n = estimate_normals(p, k=16)
    dot = np.einsum("ij,ij->i", n, n_face)
    assert (dot > 0).mean() > 0.999
    assert np.median(dot) > 0.99


def test_estimate_normals_refuses_too_few_or_bad_points():
    with pytest.raises(BuildError, match="at least 3"):
        estimate_normals(np.zeros((2, 3)))
    with pytest.raises(BuildError, match="NaN"):
        estimate_normals(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 0]]))


# ---------------------------------------------------------------------------------------
# Normalization


@pytest.mark.parametrize("unit", [1e-4, 1.0, 1e4])
def test_normalization_maps_to_unit_diagonal_and_back(unit, rng):
    p = (rng.normal(size=(500, 3)) * [1.0, 2.0, 0.5] + [7.0, -3.0, 2.0]) * unit
    norm = Normalization.from_points(p)
    q = norm.forward(p)
    lo, hi = q.min(axis=0), q.max(axis=0)
    assert np.linalg.norm(hi - lo) == pytest.approx(1.0, rel=1e-12)
    np.testing.assert_allclose(0.5 * (lo + hi), 0.0, atol=1e-12)
    np.testing.assert_allclose(norm.inverse(q), p, rtol=1e-12, atol=1e-12 * unit)


@pytest.mark.parametrize("unit", [1e-4, 1.0, 1e4])
def test_inverse_quadrics_give_signed_distance_in_input_units(unit, rng):
    center = np.array([10.0, 20.0, -5.0]) * unit
    radius = 2.0 * unit
    p, _ = _sphere_points(200, rng, center=center, radii=(radius,) * 3)
    norm = Normalization.from_points(p)
    # the exact sphere in normalised coordinates (a signed distance there) ...
    Q_norm = Qm.sphere(norm.forward(center[None])[0], radius * norm.scale)
    Q_in = norm.inverse_quadrics(Q_norm)
    # ... is the same sphere in input units, with |∇C| = 1 on it
    np.testing.assert_allclose(Q_in, Qm.sphere(center, radius), rtol=1e-9, atol=1e-9 * np.abs(Q_in).max())
    x = center + rng.normal(size=(50, 3)) * radius
    expected = np.linalg.norm(x - center, axis=1) - radius  # true signed distance
    c = Qm.evaluate(Q_in, x)
    near = np.abs(expected) < 0.05 * radius
    assert np.allclose(c[near], expected[near], rtol=0.05, atol=1e-12 * unit)
    # the defining identity C(p) = C'(s (p − c)) / s at arbitrary points, any quadric
    Q_any = Qm.unpack(rng.normal(size=10))
    np.testing.assert_allclose(
        Qm.evaluate(norm.inverse_quadrics(Q_any), x),
        Qm.evaluate(Q_any, norm.forward(x)) / norm.scale,
        rtol=1e-8,
        atol=1e-8 * np.abs(Qm.evaluate(Q_any, norm.forward(x))).max() / norm.scale,
    )
    np.testing.assert_allclose(norm.forward_quadrics(Q_in), Q_norm, rtol=1e-8, atol=1e-8 * np.abs(Q_norm).max())


def test_normalization_refuses_a_single_point():
    with pytest.raises(BuildError, match="zero size"):
        Normalization.from_points(np.ones((5, 3)))


# ---------------------------------------------------------------------------------------
# area per sample


def test_area_per_sample_of_a_sphere():
    from tetraquads.core.sampling import sample_areas

    m = trimesh.creation.icosphere(4)
    p, n = sample_surface(m.vertices, m.faces, 20_000, seed=1)
    a = sample_areas(p)
    assert a == pytest.approx(m.area / len(p), rel=0.1)


def test_winding_numbers_tell_inside_from_outside():
    """About 1 inside a closed surface with outward normals and 0 outside (−1 with the
    normals flipped), also beyond an edge whose strip of normals is the other face's;
    in between by the hole of an open one."""
    v, f = _box((1.0, 1.4, 0.8))
    p, n = sample_surface(v, f, 20000, seed=1)
    rng = np.random.default_rng(3)
    inside = rng.uniform(-0.35, 0.35, size=(300, 3)) * np.array([1.0, 1.4, 0.8])
    d = rng.normal(size=(300, 3))
    outside = 1.5 * d / np.abs(d / np.array([0.5, 0.7, 0.4])).max(axis=1, keepdims=True)  # scaled-up box
    w_in, w_out = winding_numbers(p, n, inside), winding_numbers(p, n, outside)
    assert np.abs(w_in - 1.0).max() < 0.15 and np.abs(w_out).max() < 0.15
    np.testing.assert_allclose(winding_numbers(p, -n, inside), -w_in, rtol=1e-12)
    # the normals within 0.03 of the edge x = 0.5, y = 0.7 swapped for the other face's
    strip = (p[:, 0] > 0.47) & (p[:, 1] > 0.67)
    swapped = n.copy()
    swapped[strip] = np.where(np.abs(n[strip, :1]) > 0.5, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    beyond = np.c_[np.full(20, 0.55), np.full(20, 0.75), np.linspace(-0.3, 0.3, 20)]
    assert (winding_numbers(p, swapped, beyond) < 0.25).all()
    top = p[:, 2] > 0.39  # an open box: its top removed
    hole = winding_numbers(p[~top], n[~top], [[0.0, 0.0, 0.4], [0.0, 0.0, 0.0]])
    assert 0.3 < hole[0] < 0.7 and hole[1] > hole[0]
    assert len(winding_numbers(p, n, np.zeros((0, 3)))) == 0


def test_winding_numbers_far_field_agrees_with_the_exact_sum():
    """Cells far from a query point summed as one dipole each: against the exact sum
    over every sample, at points at least 0.1 from a box's faces (inside and outside)."""
    from tetraquads.core.sampling import sample_areas

    v, f = _box((1.0, 1.4, 0.8))
    p, n = sample_surface(v, f, 20000, seed=1)
    rng = np.random.default_rng(3)
    q = rng.uniform(-1.0, 1.0, size=(400, 3)) * np.array([1.0, 1.4, 0.8])
    q = q[np.abs(np.abs(q) - [0.5, 0.7, 0.4]).min(axis=1) > 0.1]
    d = p[None] - q[:, None]
    exact = np.einsum("qsd,sd,qs->q", d, n, 1 / np.einsum("qsd,qsd->qs", d, d) ** 1.5) * sample_areas(p) / (4 * np.pi)
    assert np.abs(winding_numbers(p, n, q, samples=len(p)) - exact).max() < 0.03  # the far field's own error
    assert np.abs(winding_numbers(p, n, q) - exact).max() < 0.06  # with the near field's subset


def test_surface_tree_finds_the_exact_nearest_samples_from_off_the_surface():
    from tetraquads.core.sampling import surface_tree

    rng = np.random.default_rng(5)
    p = rng.normal(size=(3000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)  # samples of the unit sphere
    x = rng.uniform(-1.5, 1.5, size=(200, 3))  # queries off it, inside and out
    d, i = surface_tree(p).query(x, k=8)
    brute = np.linalg.norm(x[:, None, :] - p[None, :, :], axis=2)
    order = np.argsort(brute, axis=1)[:, :8]
    assert np.array_equal(i, order)
    assert np.allclose(d, np.take_along_axis(brute, order, axis=1))
