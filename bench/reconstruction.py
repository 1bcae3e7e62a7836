"""Reconstruction benchmark: TetraQuad build vs Screened Poisson (open3d), same samples.

    .venv/bin/python bench/reconstruction.py [--shapes bunny,spot,...] [--samples 100000]

For each shape (bunny, spot, fandisk from ``../shared/data`` — skipped with a message when
absent — and two procedural shapes): draw the samples once, then

* TetraQuad: core.build (band tetrahedralization and fit timed separately), the zero set
  from core.extract (``EXTRACT_SUBDIVISIONS``), as is (watertight) and cropped like
  Poisson's density crop, from the samples alone: faces farther than half a band edge
  from every sample (the hole fills of open scans) removed — the better of the two is
  compared, as for Poisson; the spurious-sheet target is checked on the uncropped mesh;
* Screened Poisson (open3d ``create_from_point_cloud_poisson``) at depths 7 and 8, each as
  is and with the vertices below the 2 % density quantile cropped; the better of the two
  (by Chamfer) is that depth's baseline.

Metrics, relative to the input's bounding-box diagonal, with exact point-to-triangle
distances (open3d ``RaycastingScene.compute_distance``): points drawn area-uniformly on
the output → distance to the input surface, and points on the input → distance to the
output; Chamfer = mean of the two one-sided means; p95 and max over both directions;
spurious = share of the output's area farther than 1 % of the diagonal from the input.
Needs ``bench/requirements.txt`` (open3d-cpu; its import needs Debian libusb-1.0-0).
Not a test: it prints a table, the ratios to Poisson and which targets are met.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"

#: from an earlier run: Poisson Chamfer ÷ diagonal, better of cropped / as is
REFERENCE_POISSON = {"bunny": (1.6e-4, 8.1e-5), "spot": (1.1e-4, 5.0e-5), "fandisk": (1.9e-4, 7.0e-5)}
FILES = {"bunny": "stanford-bunny.obj", "spot": "spot.obj", "fandisk": "fandisk.obj"}
WATERTIGHT = {"spot", "fandisk", "torus", "blob"}
METRIC_POINTS = 200_000
SPURIOUS_DISTANCE = 0.01
#: marching-tetrahedra subdivision of each band tet for the metrics (flat facets at
#: subdivision 2 alone cost ~1e-4 of the diagonal on the bunny)
EXTRACT_SUBDIVISIONS = 4
#: the TetraQuad crop: faces farther than this × resolution × diagonal from every sample
CROP = 0.5



def procedural(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Two watertight procedural inputs: a torus, and a sphere with a smooth radial bump field."""
    import trimesh

    if name == "torus":
        m = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=192, minor_sections=96)
        return np.asarray(m.vertices), np.asarray(m.faces)
    m = trimesh.creation.icosphere(subdivisions=6)
    v = np.asarray(m.vertices)
    r = 1.0 + 0.18 * np.sin(3 * v[:, 0]) * np.sin(3 * v[:, 1] + 0.5) * np.sin(3 * v[:, 2] + 1.0)
    return v * r[:, None], np.asarray(m.faces)


def load_shape(name: str):
    from tetraquads.core.io import load_geometry

    if name in FILES:
        path = DATA / FILES[name]
        if not path.is_file():
            print(f"skip {name}: {path} not found")
            return None
        g = load_geometry(path)
        return np.asarray(g.vertices), np.asarray(g.faces)
    return procedural(name)


# ---------------------------------------------------------------------------------------
# metrics


def _scene(vertices, faces):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
    )
    return scene


