"""Benchmark: stacks of small SPD systems, core.spd against numpy's batched LU.

    .venv/bin/python bench/spd.py [--repeats 5]

The fit solves one 10×10 system per vertex and inverts the 10×10 diagonal blocks of its
preconditioner; the noise estimate solves one 6×6 system per probe point.  Printed per
stack: ms of ``numpy.linalg.solve`` / ``inv`` (the baseline, in the same process, in
turns) and of ``core.spd.solve`` / ``inverse``, medians (ranges), the ratio, and the
largest difference of the results relative to their size.  Run it on an idle machine and
again beside a busy one (the product's builds run beside Blender's drawing): numpy's LU
goes through the BLAS's threads per matrix.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from tetraquads.core import spd


def spd_stack(rng, n: int, k: int) -> np.ndarray:
    a = rng.normal(size=(n, k, k))
    return a @ np.swapaxes(a, 1, 2) + 1e-3 * np.eye(k)


def timed(function, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        function()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def spread(values: list[float]) -> str:
    return f"{statistics.median(values):.1f} ({min(values):.1f}–{max(values):.1f})"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    print("stack, operation: numpy LU ms, core.spd ms, median (range); ratio; max relative difference")
    for n, k in ((14_000, 10), (100_000, 6)):
        A = spd_stack(rng, n, k)
        b = rng.normal(size=(n, k))
        cases = {
            "solve": (lambda: np.linalg.solve(A, b[..., None])[..., 0], lambda: spd.solve(A, b)),
            "inverse": (lambda: np.linalg.inv(A), lambda: spd.inverse(A)),
        }
        for name, (lu, ours) in cases.items():
            base, mine = [], []
            for _ in range(args.repeats):  # in turns
                base += timed(lu, 1)
                mine += timed(ours, 1)
            x0, x = lu(), ours()
            diff = float(np.abs(x - x0).max() / np.abs(x0).max())
            print(f"{n:,} × {k}×{k} {name:8s} {spread(base)}  {spread(mine)}  "
                  f"{statistics.median(base) / statistics.median(mine):.1f}×  {diff:.1e}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
