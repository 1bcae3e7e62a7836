"""Band tetrahedralization (BCC lattice + refinement) and conforming refinement of
core.tetrahedralize (no bpy).  Coarse resolutions keep this file fast."""

from __future__ import annotations

import mesh_checks
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from tetraquads.core import tetrahedralize as T
from tetraquads.core.errors import BuildError
from tetraquads.core.sampling import Samples, sample_surface
from tetraquads.core.tetraquad import TetraQuad, tet_grid, tet_volumes


# ---------------------------------------------------------------------------------------
# independent checks


def _face_areas(v, faces):
    tri = v[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def _assert_conforming(v, t, boundary_area=None, rel=1e-9):
    """Every face is shared by at most two tets, and (when the region is known) the faces
    used once add up to the region's surface — a hanging node or a crack would add
    interior faces used once."""
    faces, counts = mesh_checks.boundary_faces(t)
    assert counts.max() <= 2, "a face is shared by more than two tets"
    if boundary_area is not None:
        area = _face_areas(v, faces[counts == 1]).sum()
        assert area == pytest.approx(boundary_area, rel=rel)


def _inside_band(v, t, x, k=16):
    """Whether points lie in some tet (candidates: the k nearest tet centroids)."""
    c = v[t].mean(axis=1)
    _, cand = cKDTree(c).query(x, k=min(k, len(t)))
    tq = TetraQuad(v, t, np.zeros((len(v), 4, 4)))
    hit = np.zeros(len(x), dtype=bool)
    for j in range(cand.shape[1]):
        hit |= (tq.barycentric(x, cand[:, j]) >= -1e-12).all(axis=1)
    return hit


def _rays_blocked(v, t, origin, directions, length, steps=300):
    """For each ray from ``origin``: does it pass through a band tet before ``length``?"""
    s = np.linspace(0.0, length, steps)
    pts = origin + directions[:, None, :] * s[None, :, None]
    return _inside_band(v, t, pts.reshape(-1, 3)).reshape(len(directions), steps).any(axis=1)


def _sphere_samples(count=20_000, radius=1.0, center=(0.0, 0.0, 0.0), cut_z=None, seed=0):
    m = trimesh.creation.icosphere(4)
    faces = m.faces if cut_z is None else m.faces[m.triangles_center[:, 2] < cut_z]
    p, n = sample_surface(m.vertices, faces, count, seed=seed, allow_flat=True)
    return p * radius + np.asarray(center, dtype=np.float64), n


# ---------------------------------------------------------------------------------------
# refine_tets


@pytest.fixture(scope="module")
def grid():
    return tet_grid((0, 0, 0), (1, 1, 1), 5, jitter=0.2, seed=4)


def test_refine_tets_is_conforming_oriented_and_conserves_volume(grid):
    v, t = grid
    rng = np.random.default_rng(1)
    marked = rng.random(len(t)) < 0.15
    v2, t2, parent = T.refine_tets(v, t, marked)
    # old vertices kept, new ones appended
    np.testing.assert_array_equal(v2[: len(v)], v)
    assert len(v2) > len(v)
    vol = tet_volumes(v2, t2)
    assert (vol > 0).all()
    _assert_conforming(v2, t2, boundary_area=6.0)
    assert mesh_checks.hanging_vertices(v2, t2) == 0
    # each output tet lies in its parent and the parents' volumes are conserved
    np.testing.assert_allclose(np.bincount(parent, weights=vol, minlength=len(t)), tet_volumes(v, t), rtol=1e-12)
    c = v2[t2].mean(axis=1)
    lam = TetraQuad(v, t, np.zeros((len(v), 4, 4))).barycentric(c, parent)
    assert (lam > -1e-12).all()
    # every marked tet was split; new vertices are midpoints of old edges' subdivisions
    assert (np.bincount(parent, minlength=len(t))[marked] >= 2).all()


def test_refine_tets_without_marks_changes_nothing(grid):
    v, t = grid
    v2, t2, parent = T.refine_tets(v, t, np.zeros(len(t), dtype=bool))
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(parent, np.arange(len(t)))


def test_repeated_refinement_keeps_tets_well_shaped(grid):
    v, t = grid

    def quality(v, t):
        e = np.linalg.norm(v[t[:, T.TET_EDGES[:, 0]]] - v[t[:, T.TET_EDGES[:, 1]]], axis=2)
        return tet_volumes(v, t) / e.max(axis=1) ** 3

    q0 = quality(v, t).min()
    for _ in range(5):
        centre = v[t].mean(axis=1)
        marked = np.linalg.norm(centre - 0.5, axis=1) < 0.25
        v, t, _ = T.refine_tets(v, t, marked)
    assert len(t) > 8 * 750
    assert quality(v, t).min() > 0.3 * q0
    _assert_conforming(v, t, boundary_area=6.0)
    # the marked region really got finer (the grid's edges are 0.2 and longer), the
    # corners far from it did not
    e = np.linalg.norm(v[t[:, 0]] - v[t[:, 1]], axis=1)
    dist = np.linalg.norm(v[t].mean(axis=1) - 0.5, axis=1)
    assert np.median(e[dist < 0.15]) < 0.25 * 0.2
    assert np.median(e[dist > 0.75]) >= 0.1


def test_refine_tets_accepts_indices_and_checks_length(grid):
    v, t = grid
    v2, t2, parent = T.refine_tets(v, t, np.array([0, 5]))
    assert (np.bincount(parent, minlength=len(t))[[0, 5]] >= 2).all()
    with pytest.raises(BuildError, match="one entry per tet"):
        T.refine_tets(v, t, np.zeros(3, dtype=bool))


def test_red_refine_is_conforming_with_eight_children(grid):
    v, t = grid
    v2, t2, parent = T.red_refine(v, t)
    assert len(t2) == 8 * len(t)
    np.testing.assert_array_equal(np.bincount(parent), 8)
    vol = tet_volumes(v2, t2)
    assert (vol > 0).all()
    np.testing.assert_allclose(np.bincount(parent, weights=vol), tet_volumes(v, t), rtol=1e-12)
    _assert_conforming(v2, t2, boundary_area=6.0)
    assert len(v2) == len(v) + len(T.unique_edges(t))


def test_red_refine_orients_every_child_of_any_parent():
    """Children come out positively oriented whatever the parents' orientation and
    whichever diagonal cuts their octahedron (the orientation is derived, not measured)."""
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 4, jitter=0.3, seed=7)
    flip = np.random.default_rng(1).random(len(t)) < 0.4
    t = t.copy()
    t[flip, 2], t[flip, 3] = t[flip, 3].copy(), t[flip, 2].copy()
    v2, t2, parent = T.red_refine(v, t)
    vol = tet_volumes(v2, t2)
    assert (vol > 0).all()
    np.testing.assert_allclose(np.bincount(parent, weights=vol), np.abs(tet_volumes(v, t)), rtol=1e-12)
    # each of the three ways of cutting the octahedron (its shortest diagonal) occurred
    c = v[t]
    mid = lambda i, j: 0.5 * (c[:, i] + c[:, j])  # noqa: E731
    diagonals = [np.linalg.norm(mid(0, 1) - mid(2, 3), axis=1), np.linalg.norm(mid(0, 2) - mid(1, 3), axis=1),
                 np.linalg.norm(mid(0, 3) - mid(1, 2), axis=1)]
    assert len(np.unique(np.argmin(np.stack(diagonals, 1), axis=1))) == 3