def _distance(scene, points) -> np.ndarray:
    import open3d as o3d

    q = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def metrics(out_v, out_f, in_v, in_f, in_points, diag: float, seed: int = 1) -> dict[str, float]:
    """Chamfer, p95, max (÷ diagonal) and spurious share between output and input meshes."""
    from tetraquads.core.sampling import sample_surface

    if len(out_f) == 0:
        return {"chamfer": np.inf, "p95": np.inf, "max": np.inf, "spurious": 1.0, "one_out": np.inf, "one_in": np.inf}
    out_pts, _ = sample_surface(out_v, out_f, METRIC_POINTS, seed=seed, allow_flat=True)
    d_out = _distance(_scene(in_v, in_f), out_pts) / diag  # output → input
    d_in = _distance(_scene(out_v, out_f), in_points) / diag  # input → output
    both = np.concatenate([d_out, d_in])
    return {
        "chamfer": 0.5 * (d_out.mean() + d_in.mean()),
        "one_out": d_out.mean(),
        "one_in": d_in.mean(),
        "p95": float(np.percentile(both, 95)),
        "max": float(both.max()),
        "spurious": float((d_out > SPURIOUS_DISTANCE).mean()),
    }


# ---------------------------------------------------------------------------------------
# methods


def run_tetraquad(v, f, points, normals, params):
    from tetraquads.core.build import build_from_points
    from tetraquads.core.extract import extract_zero_set

    t0 = time.perf_counter()
    result = build_from_points(points, normals, params)
    seconds = time.perf_counter() - t0
    t1 = time.perf_counter()
    mv, mf = extract_zero_set(result.tetraquad, subdivisions=EXTRACT_SUBDIVISIONS)
    return result, seconds, (mv, mf), time.perf_counter() - t1


