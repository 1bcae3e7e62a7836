"""The reconstruction pipeline: mesh or point cloud → TetraQuad.

    samples (core.sampling) → normalise to unit diagonal → band tets (core.tetrahedralize)
    → least-squares quadrics with adaptive refinement (core.fit) → back to input units

Everything in between runs in normalised coordinates p' = s (p − c) (s = 1 / diagonal),
so tolerances are relative to the diagonal; the returned TetraQuad is in the input's own
coordinates with C ≈ signed distance in input units (C < 0 inside).  The samples are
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
from .params import MIN_SAMPLES, BuildParams
from .sampling import Samples
from .tetraquad import TetraQuad

Progress = Callable[[str, float], None]

__all__ = ["MIN_SAMPLES", "BuildParams", "BuildResult", "BuildSummary", "build_from_mesh", "build_from_points"]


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
    """A finished build: the TetraQuad (input coordinates; its metadata holds params,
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
    samples = sample_surface(vertices, faces, int(params.sampling.samples), seed=params.sampling.seed)
    return _build(samples, params, progress, [], {"sampling": time.perf_counter() - t0})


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
    if len(samples.points) < MIN_SAMPLES:
        raise BuildError(f"need at least {MIN_SAMPLES} points to build a TetraQuad, got {len(samples.points)}")
    check_not_flat(samples.points, "the point cloud")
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
    if samples.normals is None:
        t0 = time.perf_counter()
        _report(progress, "normals", 0.0)
        k, noise = normal_neighbours(samples.points, int(params.sampling.normal_neighbours))
        samples = Samples(samples.points, estimate_normals(samples.points, k=k))
        warnings.append(f"the points had no normals; estimated them from {k} neighbours (orientation may be wrong in places)")
        timings["normals"] = time.perf_counter() - t0
    return _build(samples, params, progress, warnings, timings)


def _build(samples: Samples, params: BuildParams, progress: Progress | None, warnings: list[str],
           timings: dict[str, float]) -> BuildResult:
    """Normalise, band-tetrahedralize, fit (with refinement), return in input units;
    ``timings`` holds the seconds of the stages before (sampling, normals)."""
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
                          progress=None if progress is None else (lambda stage, f=0.0: _report(progress, "tetrahedralize", f)))
    t_band = time.perf_counter() - t_start
    _report(progress, "fit", 0.0)
    fitted = fit(v, t, unit, params.fit, max_tets=int(params.tets.max_tets),
                 progress=None if progress is None else (lambda stage, f: _report(progress, "fit", f)))
    if fitted.residual.get("outside_samples", 0):
        warnings.append(f"{int(fitted.residual['outside_samples'])} samples lie outside the band and were not fitted")
    _report(progress, "finish", 0.0)
    quadrics = norm.inverse_quadrics(fitted.quadrics)
    residual = dict(fitted.residual)
    for key in ("rms_value", "max_value"):
        if key in residual:
            residual[key + "_input_units"] = residual[key] / norm.scale
    residual["rms_value_rel"] = residual.get("rms_value", float("nan"))  # the normalised diagonal is 1
    timings = {**timings, "tetrahedralize": t_band, "fit": fitted.timings.get("fit", 0.0),
               "refine": fitted.timings.get("refine", 0.0)}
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
    }
    # the band and its refinement are positively oriented, and a similarity keeps them so
    tq = TetraQuad(norm.inverse(fitted.vertices), fitted.tets, 0.5 * (quadrics + np.swapaxes(quadrics, 1, 2)),
                   metadata)
    _report(progress, "finish", 1.0)
    return BuildResult(tq, samples.points, samples.normals, residual, seconds, timings, warnings)


def _report(progress: Progress | None, stage: str, fraction: float) -> None:
    if progress is not None:
        progress(stage, float(min(max(fraction, 0.0), 1.0)))