# ---------------------------------------------------------------------------------------
# band_tets


@pytest.fixture(scope="module")
def sphere_band():
    p, n = _sphere_samples(20_000, radius=1.0, center=(0.3, -0.2, 0.1))
    info: dict = {}
    v, t = T.band_tets(Samples.of(p, n), T.BandParams(resolution=0.08, band=1.5), info=info)
    return p, n, v, t, info


def test_band_contains_the_samples_in_tet_interiors(sphere_band):
    p, _, v, t, _ = sphere_band
    ids, lam = mesh_checks.locate_samples(v, t, p[::4])
    assert (ids >= 0).all(), f"{(ids < 0).sum()} samples outside the band"
    # the surface crosses tet interiors: no sample sits on a tet face
    assert np.mean(lam > 1e-9) > 0.999
    assert np.median(lam) > 0.02


def test_band_is_a_conforming_oriented_shell_near_the_samples(sphere_band):
    p, _, v, t, info = sphere_band
    assert (tet_volumes(v, t) > 0).all()
    _assert_conforming(v, t)
    assert np.unique(t).size == len(v)  # only used vertices
    # every tet's centroid-centred ball comes within band × h (+ the ball) of a sample
    diag = np.linalg.norm(np.ptp(p, axis=0))
    c = v[t].mean(axis=1)
    rho = np.linalg.norm(v[t] - c[:, None], axis=2).max(axis=1)
    d, _ = cKDTree(p).query(c)
    assert (d - rho < 1.5 * 0.08 * diag * (1 + 1e-6)).all()
    # a shell, not the whole ball: the centre and far outside points are not in it
    assert not _inside_band(v, t, np.array([[0.3, -0.2, 0.1], [0.3, -0.2, 2.5]])).any()
    # mean edge near the requested resolution
    e = np.linalg.norm(v[t[:, T.TET_EDGES[:, 0]]] - v[t[:, T.TET_EDGES[:, 1]]], axis=2)
    assert 0.6 * 0.08 * diag < e.mean() < 1.4 * 0.08 * diag
    assert info["tets"] == len(t) and info["seconds_lattice"] >= 0


