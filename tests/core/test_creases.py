"""Refinement of the band along sharp creases (core.tetrahedralize.crease_spread,
refine_marked, relocate, refine_creases) and its effect on a build (no bpy)."""

from __future__ import annotations

import math

import mesh_checks
import numpy as np
import pytest
import trimesh

from tetraquads.core import build as B
from tetraquads.core import tetrahedralize as T
from tetraquads.core.errors import BuildError
from tetraquads.core.extract import extract_zero_set
from tetraquads.core.params import BuildParams, FitParams
from tetraquads.core.sampling import face_areas_normals, sample_surface
from tetraquads.core.tetraquad import TetraQuad, tet_grid, tet_volumes


def _unit(x):
    x = np.asarray(x, dtype=np.float64)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _tet_sets(t):
    """The tets as a set of sorted corner tuples (independent of order and orientation)."""
    return set(map(tuple, np.sort(t, axis=1).tolist()))


@pytest.fixture(scope="module")
def grid():
    return tet_grid((0, 0, 0), (1, 1, 1), 6, jitter=0.2, seed=5)


# ---------------------------------------------------------------------------------------
# the crease measure


@pytest.mark.parametrize("theta", [20.0, 60.0, 90.0, 135.0, 180.0])
def test_spread_of_two_equal_sides_is_the_sine_of_half_their_angle(theta):
    rng = np.random.default_rng(int(theta))
    axis = _unit(rng.normal(size=3))
    other = _unit(np.cross(axis, _unit(rng.normal(size=3))))
    a = math.radians(theta)
    n1 = axis
    n2 = math.cos(a) * axis + math.sin(a) * other
    normals = np.array([n1] * 5 + [n2] * 5 + [n1] * 2 + [n2] * 2)
    tets = np.array([0] * 10 + [1] * 4)
    spread = T.crease_spread(tets, normals, 3)
    folded = min(a, math.pi - a)  # n nᵀ does not see a normal's sign: θ reads as 180° − θ beyond 90°
    assert spread[0] == pytest.approx(math.sin(folded / 2) ** 2, abs=1e-12)
    assert spread[1] == pytest.approx(math.sin(folded / 2) ** 2, abs=1e-12)
    assert spread[2] == 0.0  # no samples


def test_spread_ignores_orientation_noise_and_tets_with_too_few_samples():
    rng = np.random.default_rng(3)
    n = _unit(np.array([0.2, -0.4, 1.0]) + 0.05 * rng.normal(size=(200, 3)))  # ~3° of scatter
    flipped = n.copy()
    flipped[::2] *= -1.0  # an unoriented normal field is the same tensor
    tets = np.zeros(200, dtype=np.int64)
    spread = T.crease_spread(tets, n, 1)[0]
    assert spread < 0.01
    assert T.crease_spread(tets, flipped, 1)[0] == pytest.approx(spread, abs=1e-12)
    few = T.crease_spread(np.array([0, 0, -1, -1]), np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 0, 0]]), 1)
    assert few[0] == 0.0  # two samples (the others lie in no tet) are too few to judge


# ---------------------------------------------------------------------------------------
# local refinement and relocation


def test_refine_marked_is_refine_tets_done_locally(grid):
    v, t = grid
    rng = np.random.default_rng(2)
    for share in (0.005, 0.03):
        marked = rng.random(len(t)) < share
        v_all, t_all, _ = T.refine_tets(v, t, marked)
        v_loc, t_loc, parent = T.refine_marked(v, t, marked)
        # the same vertices (old ones first, at their indices) and the same tets
        assert len(v_loc) == len(v_all)
        np.testing.assert_array_equal(v_loc[: len(v)], v)
        order_all, order_loc = np.lexsort(v_all.T), np.lexsort(v_loc.T)
        np.testing.assert_array_equal(v_all[order_all], v_loc[order_loc])
        rename = np.empty(len(v_loc), dtype=np.int64)
        rename[order_loc] = order_all
        assert _tet_sets(rename[t_loc]) == _tet_sets(t_all)
        # conforming, oriented, each tet inside its parent, volumes kept per parent
        vol = tet_volumes(v_loc, t_loc)
        assert (vol > 0).all()
        assert mesh_checks.hanging_vertices(v_loc, t_loc) == 0
        np.testing.assert_allclose(np.bincount(parent, weights=vol, minlength=len(t)), tet_volumes(v, t), rtol=1e-12)
        lam = TetraQuad(v, t, np.zeros((len(v), 4, 4))).barycentric(v_loc[t_loc].mean(axis=1), parent)
        assert (lam > -1e-12).all()


