"""core.extract: the zero set as a watertight, outward-oriented triangle mesh."""

from __future__ import annotations

import numpy as np
import pytest

from tetraquads.core import quadric as q
from tetraquads.core.errors import TetraQuadError
from tetraquads.core.extract import (
    FLIP_COS,
    MAX_ERROR_FLOOR,
    _facing,
    crop_distance,
    crop_to_samples,
    extract_zero_set,
    fitted_accuracy,
    flip_slivers,
    marching_zero_set,
    project_to_zero_set,
    reference_subdivision,
    zero_set_components,
)
from tetraquads.core.tetraquad import TET_EDGES, TetraQuad, constant_tetraquad, tet_grid, tet_volumes

trimesh = pytest.importorskip("trimesh")

CENTER, RADIUS = np.array([0.07, -0.04, 0.05]), 0.63


def edge_counts(faces):
    """How many faces use each undirected edge, and each directed edge."""
    directed = faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    _, undirected = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    _, oriented = np.unique(directed, axis=0, return_counts=True)
    return undirected, oriented


def check_closed_surface(v, f):
    assert v.dtype == np.float64 and v.shape[1] == 3
    assert f.dtype == np.int64 and f.shape[1] == 3
    assert f.min() >= 0 and f.max() < len(v)
    assert len(np.unique(f)) == len(v)  # no unused vertices
    undirected, oriented = edge_counts(f)
    assert (undirected == 2).all()  # every edge shared by exactly two faces
    assert (oriented == 1).all()  # ... traversed once in each direction
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    return mesh


@pytest.mark.parametrize("subdivisions", [1, 2, 3])
def test_reference_subdivision(subdivisions):
    n = subdivisions
    mult, sub = reference_subdivision(n)
    assert len(mult) == (n + 1) * (n + 2) * (n + 3) // 6
    assert (mult.sum(axis=1) == n).all() and (mult >= 0).all()
    assert len(np.unique(mult, axis=0)) == len(mult)
    assert sub.shape == (n**3, 4)
    # as points of the unit tet: positive sub-tets of equal volume filling it
    unit = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    pts = mult / n @ unit
    vol = tet_volumes(pts, sub)
    np.testing.assert_allclose(vol, 1 / 6 / n**3)
    # conforming: every interior face is shared by two sub-tets, boundary faces lie on the
    # tet's faces, n² per face
    faces = np.sort(sub[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    uf, counts = np.unique(faces, axis=0, return_counts=True)
    assert set(counts.tolist()) <= {1, 2}
    boundary = uf[counts == 1]
    assert len(boundary) == 4 * n**2
    on_face = (mult[boundary] == 0).all(axis=1).any(axis=1)
    assert on_face.all()


def test_sphere_on_a_jittered_grid():
    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=7, jitter=0.2, seed=3)
    v, f = extract_zero_set(tq, subdivisions=2)
    mesh = check_closed_surface(v, f)
    assert mesh.euler_number == 2 and mesh.body_count == 1
    # vertices on the sphere (root-found on the cubic, not linearly interpolated)
    np.testing.assert_allclose(np.linalg.norm(v - CENTER, axis=1), RADIUS, atol=1e-12)
    # inscribed polyhedron: slightly below the ball's volume
    ball = 4 / 3 * np.pi * RADIUS**3
    assert 0.98 * ball < mesh.volume < ball
    # outward: every face normal points away from the centre
    radial = mesh.triangles_center - CENTER
    assert ((mesh.face_normals * radial).sum(axis=1) > 0).all()


def test_finer_subdivision_converges_to_the_volume():
    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=4, jitter=0.15, seed=4)
    ball = 4 / 3 * np.pi * RADIUS**3
    errors = []
    for n in (1, 2, 4):
        v, f = extract_zero_set(tq, subdivisions=n)
        errors.append(ball - check_closed_surface(v, f).volume)
    assert errors[0] > errors[1] > errors[2] > 0
    assert errors[2] < 0.015 * ball


