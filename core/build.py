"""The reconstruction pipeline: mesh or point cloud → TetraQuad.

    samples (core.sampling) → normalise to unit diagonal → band tets (core.tetrahedralize)
    → least-squares quadrics with adaptive refinement (core.fit) → back to input units

Everything in between runs in normalised coordinates p' = s (p − c) (s = 1 / diagonal),
so tolerances are relative to the diagonal; the returned TetraQuad is in the input's own
coordinates with C ≈ signed distance in input units (C < 0 inside).  It comes back in
the local frame x = p − c scaled to input units, with c as its origin (core.tetraquad),
so its quadrics keep float64's precision at any offset; an input within FOLD_DISTANCE
diagonals of the origin gets origin 0 instead (the quadrics translated into its own
coordinates, the form every reader of the ``.npz`` format knows, at a rounding below
~1e-10 of the diagonal).  The samples are
validated once (:class:`core.sampling.Samples`) and normalised once; every stage after
that trusts them.

:class:`BuildParams` is the one set of build parameters: the sampling's, the band's and
the fit's own parameter sets (:class:`core.sampling.SamplingParams`,
:class:`core.tetrahedralize.BandParams`, :class:`core.fit.FitParams`), whose defaults are
the only defaults.  The child process of the Blender operator runs the same pipeline
through :mod:`core.job`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import BuildError
from .params import MAX_SAMPLES, MIN_SAMPLES, BuildParams
from .sampling import Samples
from .tetraquad import TetraQuad

Progress = Callable[[str, float], None]

__all__ = ["MIN_SAMPLES", "BuildParams", "BuildResult", "BuildSummary", "build_from_mesh", "build_from_points"]

#: Area of the zero set ÷ the input's area outside which the result gets a warning.
AREA_RATIO_WARNING = 2.0
#: Share of the samples whose fitted gradient points against their normal above which
#: the result gets a warning (consistent normals give at most a few per mille: those
#: next to sharp tips of a noisy scan).
OPPOSED_NORMALS_WARNING = 0.02
#: Distance of the input's box centre from the origin, in diagonals, up to which a build
#: returns origin 0: a quadric's terms there are at most ~FOLD_DISTANCE² times its values
#: near the surface, so float64 rounding stays near 1e-16 · 1e6 of the diagonal.
FOLD_DISTANCE = 1e3


@dataclass(frozen=True)
class BuildSummary:
    """What a build reports to its user: tets, vertices, the residual (rms |C| at the
    samples ÷ bounding-box diagonal), total seconds and the warnings."""

    tets: int
    vertices: int
    residual: float
    seconds: float
    warnings: tuple[str, ...] = ()

    def __str__(self) -> str:
        return f"{self.tets} tets, {self.vertices} vertices, residual {self.residual:.3g}, {self.seconds:.1f} s"


@dataclass
class BuildResult:
    """A finished build: the TetraQuad (input coordinates, perhaps with an origin; its metadata holds params,
    residual, seconds, timings, warnings), the samples and normals the fit used (input
    coordinates), the residual dict of core.fit (plus ``*_input_units``), total seconds
    and seconds per stage."""

    tetraquad: TetraQuad
    samples: NDArray[np.float64]
    normals: NDArray[np.float64]
    residual: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def summary(self) -> BuildSummary:
        return BuildSummary(self.tetraquad.n_tets, self.tetraquad.n_vertices,
                            float(self.residual.get("rms_value_rel", float("nan"))), float(self.seconds),
                            tuple(self.warnings))


# ---------------------------------------------------------------------------------------
# entry points


def build_from_mesh(
    vertices: ArrayLike, faces: ArrayLike | None, params: BuildParams | None = None, progress: Progress | None = None
) -> BuildResult:
    """TetraQuad of a triangle mesh: ``params.sampling.samples`` area-uniform samples with
    face normals."""
    from .sampling import sample_surface

    params = params or BuildParams()
    params.validate()
    t0 = time.perf_counter()
    _report(progress, "sampling", 0.0)
    if faces is None:
        raise BuildError("the mesh has no faces")
    surface = mesh_surface(vertices, faces)
    if surface is not None:  # before drawing the samples: the whole build must fit
        check_budget(params, int(params.sampling.samples), surface.area)
    samples = sample_surface(vertices, faces, int(params.sampling.samples), seed=params.sampling.seed)
    return _build(samples, params, progress, [], {"sampling": time.perf_counter() - t0}, surface)


def build_from_points(
    points: ArrayLike, normals: ArrayLike | None = None, params: BuildParams | None = None,
    progress: Progress | None = None,
) -> BuildResult:
    """TetraQuad of an oriented point cloud; without normals they are estimated (PCA,
    consistently oriented) and the result carries a warning saying so."""
    from .sampling import check_not_flat, estimate_normals, normal_neighbours, outliers

    params = params or BuildParams()
    params.validate()
    samples = Samples.of(points, normals)
    p = samples.points
    if len(p) < MIN_SAMPLES:
        raise BuildError(f"need at least {MIN_SAMPLES} points to build a TetraQuad, got {len(p)}")
    if len(p) > MAX_SAMPLES:
        raise BuildError(f"the point cloud has {len(p):,} points; at most {MAX_SAMPLES:,} are supported (subsample it)")
    distinct = len(np.unique(p, axis=0))
    if distinct < MIN_SAMPLES:
        raise BuildError(
            f"need at least {MIN_SAMPLES} distinct points to build a TetraQuad, got {distinct} (of {len(p)} points, the others repeat them)"
        )
    check_not_flat(p, "the point cloud")
    surface = cloud_surface(p)
    check_budget(params, len(p), surface.area, estimated_normals=samples.normals is None)
    warnings: list[str] = []
    timings: dict[str, float] = {}
    # a scan's stray points are dropped before they reach the band and the fit
    t0 = time.perf_counter()
    _report(progress, "outliers", 0.0)
    bad = outliers(samples.points)
    if bad.any() and (~bad).sum() >= MIN_SAMPLES:
        samples = Samples(samples.points[~bad], None if samples.normals is None else samples.normals[~bad])
        warnings.append(f"dropped {int(bad.sum())} of {len(bad)} points as outliers (off the surface the others describe)")
    timings["outliers"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _report(progress, "normals", 0.0)
    k, noise = normal_neighbours(samples.points, int(params.sampling.normal_neighbours))
    if samples.normals is None:
        samples = Samples(samples.points, estimate_normals(samples.points, k=k))
        warnings.append(f"the points had no normals; estimated them from {k} neighbours (orientation may be wrong in places)")
    timings["normals"] = time.perf_counter() - t0
    return _build(samples, params, progress, warnings, timings, surface, noise)


def _build(samples: Samples, params: BuildParams, progress: Progress | None, warnings: list[str],
           timings: dict[str, float], surface: "Surface | None" = None, noise: float = 0.0) -> BuildResult:
    """Normalise, band-tetrahedralize, fit (with refinement), check the result (a zero
    set, the input's area and openness), return in input units (module doc: the origin);
    ``timings`` holds the seconds of the stages before (sampling, normals); ``noise`` is
    the samples' measured noise in input units (0 for samples drawn from a mesh)."""
    from .fit import fit
    from .sampling import Normalization
    from .tetrahedralize import unit_band_tets

    t_start = time.perf_counter()
    before = sum(timings.values())
    norm = Normalization.from_points(samples.points)
    unit = Samples(norm.forward(samples.points), samples.normals)  # a similarity keeps unit normals
    _report(progress, "tetrahedralize", 0.0)
    band_info: dict[str, Any] = {}
    v, t = unit_band_tets(unit.points, params.tets, info=band_info,
                          progress=None if progress is None else (lambda stage, f=0.0: _report(progress, "tetrahedralize", f)),
                          area=None if surface is None else surface.area, budget=params.budget())
    t_band = time.perf_counter() - t_start
    _report(progress, "fit", 0.0)
    fitted = fit(v, t, unit, params.fit, max_tets=int(params.tets.max_tets), noise=float(noise) * norm.scale,
                 progress=None if progress is None else (lambda stage, f: _report(progress, "fit", f)))
    if fitted.residual.get("outside_samples", 0):
        warnings.append(f"{int(fitted.residual['outside_samples'])} samples lie outside the band and were not fitted")
    _report(progress, "finish", 0.0)
    residual = dict(fitted.residual)
    for key in ("rms_value", "max_value"):
        if key in residual:
            residual[key + "_input_units"] = residual[key] / norm.scale
    residual["rms_value_rel"] = residual.get("rms_value", float("nan"))  # the normalised diagonal is 1
    timings = {**timings, "tetrahedralize": t_band, **fitted.timings}
    seconds = before + time.perf_counter() - t_start
    metadata = {
        "build_params": params.as_dict(),
        "residual": residual,
        "refinement_history": fitted.history,
        "seconds": seconds,
        "timings": timings,
        "band": {k: x for k, x in band_info.items() if isinstance(x, (int, float, str))},
        "warnings": list(warnings),
        "samples": int(len(samples.points)),
        "noise": float(noise),
    }
    t_checks = time.perf_counter()
    # judged in the normalised frame, where the fitted values are exact (in the input's
    # coordinates far from the origin, rounding flips the signs of values near zero)
    unit_quadrics = np.asarray(fitted.quadrics, dtype=np.float64)
    unit = TetraQuad(fitted.vertices, fitted.tets, 0.5 * (unit_quadrics + np.swapaxes(unit_quadrics, 1, 2)), metadata)
    warnings.extend(check_zero_set(unit, surface, 1.0, diagonal=1.0 / norm.scale))
    opposed = float(residual.get("opposed_normals", 0.0))
    if opposed > OPPOSED_NORMALS_WARNING:
        warnings.append(f"the fitted surface faces against the given normals at {100 * opposed:.0f} % of the samples: "
                        "the normals may be inconsistently oriented (check the result)")
    # the band and its refinement are positively oriented, and a similarity keeps them so
    local = norm.local_quadrics(unit.quadrics)
    tq = TetraQuad(norm.local(unit.vertices), unit.tets, 0.5 * (local + np.swapaxes(local, 1, 2)), metadata, norm.c)
    if float(np.abs(norm.c).max()) * norm.scale <= FOLD_DISTANCE:
        tq = tq.rebased(np.zeros(3))
    tq.metadata["warnings"] = list(warnings)
    timings["checks"] = time.perf_counter() - t_checks
    seconds += timings["checks"]
    tq.metadata["seconds"] = seconds
    _report(progress, "finish", 1.0)
    return BuildResult(tq, samples.points, samples.normals, residual, seconds, timings, warnings)


def _report(progress: Progress | None, stage: str, fraction: float) -> None:
    if progress is not None:
        progress(stage, float(min(max(fraction, 0.0), 1.0)))


# ---------------------------------------------------------------------------------------
# budgets and the checks of the result


@dataclass(frozen=True)
class Surface:
    """What the build knows of the input surface before fitting: its area ÷ diagonal²
    and whether it is closed (None: unknown, for point clouds)."""

    area: float
    closed: bool | None


def mesh_surface(vertices: ArrayLike, faces: ArrayLike) -> Surface | None:
    """Area (÷ diagonal²) and closedness (every edge in exactly two faces) of a triangle
    mesh; None when it cannot be measured (the sampler then names the fault)."""
    from .sampling import bounding_diagonal, face_areas_normals

    try:
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            return None
        f = f.astype(np.int64)
        if len(f) == 0 or f.min() < 0 or f.max() >= len(v) or not np.isfinite(v).all():
            return None
    except (TypeError, ValueError):
        return None
    used = v[np.unique(f)]
    diag = bounding_diagonal(used)
    if not (np.isfinite(diag) and diag > 0):
        return None
    areas, _ = face_areas_normals((v - used.min(axis=0)) / diag, f)
    return Surface(float(areas.sum()), bool((edge_face_counts(f, len(v)) == 2).all()))


def edge_face_counts(faces: NDArray[np.int64], n_vertices: int) -> NDArray[np.int64]:
    """How many faces of a triangle mesh hold each of its distinct edges."""
    edges = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    return np.unique(edges[:, 0] * np.int64(n_vertices) + edges[:, 1], return_counts=True)[1]


def cloud_surface(points: NDArray) -> Surface:
    """Area (÷ diagonal²) of the surface a point cloud samples: points × the area per
    point from the k-nearest-neighbour radius (core.sampling.sample_areas)."""
    from .sampling import Normalization, sample_areas

    q = Normalization.from_points(points).forward(points)
    return Surface(float(len(q) * sample_areas(q)), None)


def check_budget(params: BuildParams, samples: int, area: float, estimated_normals: bool = False) -> None:
    """BuildError (naming the budget) when the band the area implies, or the memory of
    the whole build, exceeds the parameters' budgets."""
    from .budget import band_tets_from_area

    params.budget().check(samples, band_tets_from_area(area, float(params.tets.resolution)), estimated_normals=estimated_normals)


def check_zero_set(tq: TetraQuad, surface: Surface | None, scale: float, diagonal: float | None = None) -> list[str]:
    """Refuse a TetraQuad without a zero set; warn (returned lines) when the zero set's
    area or openness contradicts the input's.  Measured on the zero set of the tets
    whose corner values change sign (marching tetrahedra without subdivision: cheap,
    and within a few per cent of the area); ``scale`` turns ``tq``'s lengths into
    diagonals of the input, ``diagonal`` is the input's (for the message)."""
    from .extract import extract_zero_set
    from .sampling import face_areas_normals

    c = _corner_values(tq)
    mixed = (c > 0).any(axis=1) & (c <= 0).any(axis=1)
    verts, faces = extract_zero_set(tq, subdivisions=1, tets=mixed, tolerance=0.0) if mixed.any() else (None, np.zeros((0, 3)))
    if len(faces) == 0:
        verts, faces = extract_zero_set(tq, subdivisions=2, tolerance=0.0)  # a surface between the corners
    if len(faces) == 0:
        lo, hi = tq.bounds()
        diagonal = float(np.linalg.norm(hi - lo)) if diagonal is None else float(diagonal)
        raise BuildError(
            "the fitted field has no zero set (C = 0 nowhere in the band): the surface's parts are smaller than the "
            f"tetrahedra (resolution {tq.metadata.get('build_params', {}).get('resolution', '?')} of the diagonal "
            f"{diagonal:.3g}); lower the resolution value or build the parts separately"
        )
    warnings = []
    if surface is not None and surface.area > 0:
        area, _ = face_areas_normals((verts - verts.min(axis=0)) * scale, faces)
        ratio = float(area.sum()) / surface.area
        if not (1.0 / AREA_RATIO_WARNING <= ratio <= AREA_RATIO_WARNING):
            warnings.append(
                f"the fitted surface's area is {ratio:.2g} times the input's: the normals may be inconsistent or the input too "
                "sparse for the resolution (check the result)"
            )
    if surface is not None and surface.closed:
        open_edges = int((edge_face_counts(faces, len(verts)) == 1).sum())
        if open_edges:
            warnings.append(
                f"the fitted surface is open ({open_edges} boundary edges) although the input mesh is closed: "
                "it reaches the band's boundary (check the result)"
            )
    return warnings


def _corner_values(tq: TetraQuad) -> NDArray[np.float64]:
    """(M, 4) C at each tet corner, by the corner's own quadric."""
    from . import quadric as _qm

    return _qm.evaluate(tq.quadrics, tq.vertices)[tq.tets]
