"""The reconstruction pipeline: mesh or point cloud → TetraQuad (brief §5).

    samples (core.sampling) → normalise to unit diagonal → band tets (core.tetrahedralize)
    → least-squares quadrics with adaptive refinement (core.fit) → back to input units

Everything in between runs in normalised coordinates p' = s (p − c) (s = 1 / diagonal), so
tolerances are relative to the diagonal; the returned TetraQuad is in the input's own
coordinates with C ≈ signed distance in input units (C < 0 inside).

The pipeline also runs in a child process (the Blender operator keeps the UI responsive
that way): :func:`write_job` stores the input and parameters in an ``.npz``,
:func:`main` ``[input.npz, output.npz]`` runs the build, printing progress lines that
:func:`parse_progress_line` reads, and writes the result with ``core.io.save_npz``, which
:func:`read_job_result` turns back into a :class:`BuildResult`.  Failures print
``error: <one line>`` on stderr and exit with status 2.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import BuildError, TetraQuadError
from .tetraquad import TetraQuad

Progress = Callable[[str, float], None]

#: Fewest samples a build accepts.
MIN_SAMPLES = 16
#: Prefix of the progress lines the child process prints.
PROGRESS_PREFIX = "PROGRESS"


@dataclass
class BuildParams:
    """Parameters of a build.

    samples:           surface samples drawn from a mesh (point clouds use their points).
    resolution:        band tet edge length ÷ bounding-box diagonal.
    band:              band half-width in units of ``resolution``.
    method:            'global' (sparse fit of the blended field) or 'local' (per vertex).
    seed:              sampling seed.
    max_tets:          tetrahedron budget; the build fails with a message rather than exceed it.
    value_weight, gradient_weight, gradient_fraction, smoothness_weight, distance_weight,
    ridge, max_iterations, tolerance: the fit's, see :class:`core.fit.FitParams`.
    refinement_steps:  rounds of adaptive refinement where the residual stays high.
    refine_fraction:   at most this share of the tets is split per round.
    refine_threshold:  per-tet residual below which a tet is never split.
    normal_neighbours: k of the PCA normal estimate for point clouds without normals.
    """

    samples: int = 100_000
    resolution: float = 0.017
    band: float = 0.7
    method: str = "global"
    seed: int = 0
    max_tets: int = 2_000_000
    value_weight: float = 1.0
    gradient_weight: float = 0.003
    gradient_fraction: float = 1.0
    smoothness_weight: float = 0.0
    distance_weight: float = 0.1
    ridge: float = 1e-3
    refinement_steps: int = 0
    refine_fraction: float = 0.02
    refine_threshold: float = 0.3
    max_iterations: int = 60
    tolerance: float = 1e-6
    normal_neighbours: int = 16

    def validate(self) -> None:
        """Raise BuildError (one line) on a parameter out of range."""
        if int(self.samples) < MIN_SAMPLES:
            raise BuildError(f"samples must be at least {MIN_SAMPLES}, got {self.samples}")
        if not (np.isfinite(self.resolution) and 0.0 < self.resolution <= 0.5):
            raise BuildError(f"resolution must be in (0, 0.5] (edge length ÷ bounding-box diagonal), got {self.resolution}")
        if not (np.isfinite(self.band) and self.band > 0):
            raise BuildError(f"band must be positive, got {self.band}")
        if int(self.max_tets) < 1:
            raise BuildError(f"max_tets must be positive, got {self.max_tets}")
        self.fit_params().validate()

    def fit_params(self):
        from .fit import FitParams

        names = {f.name for f in fields(FitParams)}
        return FitParams(**{k: v for k, v in asdict(self).items() if k in names})

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "BuildParams":
        """From a dict; unknown keys raise BuildError naming them."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise BuildError(f"unknown build parameters: {', '.join(unknown)}")
        return cls(**values)


@dataclass
class BuildResult:
    """A finished build: the TetraQuad (input coordinates; its metadata holds params,
    residual, seconds, timings, warnings), the samples and normals the fit used (input
    coordinates), the residual dict of core.fit, total seconds and seconds per stage."""

    tetraquad: TetraQuad
    samples: NDArray[np.float64]
    normals: NDArray[np.float64]
    residual: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------
# entry points