def run_poisson(points, normals, depth: int):
    """Screened Poisson at ``depth``: (mesh as is, mesh cropped at the 2 % density quantile, seconds)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(points)
    pcd.normals = o3d.utility.Vector3dVector(normals)
    t0 = time.perf_counter()
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
    seconds = time.perf_counter() - t0
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    dens = np.asarray(dens)
    keep = dens >= np.quantile(dens, 0.02)
    fk = f[keep[f].all(axis=1)]
    return (v, f), (v, fk), seconds


# ---------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", default="bunny,spot,fandisk,torus,blob")
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--resolution", type=float, default=None)
    ap.add_argument("--method", default=None)
    ap.add_argument("--band", type=float, default=None)
    ap.add_argument("--refinement-steps", type=int, default=None, dest="refinement_steps")
    ap.add_argument("--no-poisson", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="any other BuildParams field, e.g. --set gradient_fraction=1")
    args = ap.parse_args(argv)
    from tetraquads.core.params import BuildParams
    from tetraquads.core.sampling import sample_surface

    try:
        import open3d  # noqa: F401
    except ImportError as exc:
        print(f"open3d is needed (pip install -r bench/requirements.txt): {exc}")
        return 1
    rows = []
    for name in [s.strip() for s in args.shapes.split(",") if s.strip()]:
        shape = load_shape(name)
        if shape is None:
            continue
        v, f = shape
        diag = float(np.linalg.norm(v.max(0) - v.min(0)))
        points, normals = sample_surface(v, f, args.samples, seed=0)
        ref_points, _ = sample_surface(v, f, METRIC_POINTS, seed=7)
        kw = {k: getattr(args, k) for k in ("resolution", "method", "refinement_steps", "band") if getattr(args, k) is not None}
        defaults = BuildParams().as_dict()
        for item in args.set:
            key, _, value = item.partition("=")
            kw[key] = type(defaults[key])(value)
        params = BuildParams.from_dict(dict(samples=args.samples, **kw))
        result, seconds, (mv, mf), t_extract = run_tetraquad(v, f, points, normals, params)
        tq = result.tetraquad
        m = metrics(mv, mf, v, f, ref_points, diag)
        row = {"shape": name, "method": "TetraQuad", "seconds": seconds,
               "t_tet": result.timings.get("tetrahedralize", np.nan),
               "t_fit": result.timings.get("fit", 0.0) + result.timings.get("refine", 0.0),
               "tets": tq.n_tets, "qverts": tq.n_vertices, "tris": len(mf), **m}
        print(_fmt(row), f"(extract {t_extract:.1f} s, residual {result.residual.get('rms_value', np.nan):.2e})", flush=True)
        # cropped like Poisson's density crop, from the samples alone: drop the faces
        # farther than half a band edge from every sample (hole fills)
        from scipy.spatial import cKDTree

        far = cKDTree(points).query(mv[mf].mean(axis=1))[0] > CROP * params.resolution * diag
        mc = metrics(mv, mf[~far], v, f, ref_points, diag)
        crow = {**row, "method": "TetraQuadcrop", "tris": int((~far).sum()), **mc}
        print(_fmt(crow), flush=True)
        rows.append(row)
        rows.append({**(crow if crow["chamfer"] < row["chamfer"] else row), "method": "TetraQuad*"})
        if args.no_poisson:
            continue
        for depth in (7, 8):
            plain, cropped, t_p = run_poisson(points, normals, depth)
            best = None
            for label, (pv, pf) in (("", plain), ("crop", cropped)):
                pm = metrics(pv, pf, v, f, ref_points, diag)
                prow = {"shape": name, "method": f"Poisson{depth}{label}", "seconds": t_p, "t_tet": np.nan,
                        "t_fit": np.nan, "tets": 0, "qverts": 0, "tris": len(pf), **pm}
                print(_fmt(prow), flush=True)
                if best is None or pm["chamfer"] < best["chamfer"]:
                    best = prow
            rows.append({**best, "method": f"Poisson{depth}*"})
    print()
    print(_header())
    for r in rows:
        print(_fmt(r))
    print()
    _verdict(rows)
    return 0


_COLS = ("shape", "method", "seconds", "t_tet", "t_fit", "tets", "qverts", "tris", "chamfer", "p95", "max", "spurious")


def _header() -> str:
    return "{:<8} {:<13} {:>7} {:>6} {:>6} {:>8} {:>7} {:>7} {:>9} {:>9} {:>9} {:>8}".format(*_COLS)


def _fmt(r) -> str:
    return "{:<8} {:<13} {:>7.2f} {:>6.2f} {:>6.2f} {:>8d} {:>7d} {:>7d} {:>9.2e} {:>9.2e} {:>9.2e} {:>7.3f}%".format(
        r["shape"], r["method"], r["seconds"], r["t_tet"], r["t_fit"], int(r["tets"]), int(r["qverts"]),
        int(r["tris"]), r["chamfer"], r["p95"], r["max"], 100 * r["spurious"])


def _verdict(rows) -> None:
    by = {(r["shape"], r["method"]): r for r in rows}
    for shape in dict.fromkeys(r["shape"] for r in rows):
        tq = by.get((shape, "TetraQuad*"))
        p7, p8 = by.get((shape, "Poisson7*")), by.get((shape, "Poisson8*"))
        if tq is None:
            continue
        parts = []
        if p8 is not None:
            parts.append(f"Chamfer/P8 {tq['chamfer'] / p8['chamfer']:.2f}, time/P8 {tq['seconds'] / p8['seconds']:.2f}")
        if p7 is not None:
            parts.append(f"Chamfer/P7 {tq['chamfer'] / p7['chamfer']:.2f}")
        checks = []
        if shape in ("bunny", "spot") and p8 is not None:
            checks.append(("Chamfer <= P8", tq["chamfer"] <= p8["chamfer"]))
            checks.append(("<= 30k quadric vertices", tq["qverts"] <= 30_000))
            checks.append(("time <= 3x P8", tq["seconds"] <= 3 * p8["seconds"]))
        if shape == "fandisk" and p7 is not None:
            checks.append(("Chamfer <= P7", tq["chamfer"] <= p7["chamfer"]))
        limit = 0.015 if shape == "bunny" else 0.001
        whole = by[(shape, "TetraQuad")]  # spurious share of the watertight (uncropped) result
        checks.append((f"spurious <= {100 * limit:.1f}% (uncropped)", whole["spurious"] <= limit))
        print(f"{shape}: " + "; ".join(parts) + " | " + ", ".join(f"{n}: {'MET' if ok else 'missed'}" for n, ok in checks))


if __name__ == "__main__":
    sys.exit(main())