def test_band_encloses_the_inside(sphere_band):
    _, _, v, t, _ = sphere_band
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert _rays_blocked(v, t, np.array([0.3, -0.2, 0.1]), d, 2.0).all()


def test_band_closes_holes_in_the_input():
    # a sphere with a cap cut off: a hole of radius ~0.18 of the diagonal
    p, n = _sphere_samples(20_000, cut_z=0.8, seed=1)
    rng = np.random.default_rng(2)
    cone = np.array([0.0, 0.0, 1.0]) + 0.15 * rng.normal(size=(80, 3))
    cone /= np.linalg.norm(cone, axis=1, keepdims=True)
    open_v, open_t = T.band_tets(Samples.of(p, n), T.BandParams(resolution=0.05, band=1.0, close=0.0))
    closed_v, closed_t = T.band_tets(Samples.of(p, n), T.BandParams(resolution=0.05, band=1.0, close=0.2))
    # without closing, rays leave through the hole; with it every ray hits the band
    assert not _rays_blocked(open_v, open_t, np.zeros(3), cone, 2.0).all()
    assert _rays_blocked(closed_v, closed_t, np.zeros(3), cone, 2.0).all()
    _assert_conforming(closed_v, closed_t)
    ids, _ = mesh_checks.locate_samples(closed_v, closed_t, p[::10])
    assert (ids >= 0).all()


def test_closure_distance_bound_is_below_the_exact_distance_to_the_closure():
    # the culling bound of the closure, from the two distance transforms, against an
    # exact transform of the kept voxels: never above it (no tet that may hold closure
    # tets is culled), and equal to it somewhere near the closure
    from scipy import ndimage

    p, _ = _sphere_samples(5_000, cut_z=0.8, seed=3)
    q = T.Normalization.from_points(p).forward(p)
    r, R, voxel = 0.05, 0.2, 0.01
    field = T._VoxelField(q, r, R, voxel)
    assert field.closes and field.keep.any()
    exact = ndimage.distance_transform_edt(~field.keep, sampling=voxel)
    assert (field.to_keep <= exact + 1e-6).all()
    near = (exact > 0) & (exact < 3 * voxel)
    assert np.isclose(field.to_keep[near], exact[near], atol=voxel).mean() > 0.5


def test_voxel_field_distance_is_within_its_slack_of_the_true_distance():
    # the grid's distances bound the true distance to the samples both ways, by the
    # slack the band's decisions rely on
    rng = np.random.default_rng(4)
    p, _ = _sphere_samples(3_000, cut_z=0.8, seed=4)
    q = T.Normalization.from_points(p).forward(p)
    field = T._VoxelField(q, 0.05, 0.2, 0.013)
    x = q.min(axis=0) + rng.uniform(-0.1, 1.1, size=(20_000, 3)) * (q.max(axis=0) - q.min(axis=0))
    true = cKDTree(q).query(x)[0]
    lower = field.sample_distance_lower_bound(x)
    upper = lower + 2.0 * field.slack
    assert (lower <= true + 1e-9).all() and (true <= upper + 1e-9).all()
    # and the slack is not loose by a factor: some points come more than half-way to it
    assert np.abs(true - (lower + field.slack)).max() > 0.5 * field.slack