def torus_tetraquad(R=0.6, r=0.22, n=8, seed=5):
    """Each vertex carries the sphere of radius r around its nearest point on the core
    circle of a torus: the blended field's zero set is a torus-like tube (genus 1)."""
    v, t = tet_grid((-1, -1, -0.5), (1, 1, 0.5), (n, n, n // 2), jitter=0.2, seed=seed)
    radial = np.linalg.norm(v[:, :2], axis=1)
    c = np.zeros_like(v)
    c[:, :2] = R * v[:, :2] / np.maximum(radial, 1e-9)[:, None]
    Q = np.stack([q.sphere(ci, r) for ci in c])
    return TetraQuad(v, t, Q)


def test_torus_like_field():
    tq = torus_tetraquad()
    v, f = extract_zero_set(tq, subdivisions=2, tolerance=0.0)  # the uniform marching triangles
    mesh = check_closed_surface(v, f)
    assert mesh.euler_number == 0 and mesh.body_count == 1  # one handle
    # vertices on the zero set of the cubic field
    np.testing.assert_allclose(tq.field(v), 0.0, atol=1e-10)
    # oriented towards C > 0: the face normal agrees with ∇C at the face centre
    g = tq.gradient(mesh.triangles_center)
    cos = (mesh.face_normals * g).sum(axis=1) / np.linalg.norm(g, axis=1)
    assert (cos > 0).mean() > 0.999 and np.median(cos) > 0.95
    assert mesh.volume > 0
    # roughly the torus (blending sphere centres along chords of the core circle thins the
    # tube a little): distance to the core circle ≈ r
    d = np.hypot(np.linalg.norm(v[:, :2], axis=1) - 0.6, v[:, 2])
    assert np.median(np.abs(d - 0.22)) < 0.02 and np.abs(d - 0.22).max() < 0.2


def test_vertices_are_root_found_not_interpolated(rng):
    # a spatially varying field: linear interpolation of the end values would miss C = 0
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 4, jitter=0.2, seed=6)
    A = rng.normal(scale=0.1, size=(len(v), 4, 4))
    Q = q.ellipsoid((0, 0, 0), (0.7, 0.6, 0.5)) + 0.5 * (A + np.swapaxes(A, 1, 2))
    tq = TetraQuad(v, t, Q)
    verts, faces = extract_zero_set(tq, subdivisions=1)
    check_closed_surface(verts, faces)
    np.testing.assert_allclose(tq.field(verts), 0.0, atol=1e-10)


def test_no_surface_gives_empty_arrays():
    outside = constant_tetraquad(q.sphere((5.0, 0.0, 0.0), 0.5), n=2)  # C > 0 everywhere
    inside = constant_tetraquad(q.sphere((0.0, 0.0, 0.0), 10.0), n=2)  # C < 0 everywhere
    for tq in (outside, inside):
        v, f = extract_zero_set(tq)
        assert v.shape == (0, 3) and f.shape == (0, 3)
        assert v.dtype == np.float64 and f.dtype == np.int64


def test_tet_subset():
    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=5, jitter=0.2, seed=7)
    full_v, full_f = extract_zero_set(tq)
    C = q.evaluate(tq.quadrics[0], tq.vertices)[tq.tets]
    lo, hi = tq.vertices[tq.tets].min(axis=1), tq.vertices[tq.tets].max(axis=1)
    near = (np.abs(np.linalg.norm(0.5 * (lo + hi) - CENTER, axis=1) - RADIUS) < np.linalg.norm(hi - lo, axis=1))
    assert near.sum() < tq.n_tets
    v, f = extract_zero_set(tq, tets=near)  # every crossed tet: the same closed surface
    assert len(f) == len(full_f)
    check_closed_surface(v, f)
    np.testing.assert_allclose(trimesh.Trimesh(v, f).volume, trimesh.Trimesh(full_v, full_f).volume)
    half = np.flatnonzero(near)[: near.sum() // 2]
    v, f = extract_zero_set(tq, tets=half)  # a patch: open, but still consistently oriented
    undirected, oriented = edge_counts(f)
    assert (undirected == 1).any() and (oriented == 1).all()
    assert not trimesh.Trimesh(v, f, process=False).is_watertight
    assert extract_zero_set(tq, tets=[])[0].shape == (0, 3)
    assert (C > 0).any() and (C < 0).any()


def test_bad_arguments():
    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=2)
    with pytest.raises(TetraQuadError, match="subdivisions must be between 1 and 16, got 0"):
        extract_zero_set(tq, subdivisions=0)
    with pytest.raises(TetraQuadError, match=r"tet indices out of range: valid indices are 0\.\.47"):
        extract_zero_set(tq, tets=[0, 48])
    with pytest.raises(TetraQuadError, match=r"tets mask must have one entry per tet \(48\)"):
        extract_zero_set(tq, tets=np.ones(5, bool))


