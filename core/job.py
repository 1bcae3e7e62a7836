"""The build as a job for a child process (the Blender operator keeps its interface
responsive that way: numpy and scipy hold Python's GIL between their calls, and a
process can be stopped at once and returns all of its memory).

:func:`write_job` stores the input and the parameters in an ``.npz``;
``python -m tetraquads.core.job INPUT.npz OUTPUT.npz`` (:func:`main`) runs the build,
printing progress lines that :func:`parse_progress_line` reads, and writes the result
with ``core.io.save_npz``, which :func:`read_job_result` turns back into a
:class:`core.build.BuildResult`.  Failures print ``error: <one line>`` on stderr and exit
with status 2.
"""

from __future__ import annotations

import json
import os
import sys
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .build import BuildParams, BuildResult, Progress, build_from_mesh, build_from_points
from .errors import BuildError, TetraQuadError

#: Prefix of the progress lines the child process prints.
PROGRESS_PREFIX = "PROGRESS"


def write_job(
    path: str | os.PathLike, vertices: ArrayLike, faces: ArrayLike | None, normals: ArrayLike | None,
    params: BuildParams | None = None,
) -> None:
    """Store a build's input for :func:`main`: ``vertices`` (mesh vertices or points),
    optional ``faces``/``normals``, and ``params`` as JSON (flat names)."""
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
    print(f"built {result.summary}", flush=True)
    return 0


if __name__ == "__main__":  # the child process of the Blender operator
    sys.exit(main())
