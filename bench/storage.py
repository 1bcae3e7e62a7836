"""Benchmark: TetraQuad ⇄ Blender mesh for about a million tetrahedra.

    .venv/bin/python bench/storage.py [--cells 55] [--repeats 3]

Prints the median seconds of ``storage.tetraquad_to_mesh`` (store), ``storage.
object_to_tetraquad`` (read back, exact), saving the .blend and reopening it plus
reading back, and, as the baseline in the same process, Blender's ``Mesh.from_pydata``
with the same vertices and 4-corner faces (geometry only, no quadrics) and the npz
round trip of ``core.io``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]



def timed(fn, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", type=int, default=55, help="grid cells per side (6 tets per cell; 55 -> 998,250 tets)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per measurement (median is printed)")
    args = parser.parse_args(argv)

    import bpy

    from tetraquads import storage
    from tetraquads.core.io import load_npz, save_npz
    from tetraquads.core.tetraquad import TetraQuad, tet_grid

    rng = np.random.default_rng(0)
    v, t = tet_grid((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), args.cells, jitter=0.2, seed=1)
    a = rng.normal(size=(len(v), 4, 4))
    tq = TetraQuad(v, t, a + np.swapaxes(a, 1, 2), {"bench": True})
    print(f"TetraQuad: {tq.n_tets:,} tets, {tq.n_vertices:,} vertices; median of {args.repeats} runs")

    def store():
        mesh = storage.tetraquad_to_mesh(tq, "Bench")
        obj = bpy.data.objects.new("Bench", mesh)
        bpy.context.scene.collection.objects.link(obj)
        return obj

    def fresh():
        for o in list(bpy.data.objects):
            bpy.data.objects.remove(o)
        for m in list(bpy.data.meshes):
            bpy.data.meshes.remove(m)

    store_times = []
    for _ in range(args.repeats):
        fresh()
        t0 = time.perf_counter()
        obj = store()
        store_times.append(time.perf_counter() - t0)
    t_store = statistics.median(store_times)
    t_read, back = timed(lambda: storage.object_to_tetraquad(obj), args.repeats)
    exact = np.array_equal(back.vertices, tq.vertices) and np.array_equal(back.quadrics, tq.quadrics) and np.array_equal(back.tets, tq.tets)

    with tempfile.TemporaryDirectory() as tmp:
        blend = str(Path(tmp) / "bench.blend")
        t_save, _ = timed(lambda: bpy.ops.wm.save_as_mainfile(filepath=blend, compress=False), args.repeats)

        def reopen():
            bpy.ops.wm.open_mainfile(filepath=blend)
            return storage.object_to_tetraquad(bpy.data.objects["Bench"])

        t_reopen, again = timed(reopen, args.repeats)
        exact_reopen = np.array_equal(again.vertices, tq.vertices) and np.array_equal(again.quadrics, tq.quadrics)
        size_mb = Path(blend).stat().st_size / 1e6

        npz = Path(tmp) / "bench.npz"
        t_npz, _ = timed(lambda: (save_npz(npz, tq), load_npz(npz)), args.repeats)

    def pydata():
        mesh = bpy.data.meshes.new("Pydata")
        mesh.from_pydata(tq.vertices.tolist(), [], tq.tets.tolist())
        return mesh

    t_pydata, _ = timed(pydata, 1)

    print(f"store  (tetraquad_to_mesh + link)   {t_store:8.3f} s")
    print(f"read   (object_to_tetraquad)        {t_read:8.3f} s   exact: {exact}")
    print(f"save   (.blend, {size_mb:6.1f} MB)          {t_save:8.3f} s")
    print(f"reopen (open_mainfile + read)       {t_reopen:8.3f} s   exact: {exact_reopen}")
    print(f"baseline Mesh.from_pydata (1 run)   {t_pydata:8.3f} s   store is {t_pydata / t_store:5.1f}x faster")
    print(f"baseline npz save + load            {t_npz:8.3f} s   store + read = {(t_store + t_read) / t_npz:5.2f}x of it")
    return 0 if exact and exact_reopen else 1


if __name__ == "__main__":
    sys.exit(main())