# ---------------------------------------------------------------------------------------
# adaptive refinement and crop


def _max_deviation(v, f):
    """Largest distance of the triangles' centroids and edge midpoints from the sphere."""
    tri = v[f]
    pts = np.concatenate([tri.mean(axis=1), 0.5 * (tri + np.roll(tri, 1, axis=1)).reshape(-1, 3)])
    return np.abs(np.linalg.norm(pts - CENTER, axis=1) - RADIUS).max()


def test_refinement_follows_the_curvature_and_stays_closed():
    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=4, jitter=0.15, seed=8)
    uniform_v, uniform_f = extract_zero_set(tq, subdivisions=2, tolerance=0.0)
    v, f = extract_zero_set(tq, subdivisions=2, tolerance=1e-3)
    mesh = check_closed_surface(v, f)
    assert mesh.euler_number == 2 and mesh.body_count == 1
    np.testing.assert_allclose(np.linalg.norm(v - CENTER, axis=1), RADIUS, atol=1e-9)  # new vertices on C = 0
    assert len(f) > 2 * len(uniform_f)
    assert _max_deviation(v, f) < 0.25 * _max_deviation(uniform_v, uniform_f)
    # the split criterion holds at the end: no edge midpoint is farther than the tolerance
    # (× the tets' mean edge, here about 0.5) from the sphere after the last round
    tri = v[f]
    mids = 0.5 * (tri + np.roll(tri, 1, axis=1)).reshape(-1, 3)
    edge = np.linalg.norm(tq.vertices[tq.tets[:, 0]] - tq.vertices[tq.tets[:, 1]]).mean()
    assert np.abs(np.linalg.norm(mids - CENTER, axis=1) - RADIUS).max() < 3e-3 * max(edge, 1.0)


def test_refinement_leaves_flat_parts_alone():
    plane = np.zeros((4, 4))
    plane[0, 3] = plane[3, 0] = 0.5  # C = x - 0.13 (gradient (1, 0, 0))
    plane[3, 3] = -0.13
    tq = constant_tetraquad(plane, n=4, jitter=0.2, seed=9)
    v0, f0 = extract_zero_set(tq, tolerance=0.0)
    v1, f1 = extract_zero_set(tq)
    assert len(f1) == len(f0) > 0
    np.testing.assert_allclose(v1[:, 0], 0.13, atol=1e-12)


def test_refined_vertices_lie_on_the_field_of_their_tet():
    # a spatially varying field: each new vertex is on the zero set of the tet it lies in
    tq = torus_tetraquad(n=6)
    v, f = extract_zero_set(tq, subdivisions=1, tolerance=1e-3)
    check_closed_surface(v, f)
    assert len(f) > len(extract_zero_set(tq, subdivisions=1, tolerance=0.0)[1])
    np.testing.assert_allclose(tq.field(v), 0.0, atol=1e-9)


def test_project_to_zero_set_moves_points_onto_the_surface():
    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=3)
    rng = np.random.default_rng(3)
    d = rng.normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = CENTER + (RADIUS + rng.uniform(-0.05, 0.05, size=(50, 1))) * d
    ids = tq.locate(p)
    out, ok = project_to_zero_set(tq, p, ids, 0.2)
    assert ok.all()
    np.testing.assert_allclose(np.linalg.norm(out - CENTER, axis=1), RADIUS, atol=1e-12)
    np.testing.assert_allclose((out - CENTER) / RADIUS, d, atol=1e-9)  # along the gradient
    # beyond reach: not moved, reported
    far, ok = project_to_zero_set(tq, p, ids, 1e-4)
    moved = np.abs(np.linalg.norm(p - CENTER, axis=1) - RADIUS) > 1e-4
    assert not ok[moved].any() and np.array_equal(far[moved], p[moved])