def build_from_mesh(
    vertices: ArrayLike, faces: ArrayLike, params: BuildParams | None = None, progress: Progress | None = None
) -> BuildResult:
    """TetraQuad of a triangle mesh: ``params.samples`` area-uniform samples with face normals."""
    from .sampling import sample_surface

    params = params or BuildParams()
    params.validate()
    t0 = time.perf_counter()
    _report(progress, "sampling", 0.0)
    if faces is None:
        raise BuildError("the mesh has no faces")
    points, normals = sample_surface(vertices, faces, int(params.samples), seed=params.seed)
    seconds = time.perf_counter() - t0
    result = _build(points, normals, params, progress, [])
    result.timings = {"sampling": seconds, **result.timings}
    result.seconds += seconds
    result.tetraquad.metadata.update(seconds=result.seconds, timings=result.timings)
    return result


def build_from_points(
    points: ArrayLike, normals: ArrayLike | None = None, params: BuildParams | None = None,
    progress: Progress | None = None,
) -> BuildResult:
    """TetraQuad of an oriented point cloud; without normals they are estimated (PCA,
    consistently oriented) and the result carries a warning saying so."""
    from .sampling import _as_points, check_not_flat, estimate_normals

    params = params or BuildParams()
    params.validate()
    p = _as_points(points)
    if len(p) < MIN_SAMPLES:
        raise BuildError(f"need at least {MIN_SAMPLES} points to build a TetraQuad, got {len(p)}")
    check_not_flat(p, "the point cloud")
    warnings: list[str] = []
    t0 = time.perf_counter()
    if normals is None:
        _report(progress, "normals", 0.0)
        n = estimate_normals(p, k=int(params.normal_neighbours))
        warnings.append(f"the points had no normals; estimated them from {int(params.normal_neighbours)} neighbours (orientation may be wrong in places)")
    else:
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != p.shape:
            raise BuildError(f"normals must have the shape of the points {p.shape}, got {n.shape}")
        if not np.isfinite(n).all():
            raise BuildError("normals contain NaN or infinite values")
        length = np.linalg.norm(n, axis=1)
        if (length <= 0).any():
            raise BuildError(f"{int((length <= 0).sum())} normals are zero vectors")
        n = n / length[:, None]
    seconds = time.perf_counter() - t0
    result = _build(p, n, params, progress, warnings)
    if seconds > 0.01:
        result.timings = {"normals": seconds, **result.timings}
        result.seconds += seconds
        result.tetraquad.metadata.update(seconds=result.seconds, timings=result.timings)
    return result


def _build(points: NDArray, normals: NDArray, params: BuildParams, progress: Progress | None,
           warnings: list[str]) -> BuildResult:
    """Normalise, band-tetrahedralize, fit (with refinement), return in input units."""
    from .fit import fit
    from .sampling import Normalization
    from .tetrahedralize import band_tets

    t_start = time.perf_counter()
    norm = Normalization.from_points(points)
    q = norm.forward(points)
    _report(progress, "tetrahedralize", 0.0)
    t0 = time.perf_counter()
    band_info: dict[str, Any] = {}
    v, t = band_tets(
        q, normals, resolution=float(params.resolution), max_tets=int(params.max_tets), band=float(params.band),
        progress=None if progress is None else (lambda stage, f=0.0: _report(progress, "tetrahedralize", f)),
        info=band_info,
    )
    t_band = time.perf_counter() - t0
    _report(progress, "fit", 0.0)
    fp = params.fit_params()
    fp.max_tets = int(params.max_tets)
    fitted = fit(v, t, q, normals, fp, progress=None if progress is None else (lambda stage, f: _report(progress, "fit", f)))
    if fitted.residual.get("outside_samples", 0):
        warnings.append(f"{int(fitted.residual['outside_samples'])} samples lie outside the band and were not fitted")
    _report(progress, "finish", 0.0)
    vertices = norm.inverse(fitted.vertices)
    quadrics = norm.inverse_quadrics(fitted.quadrics)
    quadrics = 0.5 * (quadrics + np.swapaxes(quadrics, 1, 2))
    residual = dict(fitted.residual)
    for key in ("rms_value", "max_value"):
        if key in residual:
            residual[key + "_input_units"] = residual[key] / norm.scale
    residual["rms_value_rel"] = residual.get("rms_value", float("nan"))  # normalised diagonal is 1
    timings = {"tetrahedralize": t_band, "fit": fitted.timings.get("fit", 0.0), "refine": fitted.timings.get("refine", 0.0)}
    seconds = time.perf_counter() - t_start
    metadata = {
        "build_params": params.as_dict(),
        "residual": residual,
        "refinement_history": fitted.history,
        "seconds": seconds,
        "timings": timings,
        "band": {k: v for k, v in band_info.items() if isinstance(v, (int, float, str))},
        "warnings": list(warnings),
        "samples": int(len(points)),
    }
    tq = TetraQuad.from_arrays(vertices, fitted.tets, quadrics, metadata=metadata)
    _report(progress, "finish", 1.0)
    return BuildResult(tq, np.asarray(points, dtype=np.float64), normals, residual, seconds, timings, warnings)


