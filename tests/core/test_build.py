"""core.build: the pipeline end to end on analytic shapes, its job entry points, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from tetraquads.core import build as B
from tetraquads.core import io as tio
from tetraquads.core import job as J
from tetraquads.core.errors import BuildError

#: small and coarse: each build takes about a second
FAST = dict(samples=6000, resolution=0.08, refinement_steps=0)


def icosphere(center=(0.0, 0.0, 0.0), radius=1.0, subdivisions=4):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(m.vertices) * radius + np.asarray(center), np.asarray(m.faces)


def sphere_distance(p, center, radius):
    return np.linalg.norm(p - np.asarray(center), axis=1) - radius


@pytest.fixture(scope="module")
def sphere_build():
    center, radius = (120.0, -40.0, 7.5), 25.0
    v, f = icosphere(center, radius)
    stages = []
    result = B.build_from_mesh(v, f, B.BuildParams.from_dict(FAST), progress=lambda s, x: stages.append((s, x)))
    return center, radius, result, stages


def test_mesh_build_is_in_input_units_with_signed_distance(sphere_build):
    center, radius, result, _ = sphere_build
    tq = result.tetraquad
    # the tets surround the input in its own coordinates
    lo, hi = tq.bounds()
    assert (lo < np.asarray(center) - radius).all() and (hi > np.asarray(center) + radius).all()
    # C vanishes on the true sphere (points off the polygonal input's facets, too)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    on = np.asarray(center) + radius * d
    c = tq.field(on)
    assert np.isfinite(c).all()
    assert np.abs(c).max() < 0.01 * radius  # the icosphere's facets are 0.3 % of r inside it
    # signed distance in input units: C ≈ ±2 just inside / outside, |∇C| ≈ 1, C < 0 inside
    np.testing.assert_allclose(tq.field(np.asarray(center) + (radius - 2.0) * d[:50]), -2.0, atol=0.3)
    np.testing.assert_allclose(tq.field(np.asarray(center) + (radius + 2.0) * d[:50]), 2.0, atol=0.3)
    g = np.linalg.norm(tq.gradient(on), axis=1)
    assert abs(np.median(g) - 1.0) < 0.02
    assert np.percentile(np.abs(g - 1.0), 95) < 0.05 and np.abs(g - 1.0).max() < 0.3
    # samples and normals come back in input coordinates too
    assert result.samples.shape == (FAST["samples"], 3)
    np.testing.assert_allclose(np.abs(sphere_distance(result.samples, center, radius)).max(), 0.0, atol=0.02 * radius)
    np.testing.assert_allclose(np.einsum("ij,ij->i", result.normals, result.samples - center) / radius, 1.0, atol=0.02)


def test_metadata_residual_timings_and_progress(sphere_build):
    _, radius, result, stages = sphere_build
    meta = result.tetraquad.metadata
    assert meta["build_params"]["resolution"] == FAST["resolution"]
    assert meta["build_params"]["method"] == "global"
    json.dumps(meta)  # storable as the npz's JSON metadata
    assert set(result.timings) >= {"sampling", "tetrahedralize", "fit", "repair", "refine", "checks"}
    assert all(v >= 0 for v in result.timings.values())
    # every stage is inside the build's seconds, and together they are nearly all of it
    staged = sum(result.timings.values())
    assert 0.8 * result.seconds <= staged <= result.seconds + 1e-6
    assert meta["seconds"] == pytest.approx(result.seconds)
    # residual: normalised (÷ diagonal) and in input units; independent recomputation agrees
    from tetraquads.core.fit import fit_residual

    r = fit_residual(result.tetraquad, result.samples, result.normals)
    diag = np.linalg.norm(result.samples.max(0) - result.samples.min(0))
    assert result.residual["rms_value_input_units"] == pytest.approx(r["rms_value"], rel=1e-6)
    assert result.residual["rms_value_rel"] == pytest.approx(r["rms_value"] / diag, rel=1e-6)
    assert result.residual["rms_value_rel"] < 1e-3
    names = [s for s, _ in stages]
    assert names[0] == "sampling" and names[-1] == "finish"
    order = [n for i, n in enumerate(names) if i == 0 or names[i - 1] != n]
    assert order == ["sampling", "tetrahedralize", "fit", "finish"]
    assert all(0.0 <= x <= 1.0 for _, x in stages)


def test_tiny_and_huge_units_give_the_same_relative_result():
    v, f = icosphere(subdivisions=3)
    out = []
    for scale in (1e-4, 1e4):
        r = B.build_from_mesh(v * scale, f, B.BuildParams.from_dict(FAST))
        assert 1.0 < r.tetraquad.bounds()[1].max() / scale < 2.0
        out.append(r.residual["rms_value_rel"])
        # C is in the input's units: at the centre it is about −radius
        assert r.tetraquad.field(np.zeros((1, 3)))[0] == pytest.approx(-scale, rel=0.2) or np.isnan(
            r.tetraquad.field(np.zeros((1, 3)))[0]
        )
    # the same band and fit in the normalised frame, to rounding
    assert out[0] == pytest.approx(out[1], rel=1e-6) and max(out) < 1e-3


def test_point_cloud_without_normals_estimates_them_with_a_warning():
    v, f = icosphere((1.0, 2.0, 3.0), 2.0)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(5000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.array([1.0, 2.0, 3.0]) + 2.0 * d
    r = B.build_from_points(pts, None, B.BuildParams.from_dict(FAST))
    assert any("estimated" in w for w in r.warnings)
    assert r.tetraquad.metadata["warnings"] == r.warnings
    on = np.array([1.0, 2.0, 3.0]) + 2.0 * d[:200]
    assert np.nanmax(np.abs(r.tetraquad.field(on))) < 0.01 * 2.0
    # with the true normals: no warning, and the local method works too
    r2 = B.build_from_points(pts, d, B.BuildParams.from_dict(dict(method="local", **FAST)))
    assert r2.warnings == []
    assert np.abs(r2.tetraquad.field(on)).max() < 0.02 * 2.0


def test_noisy_point_cloud_measures_its_noise_and_fits_with_it():
    """The build measures a scan's noise (input units, in the metadata) and the fit's
    weights follow it; a clean sampling gives a noise far below the tets' size."""
    rng = np.random.default_rng(2)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sigma = 0.03
    pts = 2.0 * d + rng.normal(scale=sigma, size=d.shape)
    r = B.build_from_points(pts, None, B.BuildParams.from_dict(FAST))
    meta = r.tetraquad.metadata
    assert 0.7 * sigma < meta["noise"] < 1.3 * sigma
    step = meta["refinement_history"][0]
    assert step["gradient_weight"] > 2 * B.BuildParams().fit.gradient_weight
    assert step["smoothness_weight"] > B.BuildParams().fit.smoothness_weight
    diagonal = np.linalg.norm(np.ptp(pts, axis=0))
    assert step["noise"] == pytest.approx(meta["noise"] / diagonal, rel=1e-9)  # the fit's unit frame
    clean = B.build_from_points(2.0 * d, d, B.BuildParams.from_dict(FAST)).tetraquad.metadata
    assert clean["noise"] < 0.02 * FAST["resolution"] * diagonal
    assert clean["refinement_history"][0]["gradient_weight"] < 1.25 * B.BuildParams().fit.gradient_weight