def _boundary_loops(faces):
    """Number of boundary loops of a triangle mesh (components of its one-face edges)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    undirected = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    edges, count = np.unique(undirected, axis=0, return_counts=True)
    b = edges[count == 1]
    if len(b) == 0:
        return 0
    n = int(faces.max()) + 1
    label = connected_components(coo_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(n, n)), directed=False)[1]
    return len(np.unique(label[b[:, 0]]))


def _face_size(vertices, faces):
    """Typical edge of a triangle mesh: √(median of twice the face areas)."""
    from tetraquads.core.sampling import face_areas_normals

    return float(np.sqrt(np.median(2 * face_areas_normals(vertices, faces)[0])))


def test_crop_keeps_the_part_near_the_samples():
    """Random samples on two caps of a sphere whose zero set is the whole sphere: the crop
    keeps the two caps, each cut open along one loop — its rim eroded to within
    CROP_NEAR spacings (plus a face) of the samples' edge, not left out to the crop
    distance; the gaps between random samples inside a cap stay closed — and drops a
    speck of mesh that hardly any sample is nearest to."""
    from scipy.spatial import cKDTree

    from tetraquads.core.extract import CROP_NEAR
    from tetraquads.core.sampling import sample_spacing

    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=5, jitter=0.1, seed=10)
    v, f = extract_zero_set(tq)
    rng = np.random.default_rng(4)
    d = rng.normal(size=(6000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    on_caps = (d[:, 2] > 0.2) | (d[:, 2] < -0.6)  # the rest is a "hole fill"
    samples = CENTER + RADIUS * d[on_caps]
    distance = crop_distance(tq, samples)
    spacing = sample_spacing(samples)
    assert 0.0 < distance < 0.5 * RADIUS and distance >= 3 * spacing
    # a speck: a small tetrahedron's surface at one sample, apart from the sphere
    speck = samples[0] + 0.2 * spacing * np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    fv = np.concatenate([v, speck])
    ff = np.concatenate([f, len(v) + np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])])
    cv, cf = crop_to_samples(fv, ff, samples, distance)
    assert 0 < len(cf) < len(f) and len(np.unique(cf)) == len(cv)
    label = zero_set_components(cf, len(cv))
    assert len(np.unique(label)) == 2 and _boundary_loops(cf) == 2
    # every face beyond the caps' edges lies within CROP_NEAR spacings and a face of them
    z = (cv[cf].mean(axis=1) - CENTER)[:, 2] / RADIUS
    face = _face_size(cv, cf)
    beyond = (z < 0.2) & (z > -0.6)
    edge = np.concatenate([samples[np.abs(d[on_caps, 2] - 0.2) < 0.05], samples[np.abs(d[on_caps, 2] + 0.6) < 0.05]])
    reach = cKDTree(edge).query(cv[cf[beyond]].mean(axis=1))[0]
    assert beyond.any() and reach.max() < CROP_NEAR * spacing + 2 * face, (reach.max() / spacing, face / spacing)
    assert reach.max() < 0.6 * distance
    undirected, oriented = edge_counts(cf)
    assert (undirected == 1).any() and (oriented == 1).all()  # open, still consistently oriented
    with pytest.raises(TetraQuadError, match="cropping needs the samples"):
        crop_to_samples(v, f, np.zeros((0, 3)), distance)


def test_crop_erodes_the_fold_round_a_sheets_edge_without_a_cut():
    """Random samples on a flat disk and a zero set that folds round its edge (a flat
    closed ellipsoid a little wider than the disk), all of it within the crop distance:
    no face is dropped by distance, yet the fold goes — both sides are kept out to
    within CROP_NEAR spacings and a face of the disk's edge, each one piece with one
    boundary loop."""
    from tetraquads.core.extract import CROP_NEAR
    from tetraquads.core.sampling import sample_spacing

    rng = np.random.default_rng(8)
    r, a = np.sqrt(rng.uniform(size=8000)), rng.uniform(0, 2 * np.pi, size=8000)
    samples = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)], 1)
    spacing = sample_spacing(samples)
    m = trimesh.creation.icosphere(subdivisions=6)
    v = np.asarray(m.vertices) * np.array([1.1, 1.1, 0.02])
    f = np.asarray(m.faces)
    distance = 1.0  # the whole fold is within it
    cv, cf = crop_to_samples(v, f, samples, distance)
    centroid = cv[cf].mean(axis=1)
    radius = np.linalg.norm(centroid[:, :2], axis=1)
    face = _face_size(cv, cf)
    assert radius.max() < 1 + CROP_NEAR * spacing + 2 * face, ((radius.max() - 1) / spacing, face / spacing)
    inner = np.linalg.norm(v[f].mean(axis=1)[:, :2], axis=1) < 0.95
    assert len(cf) >= inner.sum()
    label = zero_set_components(cf, len(cv))
    assert len(np.unique(label)) == 2 and _boundary_loops(cf) == 2
    assert (centroid[:, 2] > 0).sum() > 0.45 * len(cf) and (centroid[:, 2] < 0).sum() > 0.45 * len(cf)


def _grid_sheet(profile, width, n_across, n_along):
    """A triangulated sheet: the curve ``profile(u)`` (M,) → (M, 2) in the xz-plane at
    u = linspace(0, 1, n_across), swept along y over [−width/2, width/2]."""
    u = np.linspace(0.0, 1.0, n_across)
    y = np.linspace(-0.5 * width, 0.5 * width, n_along)
    xz = profile(u)
    v = np.stack([np.repeat(xz[:, 0], n_along), np.tile(y, n_across), np.repeat(xz[:, 1], n_along)], 1)
    i, j = np.meshgrid(np.arange(n_across - 1), np.arange(n_along - 1), indexing="ij")
    a = (i * n_along + j).ravel()
    f = np.concatenate([np.stack([a, a + n_along, a + 1], 1), np.stack([a + 1, a + n_along, a + n_along + 1], 1)])
    return v, f


def _turn_from_z(vertices, faces):
    """Each face's angle (degrees) from the z axis, either orientation."""
    from tetraquads.core.sampling import face_areas_normals

    return np.degrees(np.arccos(np.clip(np.abs(face_areas_normals(vertices, faces)[1][:, 2]), 0.0, 1.0)))


