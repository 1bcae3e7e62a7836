"""Reconstruction benchmark: what ``batch.py build ... --mesh`` gives, against Screened
Poisson (open3d) on the same points, in the same run.

    .venv/bin/python bench/reconstruction.py [--inputs spot,bunny-scan,...] [--samples 100000]

Inputs: the meshes of ``../shared/data`` (bunny, spot, fandisk; skipped with a message
when absent), procedural shapes made here (a thin disk, a tube along a trefoil knot, a
faceted low-poly solid, a creased box, a critter with horns, ears and a tail; an open
curved sheet, the leaf), and a *scan* of each (``NAME-scan``): ``--samples`` area-uniform points with Gaussian noise of
σ = 0.2 % or 0.5 % of the diagonal (alternating along the list of all inputs, so a scan
gets the same σ and seed in any ``--inputs`` subset) plus 0.5 % outliers uniform in
the box, written without normals to an ``.xyz`` file.

For each input the product's own command line runs in a child process with its defaults:
``batch.py build INPUT --tetraquad OUT.npz --mesh OUT.ply`` (plus ``--crop`` on open
inputs, the bunny, the leaf and their scans).  Its build time is the ``seconds`` the build records in
the TetraQuad's metadata (sampling or normals, band, fit; per stage in ``timings``), the
wall time of the whole command is given beside it.  Screened Poisson
(``create_from_point_cloud_poisson``) runs on the same points: for a mesh the samples and
normals the build stored in OUT.npz; for a scan all of the scan's points with normals
estimated by open3d (30 neighbours, tangent-plane orientation) — at depths 8, 9 and 10,
each as is and cropped at the 2 % density quantile; the best by Chamfer is the baseline,
and the time ratio is to depth 8 (as is).

Metrics against the clean input mesh, ÷ its bounding-box diagonal, with exact distances
(open3d ``RaycastingScene``) from ``METRIC_POINTS`` area-uniform points on each side:
Chamfer = mean of the two one-sided mean distances; far = share of the output's area
farther than 1 % of the diagonal from the input; comps = connected components of the
output (the input's in brackets); off30 = share of the output's area whose normal is
more than 30° off the nearest input triangle's (unsigned).  Targets checked per input:
Chamfer ≤ the best Poisson, far ≤ 0.1 %, comps ≤ the input's, off30 ≤ Poisson's,
≤ 30k quadric vertices, build ≤ 2× Poisson-8.
Needs ``bench/requirements.txt`` (open3d-cpu; its import needs Debian libusb-1.0-0).
Not a test: it prints a table and which targets are met.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"

FILES = {"bunny": "stanford-bunny.obj", "spot": "spot.obj", "fandisk": "fandisk.obj"}
PROCEDURAL = ("disk", "knot", "facets", "creased", "critter")
#: open shapes added after the list above (and its scans), so every input before them
#: keeps its noise level and seed
OPEN_SHAPES = ("leaf",)
#: inputs with holes: their --mesh output is cropped (--crop)
OPEN = {"bunny", *OPEN_SHAPES}
METRIC_POINTS = 200_000
FAR_DISTANCE = 0.01
NORMAL_ANGLE = 30.0
POISSON_DEPTHS = (8, 9, 10)
OUTLIER_SHARE = 0.005
NOISE = (0.002, 0.005)


# ---------------------------------------------------------------------------------------
# inputs


def _grid_surface(point, nu: int, nv: int, wrap_u: bool, wrap_v: bool):
    """Triangles of a parametric surface point(u, v) on [0,1)² sampled nu × nv."""
    u = np.arange(nu) / nu if wrap_u else np.linspace(0, 1, nu)
    v = np.arange(nv) / nv if wrap_v else np.linspace(0, 1, nv)
    U, V = np.meshgrid(u, v, indexing="ij")
    P = point(U, V).reshape(-1, 3)
    idx = np.arange(nu * nv).reshape(nu, nv)
    iu = np.arange(nu if wrap_u else nu - 1)
    iv = np.arange(nv if wrap_v else nv - 1)
    a = idx[iu[:, None], iv[None, :]]
    b = idx[(iu[:, None] + 1) % nu, iv[None, :]]
    c = idx[(iu[:, None] + 1) % nu, (iv[None, :] + 1) % nv]
    d = idx[iu[:, None], (iv[None, :] + 1) % nv]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return P, F


def procedural(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Test shapes: closed ones with thin parts, creases, facets, a knotted tube,
    protrusions; and an open, curved sheet."""
    import trimesh

    if name == "leaf":  # an open sheet, an oval narrowing to its tips, curled and waved
        def point(U, V):
            a, r = 2 * np.pi * U, np.sqrt(V)  # polar over the unit disk, area-fair rings
            x, y = 1.2 * r * np.cos(a), 0.6 * r * np.sin(a) * (1 - 0.5 * (r * np.cos(a)) ** 2)
            return np.stack([x, y, 0.35 * y**2 + 0.08 * np.sin(3 * x) + 0.1 * x**2], -1)
        v, f = _grid_surface(point, 240, 90, True, False)
        m = trimesh.Trimesh(v, f, process=True)  # the rings' centre points merge into one
        m.update_faces(m.nondegenerate_faces())
        m.remove_unreferenced_vertices()
    elif name == "disk":  # a thin plate with sharp rims: 4 % of its diameter thick
        m = trimesh.creation.cylinder(radius=1.0, height=0.08, sections=160)
    elif name == "knot":  # a tube around a trefoil knot
        def point(U, V):
            t = 2 * np.pi * U
            c = np.stack([np.sin(t) + 2 * np.sin(2 * t), np.cos(t) - 2 * np.cos(2 * t), -np.sin(3 * t)], -1)
            dc = np.stack([np.cos(t) + 4 * np.cos(2 * t), -np.sin(t) + 4 * np.sin(2 * t), -3 * np.cos(3 * t)], -1)
            T = dc / np.linalg.norm(dc, axis=-1, keepdims=True)
            N = np.cross(T, np.array([0.0, 0.0, 1.0]))
            N /= np.linalg.norm(N, axis=-1, keepdims=True)
            B = np.cross(T, N)
            s = 2 * np.pi * V
            return c + 0.35 * (np.cos(s)[..., None] * N + np.sin(s)[..., None] * B)
        v, f = _grid_surface(point, 480, 48, True, True)
        m = trimesh.Trimesh(v, f[:, ::-1], process=True)
    elif name == "facets":  # a faceted low-poly solid: convex hull of 40 points
        rng = np.random.default_rng(11)
        p = rng.normal(size=(40, 3)) * np.array([1.0, 0.7, 0.5])
        m = trimesh.convex.convex_hull(p)
    elif name == "creased":  # a five-pointed star prism: convex and concave creases
        k = np.arange(10)
        rad = np.where(k % 2 == 0, 1.0, 0.45)
        ring = np.stack([rad * np.cos(np.pi * k / 5), rad * np.sin(np.pi * k / 5)], 1)
        v = np.concatenate([np.c_[ring, np.full(10, -0.3)], np.c_[ring, np.full(10, 0.3)], [[0, 0, -0.3], [0, 0, 0.3]]])
        j = (k + 1) % 10
        f = np.concatenate([np.stack([k, j, j + 10], 1), np.stack([k, j + 10, k + 10], 1),
                            np.stack([np.full(10, 20), j, k], 1), np.stack([np.full(10, 21), k + 10, j + 10], 1)])
        m = trimesh.Trimesh(v, f, process=True)
        m.fix_normals()
    elif name == "critter":  # a body with two horns, two ears and a tail (thin, pointed)
        m = trimesh.creation.icosphere(subdivisions=6)
        u = np.asarray(m.vertices)
        r = np.ones(len(u))
        spikes = [((0.35, 0.35, 0.87), 0.9, 0.16), ((-0.35, 0.35, 0.87), 0.9, 0.16),  # horns
                  ((0.75, 0.1, 0.6), 0.45, 0.3), ((-0.75, 0.1, 0.6), 0.45, 0.3),  # ears
                  ((0.0, -1.0, -0.15), 1.4, 0.12)]  # tail
        for axis, length, width in spikes:
            a = np.asarray(axis) / np.linalg.norm(axis)
            s = np.clip((u @ a - np.cos(width)) / (1 - np.cos(width)), 0, 1)
            r += length * s**2
        m = trimesh.Trimesh(u * r[:, None] * np.array([1.0, 1.3, 0.8]), m.faces)
    else:
        raise ValueError(name)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def load_input(name: str):
    """(vertices, faces) of the clean mesh behind input ``name`` (NAME or NAME-scan)."""
    from tetraquads.core.io import load_geometry

    base = name[: -len("-scan")] if name.endswith("-scan") else name
    if base in FILES:
        path = DATA / FILES[base]
        if not path.is_file():
            print(f"skip {name}: {path} not found")
            return None
        g = load_geometry(path)
        return np.asarray(g.vertices), np.asarray(g.faces), path
    v, f = procedural(base)
    return v, f, None