def _report(progress: Progress | None, stage: str, fraction: float) -> None:
    if progress is not None:
        progress(stage, float(min(max(fraction, 0.0), 1.0)))


# ---------------------------------------------------------------------------------------
# the child-process job


def write_job(
    path: str | os.PathLike, vertices: ArrayLike, faces: ArrayLike | None, normals: ArrayLike | None,
    params: BuildParams | None = None,
) -> None:
    """Store a build's input for :func:`main`: ``vertices`` (mesh vertices or points),
    optional ``faces``/``normals``, and ``params`` as JSON."""
    arrays: dict[str, Any] = {"vertices": np.asarray(vertices, dtype=np.float64)}
    if faces is not None:
        arrays["faces"] = np.asarray(faces, dtype=np.int64)
    if normals is not None:
        arrays["normals"] = np.asarray(normals, dtype=np.float64)
    arrays["params"] = np.array(json.dumps((params or BuildParams()).as_dict()))
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def read_job(path: str | os.PathLike) -> tuple[NDArray, NDArray | None, NDArray | None, BuildParams]:
    """(vertices, faces | None, normals | None, params) of a job file (BuildError if unreadable)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            vertices = np.array(data["vertices"])
            faces = np.array(data["faces"]) if "faces" in data.files else None
            normals = np.array(data["normals"]) if "normals" in data.files else None
            params = json.loads(str(data["params"])) if "params" in data.files else {}
    except (OSError, KeyError, ValueError) as exc:
        raise BuildError(f"cannot read the build job {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    return vertices, faces, normals, BuildParams.from_dict(params)


def run_build_job(input_npz: str | os.PathLike, output_npz: str | os.PathLike,
                  progress: Progress | None = None) -> BuildResult:
    """Read a job written by :func:`write_job`, build, write the result with core.io.save_npz."""
    from .io import save_npz

    vertices, faces, normals, params = read_job(input_npz)
    if faces is not None and len(faces):
        result = build_from_mesh(vertices, faces, params, progress)
    elif faces is not None:
        raise BuildError("the mesh has no faces")
    else:
        result = build_from_points(vertices, normals, params, progress)
    save_npz(output_npz, result.tetraquad, result.samples, result.normals)
    return result


def read_job_result(path: str | os.PathLike) -> BuildResult:
    """The BuildResult stored by :func:`run_build_job` (residual, seconds, timings and
    warnings come back from the TetraQuad's metadata)."""
    from .io import load_npz

    contents = load_npz(path)
    tq = contents.tetraquad
    meta = tq.metadata or {}
    samples = contents.samples if contents.samples is not None else np.zeros((0, 3))
    normals = contents.normals if contents.normals is not None else np.zeros((0, 3))
    return BuildResult(
        tq, samples, normals, dict(meta.get("residual", {})), float(meta.get("seconds", 0.0)),
        dict(meta.get("timings", {})), list(meta.get("warnings", [])),
    )


def format_progress_line(stage: str, fraction: float) -> str:
    return f"{PROGRESS_PREFIX} {float(fraction):.4f} {stage}"


def parse_progress_line(line: str) -> tuple[float, str] | None:
    """(fraction, stage) of a line printed by the child, None for any other line."""
    parts = line.strip().split(" ", 2)
    if len(parts) != 3 or parts[0] != PROGRESS_PREFIX:
        return None
    try:
        return float(parts[1]), parts[2]
    except ValueError:
        return None


def _print_progress(stage: str, fraction: float) -> None:
    print(format_progress_line(stage, fraction), flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """``main([input.npz, output.npz])``: run a build job; 0 on success, 2 with
    ``error: <message>`` on stderr when the input cannot be built."""
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 2:
        print("error: usage: build INPUT_JOB.npz OUTPUT.npz", file=sys.stderr)
        return 2
    try:
        result = run_build_job(args[0], args[1], progress=_print_progress)
    except TetraQuadError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 2
    for w in result.warnings:
        print(f"warning: {w}", flush=True)
    print(f"built {result.tetraquad.n_tets} tets, {result.tetraquad.n_vertices} vertices in {result.seconds:.1f} s", flush=True)
    return 0


if __name__ == "__main__":  # the child process of the Blender operator
    sys.exit(main())