def test_crop_peels_the_start_of_the_fold_the_rim_keeps_but_not_a_crease():
    """A flat square of random samples (normal +z) and a zero set that goes on past one
    edge and bends down through 90° within CROP_NEAR spacings of it.  Given the
    samples' normals, the crop peels the faces of that bend turned more than CROP_TURN
    from every nearby sample's normal, and keeps the ones below it; without normals it
    keeps the bend.  A sheet bent through 90° round a crease of radius one spacing,
    sampled all over (normals: the sheet's own), loses no face to the peel, also where
    its boundary crosses the crease."""
    from tetraquads.core.extract import CROP_NEAR, CROP_TURN
    from tetraquads.core.sampling import sample_spacing, sample_surface

    rng = np.random.default_rng(12)
    samples = np.concatenate([rng.uniform(-1.0, 1.0, size=(3000, 2)), np.zeros((3000, 1))], 1)
    normals = np.tile([0.0, 0.0, 1.0], (len(samples), 1))
    spacing = sample_spacing(samples)
    w = 1.2 * spacing  # the bend's arc length past the edge x = 1
    rho = w / (0.5 * np.pi)

    def flat_then_bend(u):
        s = -1.0 + u * (2.0 + w)  # arc length from x = −1
        phi = np.clip(s - 1.0, 0.0, None) / rho
        x = np.where(s <= 1.0, s, 1.0 + rho * np.sin(phi))
        return np.stack([x, -rho * (1.0 - np.cos(phi))], 1)

    v, f = _grid_sheet(flat_then_bend, 2.0, int((2.0 + w) / (0.2 * spacing)), 60)
    plain = crop_to_samples(v, f, samples, 1.0)
    peeled = crop_to_samples(v, f, samples, 1.0, normals)
    turn_plain, turn_peeled = _turn_from_z(*plain), _turn_from_z(*peeled)
    assert turn_plain.max() > 80.0  # without normals the bend stays
    face = np.degrees(0.2 * spacing / rho)  # one face's turn
    assert turn_peeled.max() < CROP_TURN + face, turn_peeled.max()
    kept = turn_peeled < CROP_TURN - face
    assert kept.sum() == (turn_plain < CROP_TURN - face).sum()  # nothing below the turn goes
    assert _boundary_loops(peeled[1]) == 1 and len(np.unique(zero_set_components(peeled[1], len(peeled[0])))) == 1

    r = spacing  # the crease's radius

    def bent(u):
        s = -1.0 + u * (2.0 + 0.5 * np.pi * r)
        phi = np.clip(s, 0.0, 0.5 * np.pi * r) / r
        x = np.where(s < 0, s, r * np.sin(phi))
        z = np.where(s < 0, 0.0, r * (1.0 - np.cos(phi))) + np.clip(s - 0.5 * np.pi * r, 0.0, None)
        return np.stack([x, z], 1)

    v, f = _grid_sheet(bent, 2.0, int((2.0 + 0.5 * np.pi * r) / (0.2 * spacing)), 60)
    crease = sample_surface(v, f, 6000, seed=3)
    assert (_turn_from_z(v, f) > 80.0).any()
    cv, cf = crop_to_samples(v, f, crease.points, 1.0, crease.normals)
    assert len(cf) > 0.99 * len(f) and _boundary_loops(cf) == 1
    np.testing.assert_array_equal(cf, crop_to_samples(v, f, crease.points, 1.0)[1])  # the peel took nothing


