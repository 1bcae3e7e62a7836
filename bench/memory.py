"""Benchmark: peak memory of the command line's default build, and how long a refusal
takes.

    .venv/bin/python bench/memory.py [--repeats 3] [--against OTHER_CHECKOUT] [--procedural NAMES] [MESH ...]

For each mesh (default: the shared meshes of ``../shared/data``, else a torus made
here) ``batch.py build MESH --tetraquad OUT.npz`` runs with its defaults in a child
process, ``--repeats`` times; printed: the peak resident memory of the child
(``getrusage``/``wait4``, Linux), the build's own memory estimate (``core.budget``,
what the memory budget is checked against, stored in the result's metadata), the
tets, and, as the baselines run in the same process in turns with the builds:

- the same command line reading the mesh and stopping before the build (an over-small
  ``--max-memory``): what the interpreter, the libraries and the input take;
- with ``--against DIR``, the same build by another checkout's ``batch.py`` (an
  earlier commit), for before/after figures of peak memory and build seconds (the
  command's wall time, and the ``seconds`` the build records in its metadata).

``--procedural disk,knot,...`` adds shapes of ``bench/reconstruction.py``.

Then the refusals: over-budget command lines (resolution 1e-3, 1e-9, 5e-324 and 0.005
of the diagonal, 10M samples against a 4 GiB budget) are timed to their exit status 2,
beside a command line that fails at once (missing input) as the baseline: the start-up
cost every refusal pays.  Medians and ranges over the repeats; ratios to the baselines.
The exit status is 1 when a build's peak above the baseline exceeds its estimate (the
memory budget would not hold) or a refusal does not exit with 2.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SHARED = ("stanford-bunny.obj", "spot.obj", "fandisk.obj")


def run(batch: Path, args: list[str]) -> tuple[int, float, float, str]:
    """(exit status, peak resident MiB, wall seconds, stderr tail) of one child."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, str(batch), *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = proc.stderr.read()
    _pid, status, usage = os.wait4(proc.pid, 0)
    proc.stderr.close()
    seconds = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    peak = usage.ru_maxrss / 1024.0 if sys.platform != "darwin" else usage.ru_maxrss / 1024.0**2
    return code, peak, seconds, err.decode("utf-8", "replace")[-400:]


def metadata(path: Path) -> dict:
    import numpy as np

    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["metadata"]))


def spread(values: list[float], fmt: str = "{:.0f}") -> str:
    return f"{fmt.format(statistics.median(values))} ({fmt.format(min(values))}–{fmt.format(max(values))})"


def procedural(name: str, folder: Path) -> Path:
    """One of bench/reconstruction.py's procedural shapes, written as a PLY."""
    import trimesh

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from reconstruction import procedural as shape

    path = folder / f"{name}.ply"
    trimesh.Trimesh(*shape(name), process=False).export(path)
    return path