def test_band_on_an_open_sheet_and_several_components():
    # an open, curved sheet (not flat) and two separate spheres
    x, y = np.meshgrid(np.linspace(-1, 1, 120), np.linspace(-1, 1, 120))
    sheet = np.stack([x.ravel(), y.ravel(), 0.3 * np.sin(2 * x.ravel()) * np.cos(y.ravel())], axis=1)
    a, _ = _sphere_samples(6000, radius=1.0, center=(4.0, 0.0, 0.0), seed=3)
    b, _ = _sphere_samples(6000, radius=1.2, center=(4.0, 3.5, 1.0), seed=4)
    pts = np.vstack([sheet, a, b])
    v, t = T.band_tets(Samples.of(pts), T.BandParams(resolution=0.03, band=1.5))
    ids, lam = mesh_checks.locate_samples(v, t, pts[::5])
    assert (ids >= 0).all()
    assert np.mean(lam > 1e-9) > 0.999
    # the spheres' centres are not filled and the gap between the parts is empty
    assert not _inside_band(v, t, np.array([[4.0, 0.0, 0.0], [4.0, 3.5, 1.0], [2.0, 0.0, 0.0]])).any()


@pytest.mark.parametrize("unit, offset", [(1e-4, 0.0), (1e4, 3e4)])
def test_band_works_in_tiny_and_huge_units(unit, offset):
    p, n = _sphere_samples(8000, seed=5)
    q = p * unit + offset
    v, t = T.band_tets(Samples.of(q, n), T.BandParams(resolution=0.1, band=1.5))
    assert (tet_volumes(v, t) > 0).all()
    # results are in the input's own coordinates: around the unit sphere, out to the
    # band's outer layer
    lo, hi = v.min(axis=0), v.max(axis=0)
    assert np.all(lo > offset - 2.5 * unit) and np.all(hi < offset + 2.5 * unit)
    assert np.all(lo < offset - 0.9 * unit) and np.all(hi > offset + 0.9 * unit)
    ids, lam = mesh_checks.locate_samples(v, t, q[::4])
    assert (ids >= 0).all() and np.mean(lam > 1e-9) > 0.999


def test_budget_is_checked_before_meshing_with_a_clear_message():
    p, n = _sphere_samples(5000, seed=6)
    estimate = T.estimate_band_tets(p, T.BandParams(resolution=0.01, band=1.5))
    assert estimate > 100_000
    stages: list[str] = []
    with pytest.raises(BuildError) as err:
        T.band_tets(Samples.of(p, n), T.BandParams(resolution=0.01, band=1.5, max_tets=100_000), progress=lambda s, f=0.0: stages.append(s))
    assert not any("lattice" in s for s in stages), stages  # refused before meshing
    msg = str(err.value)
    assert "budget of 100,000" in msg and "tets" in msg and "\n" not in msg
    assert "resolution" in msg


def test_progress_reports_stages_in_order():
    p, n = _sphere_samples(4000, seed=7)
    calls: list[tuple[str, float]] = []
    T.band_tets(Samples.of(p, n), T.BandParams(resolution=0.1, band=1.5), progress=lambda s, f=0.0: calls.append((s, f)))
    fractions = [f for _, f in calls]
    assert all(0.0 <= f <= 1.0 for f in fractions)
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert any("lattice" in s for s, _ in calls)


def _mean_ratio(v, t):
    """6√2·volume / (rms edge)³: 1 for a regular tet."""
    p = v[t]
    vol = np.abs(np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))) / 6
    e = np.linalg.norm(p[:, T.TET_EDGES[:, 0]] - p[:, T.TET_EDGES[:, 1]], axis=2)
    return 6 * np.sqrt(2) * vol / np.sqrt((e**2).mean(axis=1)) ** 3


def test_bcc_block_is_a_conforming_tiling_of_congruent_tets():
    v, t = T.bcc_tets((4, 3, 5))
    assert (tet_volumes(v, t) > 0).all()
    # twelve tets of volume 1/12 per cell away from the block's faces; every tet congruent
    assert np.allclose(tet_volumes(v, t), 1 / 12)
    e = np.sort(np.linalg.norm(v[t[:, T.TET_EDGES[:, 0]]] - v[t[:, T.TET_EDGES[:, 1]]], axis=2), axis=1)
    assert np.allclose(e, [np.sqrt(3) / 2] * 4 + [1, 1])
    q = _mean_ratio(v, t)
    assert np.allclose(q, q[0]) and q[0] > 0.92
    faces, counts = mesh_checks.boundary_faces(t)
    assert counts.max() <= 2, "a face is shared by more than two tets"
    # the box between the outermost centres is covered: its points all lie in some tet
    rng = np.random.default_rng(0)
    x = 0.5 + rng.random((2000, 3)) * (np.array([4, 3, 5]) - 1)
    assert _inside_band(v, t, x).all()