def make_scan(v, f, count: int, sigma: float, seed: int):
    """Points of a scan of (v, f): area-uniform, Gaussian noise σ × diagonal, plus
    OUTLIER_SHARE uniform outliers in the box grown by 5 %."""
    from tetraquads.core.sampling import sample_surface

    rng = np.random.default_rng(seed)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    p, _ = sample_surface(v, f, count, seed=seed)
    p = p + rng.normal(scale=sigma * diag, size=p.shape)
    lo, hi = v.min(0), v.max(0)
    pad = 0.05 * (hi - lo)
    out = rng.uniform(lo - pad, hi + pad, size=(int(round(OUTLIER_SHARE * count)), 3))
    return np.concatenate([p, out])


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


def _tensor(points):
    import open3d as o3d

    return o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))


def components(faces: np.ndarray, n_vertices: int) -> int:
    """Connected components of a triangle mesh (vertices joined by edges)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, dtype=np.int64)
    used = np.unique(f)
    e = f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    _, labels = connected_components(g, directed=False)
    return int(len(np.unique(labels[used])))


def merged(v, f):
    import trimesh

    m = trimesh.Trimesh(v, f, process=False)
    m.merge_vertices()
    return np.asarray(m.vertices), np.asarray(m.faces)


class Reference:
    """The clean input mesh: its distance scene, face normals and metric points."""

    def __init__(self, v, f):
        from tetraquads.core.sampling import face_areas_normals, sample_surface

        self.v, self.f = merged(v, f)
        self.diag = float(np.linalg.norm(self.v.max(0) - self.v.min(0)))
        self.scene = _scene(self.v, self.f)
        self.normals = face_areas_normals(self.v, self.f)[1]
        self.points, _ = sample_surface(self.v, self.f, METRIC_POINTS, seed=7, allow_flat=True)
        self.components = components(self.f, len(self.v))

    def metrics(self, out_v, out_f) -> dict[str, float]:
        from tetraquads.core.sampling import sample_surface

        if len(out_f) == 0:
            return {"chamfer": np.inf, "far": 1.0, "off30": 1.0, "comps": 0, "tris": 0}
        pts, nrm = sample_surface(out_v, out_f, METRIC_POINTS, seed=1, allow_flat=True)
        closest = self.scene.compute_closest_points(_tensor(pts))
        d_out = np.linalg.norm(closest["points"].numpy() - pts, axis=1) / self.diag
        ref_n = self.normals[closest["primitive_ids"].numpy().astype(np.int64)]
        cos = np.abs(np.einsum("ij,ij->i", ref_n, nrm))
        d_in = _scene(out_v, out_f).compute_distance(_tensor(self.points)).numpy() / self.diag
        return {
            "chamfer": 0.5 * (float(d_out.mean()) + float(d_in.mean())),
            "far": float((d_out > FAR_DISTANCE).mean()),
            "off30": float((cos < np.cos(np.radians(NORMAL_ANGLE))).mean()),
            "comps": components(out_f, len(out_v)),
            "tris": int(len(out_f)),
        }


# ---------------------------------------------------------------------------------------
# the two methods


def run_cli(input_path: Path, workdir: Path, crop: bool, extra: list[str]):
    """``batch.py build INPUT --tetraquad OUT.npz --mesh OUT.ply`` with the defaults;
    returns (mesh vertices, faces, npz contents, wall seconds)."""
    import trimesh

    from tetraquads.core.io import load_npz

    npz, ply = workdir / "out.npz", workdir / "out.ply"
    cmd = [sys.executable, str(ROOT / "batch.py"), "build", str(input_path), "--tetraquad", str(npz), "--mesh", str(ply)]
    cmd += (["--crop"] if crop else []) + extra
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"batch.py build failed ({proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}")
    mesh = trimesh.load(str(ply), process=False)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), load_npz(npz), wall


def open3d_normals(points):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    pcd.orient_normals_consistent_tangent_plane(30)
    return np.asarray(pcd.normals)


def run_poisson(points, normals, depth: int):
    """Screened Poisson at ``depth``: (mesh as is, cropped at the 2 % density quantile, seconds)."""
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
    return (v, f), (v, f[keep[f].all(axis=1)]), seconds


# ---------------------------------------------------------------------------------------


def default_inputs() -> list[str]:
    names = list(FILES) + list(PROCEDURAL)
    return names + [f"{n}-scan" for n in names] + [x for n in OPEN_SHAPES for x in (n, f"{n}-scan")]


def bench_input(name: str, args, workdir: Path) -> list[dict]:
    all_inputs = default_inputs()
    index = all_inputs.index(name) if name in all_inputs else len(all_inputs)
    shape = load_input(name)
    if shape is None:
        return []
    v, f, path = shape
    ref = Reference(v, f)
    base = name[: -len("-scan")] if name.endswith("-scan") else name
    scan = name.endswith("-scan")
    if scan:
        sigma = NOISE[index % len(NOISE)]
        points = make_scan(v, f, args.samples, sigma, seed=index)
        path = workdir / f"{name}.xyz"
        np.savetxt(path, points, fmt="%.7g")
    elif path is None:
        import trimesh

        path = workdir / f"{name}.ply"
        trimesh.Trimesh(v, f, process=False).export(str(path))
    extra = [] if args.samples == 100_000 else ["--samples", str(args.samples)]
    mv, mf, contents, wall = run_cli(path, workdir, base in OPEN, extra + args.cli)
    tq = contents.tetraquad
    meta = tq.metadata
    label = name + (" (σ %.1f%%)" % (100 * sigma) if scan else "")
    row = {"input": label, "method": "TetraQuad" + (" --crop" if base in OPEN else ""),
           "seconds": float(meta.get("seconds", np.nan)), "wall": wall, "qverts": tq.n_vertices,
           "timings": meta.get("timings", {}), "ref_comps": ref.components, **ref.metrics(mv, mf)}
    print(_fmt(row), "| stages", " ".join(f"{k} {x:.2f}" for k, x in row["timings"].items()
                                          if isinstance(x, (int, float))), flush=True)
    rows = [row]
    if args.no_poisson:
        return rows
    if scan:
        t0 = time.perf_counter()
        pn = open3d_normals(points)
        t_normals = time.perf_counter() - t0
        pp = points
    else:
        pp, pn, t_normals = contents.samples, contents.normals, 0.0
    best = None
    for depth in POISSON_DEPTHS:
        plain, cropped, t_p = run_poisson(pp, pn, depth)
        for tag, (pv, pf) in (("", plain), (" crop", cropped)):
            prow = {"input": label, "method": f"Poisson-{depth}{tag}", "seconds": t_p + t_normals, "wall": np.nan,
                    "qverts": 0, "ref_comps": ref.components, **ref.metrics(pv, pf)}
            print(_fmt(prow), flush=True)
            if depth == 8 and not tag:
                p8 = prow
            if best is None or prow["chamfer"] < best["chamfer"]:
                best = prow
    rows.append({**best, "method": "best " + best["method"], "p8_seconds": p8["seconds"]})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", default=",".join(default_inputs()),
                    help="comma-separated: " + ", ".join(default_inputs()))
    ap.add_argument("--samples", type=int, default=100_000, help="points of each scan, and --samples of the build (default 100000)")
    ap.add_argument("--no-poisson", action="store_true")
    ap.add_argument("--cli", nargs=argparse.REMAINDER, default=[], help="extra batch.py build options (after everything else)")
    args = ap.parse_args(argv)
    try:
        import open3d  # noqa: F401
    except ImportError as exc:
        print(f"open3d is needed (pip install -r bench/requirements.txt): {exc}")
        return 1
    rows = []
    with tempfile.TemporaryDirectory(prefix="tq_bench_") as tmp:
        for name in (n.strip() for n in args.inputs.split(",") if n.strip()):
            rows += bench_input(name, args, Path(tmp))
    print()
    print(_header())
    for r in rows:
        print(_fmt(r))
    print()
    _verdict(rows)
    return 0


def _header() -> str:
    return "{:<22} {:<20} {:>7} {:>7} {:>7} {:>8} {:>9} {:>7} {:>7} {:>8}".format(
        "input", "method", "build s", "wall s", "qverts", "tris", "Chamfer", "far %", "off30 %", "comps")


def _fmt(r) -> str:
    return "{:<22} {:<20} {:>7.2f} {:>7.2f} {:>7d} {:>8d} {:>9.2e} {:>7.3f} {:>7.3f} {:>4d} ({:d})".format(
        r["input"], r["method"], r["seconds"], r["wall"], int(r["qverts"]), int(r["tris"]), r["chamfer"],
        100 * r["far"], 100 * r["off30"], int(r["comps"]), int(r["ref_comps"]))


def _verdict(rows) -> None:
    ours = [r for r in rows if r["method"].startswith("TetraQuad")]
    best = {r["input"]: r for r in rows if r["method"].startswith("best ")}
    for tq in ours:
        p = best.get(tq["input"])
        checks = [("far <= 0.1%", tq["far"] <= 0.001), ("comps <= input's", tq["comps"] <= tq["ref_comps"]),
                  ("<= 30k quadric vertices", tq["qverts"] <= 30_000)]
        parts = []
        if p is not None:
            parts = [f"Chamfer/best Poisson {tq['chamfer'] / p['chamfer']:.2f} ({p['method'][5:]})",
                     f"build/Poisson-8 {tq['seconds'] / p['p8_seconds']:.2f}"]
            checks += [("Chamfer <= best Poisson", tq["chamfer"] <= p["chamfer"]),
                       ("off30 <= Poisson's", tq["off30"] <= p["off30"]),
                       ("build <= 2x Poisson-8", tq["seconds"] <= 2 * p["p8_seconds"])]
        print(f"{tq['input']}: " + "; ".join(parts) + " | "
              + ", ".join(f"{n}: {'MET' if ok else 'missed'}" for n, ok in checks))


if __name__ == "__main__":
    sys.exit(main())
