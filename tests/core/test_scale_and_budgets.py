"""Geometry at any scale and offset, budgets checked before allocation, and results that
cannot be right refused or flagged.

- Files keep their vertices at scales 1e-9 … 1e12 and offsets up to 1e12 (the vertex
  merge is relative; trimesh's absolute one collapsed them), and a build at those
  scales and offsets returns a surface on the input's sphere to a fraction of the
  resolution; far from the origin for its size it carries its box centre as origin
  (its quadrics in a local frame), near it origin 0.
- Over-budget builds (tets, memory, the closure's volume) are refused before the
  meshing starts, naming the budget; the estimates stay within a factor of the truth.
- No zero set is refused; a surface of the wrong area or open where the input is
  closed gets a warning; four distinct points repeated do not pass for 20.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from tetraquads.core import build as B
from tetraquads.core.budget import GIB, Budget, build_bytes, machine_memory, memory_budget
from tetraquads.core.errors import BuildError, FormatError
from tetraquads.core.extract import extract_zero_set
from tetraquads.core.io import load_geometry, merge_coincident_vertices
from tetraquads.core.params import BuildParams

from mesh_checks import write_obj

FAST = dict(samples=3000, resolution=0.12, seed=1)


def _ply(path, v, f):
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty double x\nproperty double y\n"
            f"property double z\nelement face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"], rec["i"] = 3, f
    path.write_bytes(head.encode() + np.asarray(v, "<f8").tobytes() + rec.tobytes())


@pytest.mark.parametrize("scale, offset", [(1e-9, 0.0), (1e12, 0.0), (1.0, 1e11), (1.0, 1e12), (1e3, 1e12), (1e-9, 1.0)])
@pytest.mark.parametrize("writer", [write_obj, _ply])
def test_files_keep_their_vertices_at_any_scale_and_offset(tmp_path, scale, offset, writer):
    sphere = trimesh.creation.icosphere(subdivisions=3)
    seams = np.concatenate([sphere.vertices, sphere.vertices[:50]])  # duplicated positions, as UV seams give
    faces = sphere.faces.copy()
    faces[:40] = np.where(faces[:40] < 50, faces[:40] + len(sphere.vertices), faces[:40])
    v = seams * scale + offset
    path = tmp_path / ("s.obj" if writer is write_obj else "s.ply")
    writer(path, v, faces)
    g = load_geometry(path)
    assert len(g.vertices) == len(sphere.vertices)  # the duplicates merged, nothing else
    np.testing.assert_array_equal(g.vertices, v[: len(sphere.vertices)])
    np.testing.assert_array_equal(g.vertices[g.faces], v[faces])


def test_the_merge_is_relative_and_keeps_file_order():
    base = np.array([[3.0, 0, 0], [0, 0, 0], [3.0, 0, 0], [0, 5.0, 1.0]])
    f = np.array([[0, 1, 3], [2, 1, 3]])
    for v in (base * 1e-9, base + 7e11, base * 1e12):
        merged, faces = merge_coincident_vertices(v, f)
        np.testing.assert_array_equal(merged, v[[0, 1, 3]])
        np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 1, 2]])


@pytest.mark.parametrize("scale, offset", [(1e-9, 0.0), (1e12, 0.0), (1e6, 1e12), (1.0, 1e11), (1.0, 1e12)])
def test_a_build_at_any_scale_returns_the_input_surface(scale, offset):
    sphere = trimesh.creation.icosphere(subdivisions=3)
    result = B.build_from_mesh(sphere.vertices * scale + offset, sphere.faces, BuildParams.from_dict(FAST))
    assert not result.warnings, result.warnings
    tq = result.tetraquad
    far = offset > B.FOLD_DISTANCE * 2 * np.sqrt(3) * scale
    assert tq.has_origin == far
    if far:  # the local frame: vertices within the box, origin at its centre
        np.testing.assert_allclose(tq.origin, offset, rtol=0, atol=0.05 * scale)  # the samples' box centre
        assert np.abs(tq.vertices).max() < 2 * scale
    v, f = extract_zero_set(tq)
    radius = np.linalg.norm(v - offset, axis=1) / scale
    assert len(f) > 100 and np.abs(radius - 1.0).max() < 0.03  # the resolution is 0.12 of the diagonal 3.46
    # the field in the input's coordinates: |C| ≈ distance to the sphere, negative inside
    on = sphere.vertices * scale + offset
    c_on = tq.field(on)
    c_in = tq.field(0.9 * sphere.vertices * scale + offset)  # inside, within the band
    assert np.isfinite(c_on).all() and np.isfinite(c_in).mean() > 0.9
    assert np.abs(c_on).max() < 0.03 * scale and (c_in[np.isfinite(c_in)] < 0).all()


def test_a_unit_sphere_keeps_its_precision_at_every_offset():
    """The same input at 0 and 1e12: the fitted field (relative to each one's origin)
    agrees to the rounding of the input itself (1e12 has steps of 1.2e-4), not to
    (1e12)² of it as quadrics in the input's coordinates would."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    params = BuildParams.from_dict(FAST)
    near = B.build_from_mesh(sphere.vertices, sphere.faces, params).tetraquad
    for offset in (1e6, 1e9, 1e12):
        far = B.build_from_mesh(sphere.vertices + offset, sphere.faces, params).tetraquad
        probe = sphere.vertices * 0.9
        c_near = near.field(probe)
        c_far = far.field(probe + offset)
        ok = np.isfinite(c_near) & np.isfinite(c_far)
        assert ok.mean() > 0.9
        # two fits of inputs that differ by the input's rounding (and a band that is
        # not the same twice): the same field to a small share of the resolution
        assert np.median(np.abs(c_near[ok] - c_far[ok])) < 0.01, offset


def test_coordinates_beyond_the_limit_are_refused(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=1)
    write_obj(tmp_path / "big.obj", sphere.vertices * 1e200, sphere.faces)
    with pytest.raises(FormatError, match=r"big\.obj: vertex coordinates reach .*1e\+15"):
        load_geometry(tmp_path / "big.obj")


# ---------------------------------------------------------------------------------------
# budgets


def _stages():
    seen = []
    return seen, (lambda stage, fraction=0.0: seen.append(stage))


@pytest.mark.parametrize(
    "values, match",
    [
        (dict(samples=5000, resolution=1e-9), "budget of 2,000,000 \\(max tets\\)"),
        (dict(samples=20000, resolution=1e-3), "budget of 2,000,000 \\(max tets\\)"),
        (dict(samples=5000, resolution=5e-324), "more tets than can be counted"),
        (dict(samples=5000, resolution=0.005), "the band and its closure would need"),  # the closure fills the ball
        (dict(samples=100_000, resolution=0.017, max_memory=0.05), "memory budget of 51 MiB \\(max memory\\)"),
        (dict(samples=5000, resolution=0.003, max_tets=10**8), "memory budget of"),
    ],
)
def test_over_budget_builds_are_refused_before_meshing(values, match):
    sphere = trimesh.creation.icosphere(subdivisions=3)
    seen, progress = _stages()
    with pytest.raises(BuildError, match=match) as info:
        B.build_from_mesh(sphere.vertices, sphere.faces, BuildParams.from_dict(values), progress=progress)
    assert "\n" not in str(info.value)
    assert "fit" not in seen  # refused before the fit; the lattice was never made:
    assert not any("lattice" in s for s in seen)


def test_point_clouds_are_budgeted_too():
    rng = np.random.default_rng(3)
    p = rng.normal(size=(4000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    with pytest.raises(BuildError, match="memory budget of 1 MiB"):
        B.build_from_points(p, p, BuildParams.from_dict(dict(max_memory=0.001)))


def test_budget_arithmetic():
    assert memory_budget(0) == machine_memory() // 2 and memory_budget(2.5) == int(2.5 * GIB)
    budget = Budget.of(1000, 1.0)
    budget.check(10_000, 900)  # fits
    with pytest.raises(BuildError, match="1,000"):
        budget.check(10_000, 1001)
    with pytest.raises(BuildError, match="memory budget of 1.0 GiB"):
        budget.check(10**7, 10)
    assert build_bytes(2e5, 2e5) > build_bytes(1e5, 1e5) > build_bytes(0, 0) > 0


def test_the_tet_estimate_is_within_a_factor_of_the_band(rng):
    for shape in (trimesh.creation.icosphere(subdivisions=3), trimesh.creation.torus(1.0, 0.4, 48, 24)):
        result = B.build_from_mesh(shape.vertices, shape.faces, BuildParams.from_dict(dict(samples=8000, resolution=0.06)))
        band = result.tetraquad.metadata["band"]
        assert 0.6 < band["estimate"] / band["tets"] < 2.0, band


def test_sample_limit():
    with pytest.raises(BuildError, match="samples must be between 16 and 10,000,000"):
        BuildParams.from_dict(dict(samples=10**9)).validate()
    with pytest.raises(BuildError, match="seed must be between 0"):
        BuildParams.from_dict(dict(seed=-1)).validate()
    with pytest.raises(BuildError, match="max_memory must be a size in GiB"):
        BuildParams.from_dict(dict(max_memory=float("nan"))).validate()
    with pytest.raises(BuildError, match="samples must be an integer"):
        BuildParams.from_dict(dict(samples="many")).validate()


# ---------------------------------------------------------------------------------------
# results that cannot be right


def test_no_zero_set_is_refused():
    a = trimesh.creation.icosphere(subdivisions=2, radius=1e-3)
    b = a.copy()
    b.apply_translation([1e3, 0, 0])
    two = trimesh.util.concatenate([a, b])
    with pytest.raises(BuildError, match="no zero set"):
        B.build_from_mesh(two.vertices, two.faces, BuildParams.from_dict(dict(samples=3000, seed=1)))


def test_flipped_normals_give_a_warning_good_ones_none():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    p, face = trimesh.sample.sample_surface(sphere, 3000, seed=1)
    n = sphere.face_normals[face]
    params = BuildParams.from_dict(dict(resolution=0.1))
    good = B.build_from_points(p, n, params)
    assert not [w for w in good.warnings if "area" in w or "open" in w or "against" in w]
    assert good.tetraquad.metadata["residual"]["opposed_normals"] <= 0.002
    for share in (0.5, 0.05):
        flips = np.where(np.random.default_rng(0).random((len(p), 1)) < share, -1.0, 1.0)
        warnings = B.build_from_points(p, n * flips, params).warnings
        assert any("faces against the given normals" in w and "inconsistently oriented" in w for w in warnings), warnings


def test_a_zero_set_of_the_wrong_area_gives_a_warning():
    """The zero set's area against the input's: within AREA_RATIO_WARNING none, beyond it
    one line naming the ratio."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    p, face = trimesh.sample.sample_surface(sphere, 3000, seed=1)
    tq = B.build_from_points(p, sphere.face_normals[face], BuildParams.from_dict(dict(resolution=0.1))).tetraquad
    area = float(sphere.area)
    assert B.check_zero_set(tq, B.Surface(area, None), 1.0) == []
    for factor in (3.0, 1 / 3.0):
        (line,) = B.check_zero_set(tq, B.Surface(area * factor, None), 1.0)
        assert f"area is {1 / factor:.2g} times the input's" in line


def test_an_open_result_of_a_closed_mesh_is_flagged(monkeypatch):
    sphere = trimesh.creation.icosphere(subdivisions=3)
    surface = B.mesh_surface(sphere.vertices, sphere.faces)
    assert surface.closed and abs(surface.area - 4 * np.pi / 12) < 0.02  # radius 1 ÷ diagonal 2√3
    cap = sphere.faces[sphere.triangles_center[:, 2] < 0.6]  # the sphere without its top
    assert B.mesh_surface(sphere.vertices, cap).closed is False
    result = B.build_from_mesh(sphere.vertices, sphere.faces, BuildParams.from_dict(FAST))
    # the same TetraQuad, judged against a closed input whose band it does not close
    tq = result.tetraquad
    keep = np.ones(tq.n_tets, dtype=bool)
    keep[np.argsort(tq.vertices[tq.tets].mean(axis=1)[:, 2])[-tq.n_tets // 6:]] = False  # drop the top tets
    from tetraquads.core.tetraquad import TetraQuad

    used, inverse = np.unique(tq.tets[keep], return_inverse=True)
    cut = TetraQuad(tq.vertices[used], inverse.reshape(-1, 4), tq.quadrics[used])
    warnings = B.check_zero_set(cut, surface, 1.0 / np.linalg.norm(np.ptp(sphere.vertices, axis=0)))
    assert any("open" in w and "boundary edges" in w for w in warnings), warnings


def test_repeated_points_do_not_pass_for_distinct_ones():
    corners = np.tile(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float), (5, 1))
    with pytest.raises(BuildError, match="16 distinct points.*got 4 \\(of 20 points"):
        B.build_from_points(corners, None, BuildParams.from_dict(FAST))