def test_red_refinement_of_the_lattice_keeps_its_quality():
    v, t = T.bcc_tets((3, 3, 3))
    q0 = _mean_ratio(v, t).min()
    for _ in range(2):
        v, t, _ = T.red_refine(v, t)
        _assert_conforming(v, t)
    assert _mean_ratio(v, t).min() == pytest.approx(q0, rel=1e-9)


def test_lattice_has_the_requested_mean_edge_covers_the_box_and_is_not_axis_aligned():
    lo, hi = np.array([-0.3, -0.2, -0.25]), np.array([0.35, 0.2, 0.25])
    v, t = T.lattice_tets(lo, hi, 0.15)
    assert T.mean_edge_length(v, t) == pytest.approx(0.15, rel=0.02)
    assert (tet_volumes(v, t) > 0).all()
    rng = np.random.default_rng(1)
    assert _inside_band(v, t, lo + rng.random((3000, 3)) * (hi - lo)).all()
    # no edge runs along an axis, and no two vertices share a coordinate along an axis
    # by the lattice's structure (a sample plane x = const never holds lattice vertices)
    e = T.unique_edges(t)
    d = v[e[:, 1]] - v[e[:, 0]]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert np.abs(d).max() < 0.99
    for k in range(3):
        assert np.min(np.abs(d[:, k])) > 1e-3
    # deterministic: the same box gives the same tets
    v2, t2 = T.lattice_tets(lo, hi, 0.15)
    assert np.array_equal(v, v2) and np.array_equal(t, t2)


def test_band_is_deterministic():
    p, n = _sphere_samples(6000, seed=9)
    a = T.band_tets(Samples.of(p, n), T.BandParams(resolution=0.08, band=1.5))
    b = T.band_tets(Samples.of(p, n), T.BandParams(resolution=0.08, band=1.5))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_estimate_is_the_right_order_of_magnitude(sphere_band):
    p, _, v, t, info = sphere_band
    assert 0.3 < info["estimate"] / len(t) < 3.0


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(points=np.zeros((3, 3))), "at least 4"),
        (dict(points=np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 1]])), "NaN"),
        (dict(points=np.ones((10, 3))), "zero size"),
        (dict(points=np.eye(3).tolist() + [[1, 1, 1]], resolution=0.0), "resolution"),
        (dict(points=np.eye(3).tolist() + [[1, 1, 1]], resolution=2.0), "resolution"),
        (dict(points=np.eye(3).tolist() + [[1, 1, 1]], normals=np.ones((2, 3))), "normals"),
    ],
)
def test_band_refuses_bad_input_in_one_line(kwargs, words):
    with pytest.raises(BuildError) as err:
        kwargs = dict(kwargs)
        samples = Samples.of(kwargs.pop("points"), kwargs.pop("normals", None))
        T.band_tets(samples, T.BandParams(band=1.5, **kwargs))
    assert words in str(err.value) and "\n" not in str(err.value)


def test_cell_keys_number_cells_in_their_lexicographic_order():
    """One int64 per cell, ordered as the rows sort, equal exactly where the rows are,
    also where the cells' box is too large to number (ranks then)."""
    from tetraquads.core.sampling import cell_keys as _cell_keys
    from tetraquads.core.tetrahedralize import occupied_voxels

    cells = np.random.default_rng(5).integers(-40, 40, size=(5000, 3))
    keys = _cell_keys(cells)
    order = np.lexsort(cells.T[::-1])
    assert (np.diff(keys[order]) >= 0).all()
    rows = np.unique(cells, axis=0)
    _, kfirst = np.unique(keys, return_index=True)
    np.testing.assert_array_equal(cells[kfirst], rows)
    huge = np.array([[0, 0, 0], [2**21, 2**21, 2**21], [2**21, 0, 5], [0, 0, 0]])
    np.testing.assert_array_equal(_cell_keys(huge), [0, 2, 1, 0])
    points = np.random.default_rng(6).uniform(-1, 1, size=(3000, 3))
    assert occupied_voxels(points, 0.25) == len(np.unique(np.floor(points / 0.25), axis=0))