def test_crop_zero_set_crops_with_the_fields_normals_at_the_samples():
    """crop_zero_set: the crop at crop_distance with ∇C/|∇C| at each sample — on a
    sphere's TetraQuad the radial normals — and the normals must match the samples."""
    from tetraquads.core.extract import crop_zero_set

    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=5, jitter=0.1, seed=10)
    v, f = extract_zero_set(tq)
    rng = np.random.default_rng(4)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    samples = CENTER + RADIUS * d[d[:, 2] > 0.2]
    cv, cf = crop_zero_set(tq, v, f, samples)
    radial = (samples - CENTER) / RADIUS
    ev, ef = crop_to_samples(v, f, samples, crop_distance(tq, samples), radial)
    assert 0 < len(cf) < len(f)
    np.testing.assert_array_equal(cf, ef)
    np.testing.assert_allclose(cv, ev)
    with pytest.raises(TetraQuadError, match="sample normals for"):
        crop_to_samples(v, f, samples, 0.1, radial[:-1])


def test_bad_tolerance():
    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=2)
    with pytest.raises(TetraQuadError, match="tolerance must be a finite number"):
        extract_zero_set(tq, tolerance=-1.0)


def _midpoint_deviation(v, f):
    tri = v[f]
    mids = 0.5 * (tri + np.roll(tri, 1, axis=1)).reshape(-1, 3)
    return np.abs(np.linalg.norm(mids - CENTER, axis=1) - RADIUS)


def _sphere_with_residual(rms):
    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=4, jitter=0.15, seed=8)
    tq.metadata = {"residual": {"rms_value_input_units": rms}}
    edge = np.linalg.norm(tq.vertices[tq.tets[:, TET_EDGES[:, 0]]] - tq.vertices[tq.tets[:, TET_EDGES[:, 1]]],
                          axis=2).mean(axis=1)
    return tq, edge