def test_torus_two_components_and_open_mesh():
    """A genus-one surface, a second component and an open (holed) mesh all build."""
    t = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4)
    s = trimesh.creation.icosphere(subdivisions=3)
    s.apply_translation([3.0, 0, 0])
    both = trimesh.util.concatenate([t, s])
    r = B.build_from_mesh(both.vertices, both.faces, B.BuildParams.from_dict(FAST))
    tq = r.tetraquad
    assert tq.field(np.array([[3.0, 0, 0]]))[0] < 0 or np.isnan(tq.field(np.array([[3.0, 0, 0]]))[0])
    assert tq.field(np.array([[1.0, 0, 0]]))[0] < 0  # inside the tube
    assert np.abs(tq.field(np.array([[1.4, 0, 0], [4.0, 0, 0]]))).max() < 0.05
    # open: a sphere with its top cap removed
    v, f = icosphere(subdivisions=3)
    keep = v[f].mean(axis=1)[:, 2] < 0.8
    r = B.build_from_mesh(v, f[keep], B.BuildParams.from_dict(FAST))
    assert r.tetraquad.n_tets > 0 and r.residual["rms_value_rel"] < 2e-3


# ---------------------------------------------------------------------------------------
# the job used by the Blender operator's child process


def test_job_round_trip(tmp_path, capsys):
    v, f = icosphere(subdivisions=3)
    job, out = tmp_path / "in.npz", tmp_path / "out.npz"
    J.write_job(job, v, f, None, B.BuildParams.from_dict(FAST))
    assert J.main([str(job), str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    progress = [J.parse_progress_line(ln) for ln in lines]
    progress = [p for p in progress if p is not None]
    assert progress and progress[-1] == (1.0, "finish")
    res = J.read_job_result(out)
    # what came back is what was built: the stored residual is that of the stored field
    from tetraquads.core.fit import fit_residual

    diag = np.linalg.norm(res.samples.max(0) - res.samples.min(0))
    r = fit_residual(res.tetraquad, res.samples, res.normals)
    assert res.residual["rms_value_rel"] == pytest.approx(r["rms_value"] / diag, rel=1e-3)
    assert res.residual["rms_value_rel"] < 1e-3
    assert res.seconds > 0 and "fit" in res.timings
    assert res.samples.shape == (FAST["samples"], 3) and res.normals.shape == (FAST["samples"], 3)
    # the stored file is an ordinary TetraQuad npz
    assert tio.load_npz(out).tetraquad.n_tets == res.tetraquad.n_tets


def test_job_failure_exits_2_with_one_line_and_no_output(tmp_path, capsys):
    v, f = icosphere(subdivisions=2)
    v[:, 2] = 0.0  # flat
    job, out = tmp_path / "in.npz", tmp_path / "out.npz"
    J.write_job(job, v, f, None, B.BuildParams.from_dict(FAST))
    assert J.main([str(job), str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and "flat" in err[-1]
    assert not out.exists()
    assert J.main([str(tmp_path / "missing.npz"), str(out)]) == 2
    assert "cannot read the build job" in capsys.readouterr().err
    assert J.main([]) == 2


def test_parse_progress_line():
    assert J.parse_progress_line(J.format_progress_line("fit", 0.25)) == (0.25, "fit")
    assert J.parse_progress_line("warning: something") is None
    assert J.parse_progress_line("PROGRESS x fit") is None


# ---------------------------------------------------------------------------------------
# bad input: one line each, naming the problem


def _one_line(exc) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and msg
    return msg


def test_bad_meshes():
    v, f = icosphere(subdivisions=2)
    p = B.BuildParams.from_dict(FAST)
    cases = [
        ((np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)), "empty"),
        ((v, None), "no faces"),
        ((v, np.zeros((0, 3), dtype=np.int64)), "no faces"),
        ((np.eye(3), np.array([[0, 1, 2]])), "single triangle"),
        ((np.where(np.arange(len(v))[:, None] == 5, np.nan, v), f), "NaN or infinite"),
        ((np.where(np.arange(len(v))[:, None] == 5, np.inf, v), f), "NaN or infinite"),
        ((v * np.array([1.0, 1.0, 0.0]), f), "flat"),
    ]
    for (vv, ff), message in cases:
        with pytest.raises(BuildError) as exc:
            B.build_from_mesh(vv, ff, p)
        assert message in _one_line(exc), (message, str(exc.value))


def test_over_the_tet_budget_names_the_budget():
    v, f = icosphere(subdivisions=2)
    with pytest.raises(BuildError) as exc:
        B.build_from_mesh(v, f, B.BuildParams.from_dict(dict(samples=2000, resolution=0.01, max_tets=5000)))
    assert "5,000" in _one_line(exc) and "budget" in str(exc.value)


def test_bad_point_clouds_and_parameters():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(200, 3))
    with pytest.raises(BuildError) as exc:
        B.build_from_points(pts[:5], None, B.BuildParams.from_dict(FAST))
    assert "at least" in _one_line(exc)
    with pytest.raises(BuildError) as exc:
        B.build_from_points(pts * [1, 1, 0], None, B.BuildParams.from_dict(FAST))
    assert "flat" in _one_line(exc)
    with pytest.raises(BuildError) as exc:
        B.build_from_points(pts, np.zeros_like(pts), B.BuildParams.from_dict(FAST))
    assert "zero vectors" in _one_line(exc)
    with pytest.raises(BuildError) as exc:
        B.build_from_points(pts, pts[:10], B.BuildParams.from_dict(FAST))
    assert "shape" in _one_line(exc)
    for change, message in [
        (dict(method="poisson"), "fit method"),
        (dict(resolution=0.0), "resolution"),
        (dict(resolution=float("nan")), "resolution"),
        (dict(samples=3), "samples"),
        (dict(max_tets=0), "max_tets"),
        (dict(band=-1.0), "band"),
    ]:
        with pytest.raises(BuildError) as exc:
            B.build_from_points(pts, None, B.BuildParams.from_dict({**FAST, **change}))
        assert message in _one_line(exc)
    with pytest.raises(BuildError, match="unknown build parameters: colour"):
        B.BuildParams.from_dict({"colour": 1})


def test_edge_face_counts_tell_closed_from_open():
    from tetraquads.core.build import edge_face_counts

    tet = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    assert sorted(edge_face_counts(tet, 4)) == [2] * 6
    assert sorted(edge_face_counts(tet[:3], 4)) == [1, 1, 1, 2, 2, 2]