def test_relocate_finds_the_tet_a_fresh_search_finds(grid):
    v, t = grid
    rng = np.random.default_rng(7)
    points = rng.uniform(0.05, 0.95, size=(3000, 3))
    before = TetraQuad(v, t, np.zeros((len(v), 4, 4))).locate(points)
    before[:10] = -1  # samples in no tet stay there
    marked = rng.random(len(t)) < 0.05
    v2, t2, parent = T.refine_marked(v, t, marked)
    after = T.relocate(v2, t2, parent, before, points)
    assert (after[:10] == -1).all()
    inside = after[10:]
    assert (inside >= 0).all()
    lam = TetraQuad(v2, t2, np.zeros((len(v2), 4, 4))).barycentric(points[10:], inside)
    assert (lam >= -1e-9).all()
    assert (parent[inside] == before[10:]).all()


# ---------------------------------------------------------------------------------------
# refinement along creases


def _cube_samples(count=20_000, seed=0):
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return sample_surface(np.asarray(box.vertices), np.asarray(box.faces), count, seed=seed, allow_flat=True)


def _distance_to_cube_edges(x):
    """Distance of points near the surface of the unit cube centred at 0 to its 12 edges."""
    a = np.sort(np.abs(x), axis=1)  # the two largest coordinates meet at an edge
    return np.hypot(0.5 - a[:, 1], 0.5 - a[:, 2])


@pytest.fixture(scope="module")
def cube_band():
    p, n = _cube_samples()
    params = BuildParams.from_dict(dict(resolution=0.1)).tets
    v, t = T.unit_band_tets(p / math.sqrt(3.0), params)  # the unit-diagonal frame
    p = p / math.sqrt(3.0)
    return v, t, p, n, TetraQuad(v, t, np.zeros((len(v), 4, 4))).locate(p)


def test_creases_refine_along_the_edges_of_a_cube_only(cube_band):
    v, t, p, n, ids = cube_band
    v2, t2, ids2, counts = T.refine_creases(v, t, p, n, ids, angle=60.0, levels=3)
    assert len(counts) == 3 and min(counts) > 0
    assert mesh_checks.hanging_vertices(v2, t2) == 0
    assert (tet_volumes(v2, t2) > 0).all()
    # the new vertices gather at the cube's edges (within a tet of them), next to none on a face's middle
    new = v2[len(v):] * math.sqrt(3.0)
    h = 0.1 * math.sqrt(3.0)
    assert np.median(_distance_to_cube_edges(new)) < min(h, 0.6 * np.median(_distance_to_cube_edges(v * math.sqrt(3.0))))
    face_middle = np.sort(np.abs(v2 * math.sqrt(3.0)), axis=1)[:, 1] < 0.5 - 2 * h
    assert face_middle[len(v):].mean() < 0.01 < 0.05 < face_middle[: len(v)].mean()  # the closure reaches a little farther
    # the samples' tets are where a fresh search finds them
    lam = TetraQuad(v2, t2, np.zeros((len(v2), 4, 4))).barycentric(p[ids2 >= 0], ids2[ids2 >= 0])
    assert (lam >= -1e-9).all() and (ids2 >= 0).sum() == (ids >= 0).sum()