def torus(folder: Path) -> Path:
    import trimesh

    path = folder / "torus.obj"
    trimesh.creation.torus(1.0, 0.42, 96, 48).export(path)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("meshes", nargs="*", type=Path, help="meshes to build (default: the shared meshes)")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each measurement (median and range printed)")
    parser.add_argument("--against", type=Path, help="another checkout whose batch.py builds the same meshes in turn")
    parser.add_argument("--procedural", default="", help="comma-separated shapes of bench/reconstruction.py to add "
                        "(disk, knot, facets, creased, critter)")
    args = parser.parse_args(argv)
    batch = ROOT / "batch.py"
    other = args.against / "batch.py" if args.against else None
    status = 0
    with tempfile.TemporaryDirectory(prefix="tetraquads_bench_memory_") as scratch:
        scratch = Path(scratch)
        shapes = [n for n in args.procedural.split(",") if n]
        meshes = args.meshes or [DATA / n for n in SHARED if (DATA / n).is_file()] or [torus(scratch)]
        meshes = list(meshes) + [procedural(name, scratch) for name in shapes]
        out = scratch / "out.npz"
        print(f"peak resident memory of `batch.py build MESH --tetraquad OUT.npz` (defaults), {args.repeats} runs, "
              f"median (range), MiB; estimate = core.budget's, beside peak − baseline")
        for mesh in meshes:
            peaks, base, against, against_seconds, estimates, tets, seconds = [], [], [], [], [], [], []
            build, against_build = [], []
            for _ in range(args.repeats):
                code, peak, wall, err = run(batch, ["build", str(mesh), "--tetraquad", str(out)])
                if code != 0:
                    print(f"{mesh.name}: the build failed: {err}")
                    return 1
                meta = metadata(out)
                build.append(meta["seconds"])
                peaks.append(peak)
                seconds.append(wall)
                estimates.append(meta["band"]["memory_estimate"] / 1024**2)
                tets.append(meta["band"]["tets"])
                out.unlink()
                code, peak, _wall, err = run(batch, ["build", str(mesh), "--tetraquad", str(out), "--max-memory", "1e-6"])
                base.append(peak)
                if other is not None:
                    code, peak, wall, err = run(other, ["build", str(mesh), "--tetraquad", str(out)])
                    if code == 0:
                        against.append(peak)
                        against_seconds.append(wall)
                        against_build.append(metadata(out)["seconds"])
                        out.unlink()
            net = [p - b for p, b in zip(peaks, base)]
            line = (f"{mesh.name:20s} tets {spread(tets)}  peak {spread(peaks)}  baseline (read, refuse) {spread(base)}  "
                    f"peak/baseline {spread([p / b for p, b in zip(peaks, base)], '{:.2f}')}  "
                    f"estimate {spread(estimates)} vs peak − baseline {spread(net)}  command {spread(seconds, '{:.1f}')} s, "
                    f"build (metadata) {spread(build, '{:.2f}')} s")
            if against:
                line += (f"  {args.against.name}: peak {spread(against)}, ratio {spread([p / a for p, a in zip(peaks, against)], '{:.2f}')}; "
                         f"command {spread(against_seconds, '{:.1f}')} s, ratio {spread([s / a for s, a in zip(seconds, against_seconds)], '{:.2f}')}; "
                         f"build (metadata) {spread(against_build, '{:.2f}')} s, ratio {spread([s / a for s, a in zip(build, against_build)], '{:.2f}')}")
            print(line, flush=True)
            if max(net) > min(estimates):
                print(f"  {mesh.name}: the peak above the baseline, {max(net):.0f} MiB, exceeds the estimate", flush=True)
                status = 1

        mesh = meshes[0]
        refusals = {
            "resolution 1e-3": ["--resolution", "1e-3"],
            "resolution 1e-9": ["--resolution", "1e-9"],
            "resolution 5e-324": ["--resolution", "5e-324"],
            "resolution 0.005 (closure)": ["--resolution", "0.005"],
            "10M samples, 4 GiB": ["--samples", "10000000", "--max-memory", "4"],
        }
        print(f"\nrefusals on {mesh.name}: seconds to exit status 2, median (range) of {args.repeats}; "
              "baseline = a missing input (start-up only)")
        base = []
        times: dict[str, list[float]] = {k: [] for k in refusals}
        peaks: dict[str, list[float]] = {k: [] for k in refusals}
        for _ in range(args.repeats):
            code, _peak, wall, _err = run(batch, ["build", str(scratch / "missing.obj"), "--tetraquad", str(out)])
            base.append(wall)
            for name, options in refusals.items():
                code, peak, wall, err = run(batch, ["build", str(mesh), "--tetraquad", str(out), *options])
                if code != 2:
                    print(f"{name}: exit status {code}, expected 2: {err}")
                    return 1
                times[name].append(wall)
                peaks[name].append(peak)
        print(f"  {'baseline (missing input)':28s} {spread(base, '{:.2f}')} s")
        for name in refusals:
            print(f"  {name:28s} {spread(times[name], '{:.2f}')} s, ratio {spread([t / b for t, b in zip(times[name], base)], '{:.1f}')}, "
                  f"peak {spread(peaks[name])} MiB")
    return status


if __name__ == "__main__":
    sys.exit(main())