def test_refinement_goes_down_to_the_fitted_accuracy():
    """A TetraQuad fitted more closely than the tet-relative tolerance gets a mesh whose
    edge midpoints are within its rms residual of C = 0."""
    tol = 3e-3
    tq, edge = _sphere_with_residual(1.0)
    rms = 0.5 * tol * edge.min()  # below every tet's tet-relative error, above its floor
    tq.metadata["residual"]["rms_value_input_units"] = rms
    plain_v, plain_f = extract_zero_set(tq, tolerance=tol, max_error=0.0)
    v, f = extract_zero_set(tq, tolerance=tol, max_rounds=8)
    check_closed_surface(v, f)
    assert _midpoint_deviation(plain_v, plain_f).max() > rms  # the tet-relative rule alone stops short of it
    assert _midpoint_deviation(v, f).max() <= rms
    assert len(f) > len(plain_f)


def test_a_tiny_residual_refines_no_further_than_the_floor():
    tq, _ = _sphere_with_residual(1e-15)
    v, f = extract_zero_set(tq, tolerance=3e-3, max_rounds=8)
    v4, f4 = extract_zero_set(tq, tolerance=3e-3 / MAX_ERROR_FLOOR, max_rounds=8, max_error=0.0)
    assert len(f) == len(f4)
    np.testing.assert_array_equal(v, v4)


@pytest.mark.parametrize("residual", [None, "1e-4", [1e-4], {"rms_value_input_units": "x"},
                                      {"rms_value_input_units": float("nan")}, {"rms_value_input_units": -1e-4},
                                      {"rms_value_input_units": True}, {"rms_value_input_units": {"a": 1}}])
def test_metadata_without_a_usable_residual_keeps_the_tet_relative_rule(residual):
    tq, _ = _sphere_with_residual(1.0)
    tq.metadata = {} if residual is None else {"residual": residual}
    assert fitted_accuracy(tq) == 0.0
    v, f = extract_zero_set(tq)
    v0, f0 = extract_zero_set(tq, max_error=0.0)
    np.testing.assert_array_equal(f, f0)


@pytest.mark.parametrize("bad", [-1e-3, float("nan"), float("inf")])
def test_bad_max_error(bad):
    tq, _ = _sphere_with_residual(1e-4)
    with pytest.raises(TetraQuadError, match="max_error must be a finite number"):
        extract_zero_set(tq, max_error=bad)


def test_sliver_flips_turn_faces_towards_the_gradient_and_keep_the_surface_closed():
    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=6, jitter=0.25, seed=3)
    v, f, face_tet, _ = marching_zero_set(tq, 2)
    flipped = flip_slivers(tq, v, f, face_tet)
    before = _facing(tq, v, f, face_tet)
    # a flip keeps each face's index, and its tet stays the one the face came from
    after = _facing(tq, v, flipped, face_tet)
    assert (before < FLIP_COS).sum() >= 5  # the jittered grid leaves slivers to flip
    assert (after < FLIP_COS).sum() <= 0.5 * (before < FLIP_COS).sum()
    assert after.min() >= before.min() - 1e-12  # a flip only raises the worse of its two faces
    check_closed_surface(v, flipped)
    np.testing.assert_array_equal(np.unique(flipped), np.unique(f))  # same vertices, all on C = 0
    area = lambda faces: trimesh.Trimesh(v, faces, process=False).area  # noqa: E731
    assert abs(area(flipped) - area(f)) < 1e-2 * area(f)  # no folds: the area stays


def test_sliver_flips_leave_a_good_mesh_alone():
    plane = np.zeros((4, 4))
    plane[0, 3] = plane[3, 0] = 0.5  # C = x - 0.13
    plane[3, 3] = -0.13
    tq = constant_tetraquad(plane, n=4, jitter=0.2, seed=9)
    v, f, face_tet, _ = marching_zero_set(tq, 2)
    np.testing.assert_array_equal(flip_slivers(tq, v, f, face_tet), f)


def test_the_connectivity_alone_is_the_full_marching_without_its_vertices():
    tq = constant_tetraquad(q.sphere(CENTER, RADIUS), n=5, jitter=0.2, seed=4)
    v, f, face_tet, sel = marching_zero_set(tq, 2)
    none, f2, face_tet2, sel2 = marching_zero_set(tq, 2, positions=False)
    assert none is None and len(v) == f2.max() + 1
    np.testing.assert_array_equal(f2, f)
    np.testing.assert_array_equal(face_tet2, face_tet)
    np.testing.assert_array_equal(sel2, sel)