def test_creases_shallower_than_the_angle_are_left_alone(cube_band):
    v, t, p, n, ids = cube_band
    v2, t2, ids2, counts = T.refine_creases(v, t, p, n, ids, angle=100.0, levels=3)  # the cube's are 90°
    assert counts == [] and v2 is v and t2 is t and ids2 is ids


def test_creases_stay_within_the_vertex_budget_sharpest_first(cube_band):
    v, t, p, n, ids = cube_band
    _, _, _, full = T.refine_creases(v, t, p, n, ids, angle=60.0, levels=3)
    cap = len(v) + 40
    v2, t2, _, counts = T.refine_creases(v, t, p, n, ids, angle=60.0, levels=3, max_vertices=cap)
    assert len(v) < len(v2) <= cap
    assert sum(counts) < sum(full)
    assert mesh_checks.hanging_vertices(v2, t2) == 0
    for cap in (len(v), len(v) - 10):  # no room: nothing is bisected
        v3, t3, _, counts = T.refine_creases(v, t, p, n, ids, angle=60.0, levels=3, max_vertices=cap)
        assert counts == [] and len(v3) == len(v) and len(t3) == len(t)


# ---------------------------------------------------------------------------------------
# a build


def _off_cube_normals(vertices, faces):
    """Share of the area of a zero set of the unit cube whose normal is more than 30° off
    the normal of the cube's face nearest to it."""
    area, normals = face_areas_normals(vertices, faces)
    c = vertices[faces].mean(axis=1)
    axis = np.argmax(np.abs(c), axis=1)
    face_normal = np.zeros_like(c)
    face_normal[np.arange(len(c)), axis] = np.sign(c[np.arange(len(c)), axis])
    off = np.einsum("ij,ij->i", normals, face_normal) < math.cos(math.radians(30.0))
    return float(area[off].sum() / area.sum())


def test_a_cube_built_with_crease_refinement_is_sharper_and_closer():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    fast = dict(samples=20_000, resolution=0.06, crease_budget=1.0)  # the refinement alone, not its budget
    results = {}
    for levels in (0, 3):
        r = B.build_from_mesh(v, f, BuildParams.from_dict(dict(fast, crease_levels=levels)))
        mv, mf = extract_zero_set(r.tetraquad)
        d = np.abs(np.max(np.abs(mv), axis=1) - 0.5)  # distance to the cube, near its faces
        results[levels] = (_off_cube_normals(mv, mf), float(d.mean()), r)
    off0, d0, r0 = results[0]
    off3, d3, r3 = results[3]
    assert off3 < 0.95 * off0
    assert d3 < 0.97 * d0
    assert r0.tetraquad.n_vertices < r3.tetraquad.n_vertices < 2 * r0.tetraquad.n_vertices
    history = r3.tetraquad.metadata["refinement_history"][0]
    assert history["crease_tets"] > 0 and r0.tetraquad.metadata["refinement_history"][0]["crease_tets"] == 0
    assert "creases" in r3.timings


def test_a_smooth_shape_is_not_refined():
    m = trimesh.creation.icosphere(subdivisions=4)
    r = B.build_from_mesh(np.asarray(m.vertices), np.asarray(m.faces), BuildParams.from_dict(dict(samples=8000, resolution=0.08)))
    assert r.tetraquad.metadata["refinement_history"][0]["crease_tets"] == 0


@pytest.mark.parametrize("kwargs, words", [
    (dict(crease_angle=0.0), "crease_angle must be in (0, 180]"),
    (dict(crease_angle=float("nan")), "crease_angle must be in (0, 180]"),
    (dict(crease_angle="60"), "crease_angle must be a number"),
    (dict(crease_levels=-1), "crease_levels must be ≥ 0"),
    (dict(crease_levels=1.5), "crease_levels must be an integer"),
    (dict(crease_budget=-0.1), "crease_budget must be a finite number ≥ 0"),
])
def test_crease_parameters_are_checked_in_one_line(kwargs, words):
    with pytest.raises(BuildError, match=None) as e:
        FitParams(**kwargs).validate()
    assert words in str(e.value) and "\n" not in str(e.value)
