"""Shading normals benchmark (not a test): how far each normal mode jumps across
tetrahedron faces, how close it is to the input's normal, and what the GPU draws.

    .venv/bin/python bench/normals.py [--inputs spot,bunny,torus,...] [--size 192] [--no-gpu]

Inputs: the meshes of ``../shared/data`` (bunny, spot, fandisk; skipped when absent),
smooth shapes with an exact normal made here (a torus, an ellipsoid, a bumpy sphere) and
the shapes of bench/reconstruction.py (a thin disk, a knotted tube, a faceted solid, a
creased star prism, a critter with horns, ears and a tail).  Each is built by the
product's command line with its defaults, ``batch.py build INPUT --tetraquad OUT.npz``,
in a child process (procedural shapes written to a PLY first).

Per input and normal mode (core.normals: ``smooth``, the default; ``exact``, the
previous default, the baseline; ``blended``, the TetraQuads thesis's), in degrees:

- *jump*: the angle between the normals the two tets of a shared face give at the same
  point of C = 0 on it (core.normals.normal_jumps, 4 chords per face the surface
  crosses): median, p95, max;
- *off input*: the angle to the input's normal at points of C = 0 inside the tets
  (core.normals.surface_points_in_tets, 2 per tet): the exact normal of the smooth shapes
  made here, else the normal of the input face under the nearest of 10⁶ area-uniform
  samples (for a faceted input: its facets' normals): median, p95;
- *off ∇C*: the angle to the exact gradient, the normal of the surface drawn.

GPU (unless ``--no-gpu``; Mesa llvmpipe via EGL in background): each mode drawn by the
product's offscreen draw (NORMAL shading, the camera framing the box) at ``--size``²
against the CPU reference (core.raycast): the per-pixel angle (median, max), and the
image seams (core.normals.image_seams: second differences of the normal along rows and
columns, across tet boundaries and within one tet; median and p95) of the GPU image, the
CPU reference's beside it; and the milliseconds per frame of each mode (median of
``--frames``, taken in turns, with a one-pixel read back).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

import reconstruction  # noqa: E402  (bench/reconstruction.py: its inputs)

FILES = tuple(reconstruction.FILES)
SMOOTH_SHAPES = ("torus", "ellipsoid", "bumpy")
RECONSTRUCTION_SHAPES = ("disk", "knot", "facets", "creased", "critter")
MODES = ("smooth", "exact", "blended")
DISPLAY = {"smooth": "SMOOTH", "exact": "GRADIENT", "blended": "BLENDED"}
REFERENCE_SAMPLES = 1_000_000


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def smooth_shape(name: str):
    """(vertices, faces, exact normal function) of a smooth shape made here."""
    import trimesh

    if name == "torus":
        R, r = 1.0, 0.4
        m = trimesh.creation.torus(major_radius=R, minor_radius=r, major_sections=256, minor_sections=96)

        def normal(p):
            ring = p * [1.0, 1.0, 0.0]
            return unit(p - R * unit(ring))
    elif name == "ellipsoid":
        radii = np.array([1.0, 0.6, 0.35])
        m = trimesh.creation.icosphere(subdivisions=6)
        m = trimesh.Trimesh(m.vertices * radii, m.faces)

        def normal(p):
            return unit(p / radii**2)
    elif name == "bumpy":  # |p| = 1 + 0.25 sin 3θ cos 2φ
        def radius(d):
            theta, phi = np.arccos(np.clip(d[:, 2], -1, 1)), np.arctan2(d[:, 1], d[:, 0])
            return 1.0 + 0.25 * np.sin(3 * theta) * np.cos(2 * phi)

        m = trimesh.creation.icosphere(subdivisions=6)
        m = trimesh.Trimesh(m.vertices * radius(m.vertices)[:, None], m.faces)

        def normal(p, h=1e-6):
            f = lambda q: np.linalg.norm(q, axis=1) - radius(unit(q))
            return unit(np.stack([(f(p + h * e) - f(p - h * e)) / (2 * h) for e in np.eye(3)], axis=1))
    else:
        raise ValueError(name)
    return np.asarray(m.vertices), np.asarray(m.faces), normal


def load_input(name: str, workdir: Path):
    """(input path for the command line, vertices, faces, exact normal or None)."""
    import trimesh

    if name in SMOOTH_SHAPES:
        v, f, normal = smooth_shape(name)
        path = None
    else:
        loaded = reconstruction.load_input(name)  # a file of ../shared/data or a shape of its own
        if loaded is None:
            return None
        v, f, path = loaded
        normal = None
    if path is None:
        path = workdir / f"{name}.ply"
        trimesh.Trimesh(v, f, process=False).export(path)
    return path, v, f, normal


def build(path: Path, workdir: Path):
    """``batch.py build INPUT --tetraquad OUT.npz`` with the defaults; the TetraQuad."""
    from tetraquads.core.io import load_npz

    out = workdir / f"{path.stem}.npz"
    cmd = [sys.executable, str(ROOT / "batch.py"), "build", str(path), "--tetraquad", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"batch.py build failed ({proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}")
    return load_npz(out).tetraquad


def face_normal_reference(v, f):
    """The normal of the input face under the nearest of REFERENCE_SAMPLES samples."""
    from scipy.spatial import cKDTree

    from tetraquads.core.sampling import sample_surface

    s = sample_surface(v, f, REFERENCE_SAMPLES, seed=5)
    tree = cKDTree(s.points)
    return lambda p: s.normals[tree.query(p)[1]]


def pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


def core_rows(tq, normal):
    """{mode: {jump_*, off_input_*, off_grad_*}} (degrees)."""
    from tetraquads.core import normals as nm

    smooth = nm.SmoothGradient.of(tq)
    jumps = nm.normal_jumps(tq, MODES)
    p, ids = nm.surface_points_in_tets(tq, per_tet=2, seed=1)
    true = normal(p)
    grad = tq.gradient(p, ids)
    rows = {}
    for mode in MODES:
        n = nm.shading_normals(tq, p, ids, mode, smooth)
        off = nm.angles(n, true)
        off = np.minimum(off, 180.0 - off)  # the reference's orientation is not the point
        to_grad = nm.angles(n, grad)
        j = jumps[mode]
        rows[mode] = dict(jump_med=pct(j, 50), jump_p95=pct(j, 95), jump_max=float(j.max()), off_med=pct(off, 50),
                          off_p95=pct(off, 95), grad_med=pct(to_grad, 50), grad_p95=pct(to_grad, 95),
                          n_face=len(j), n_in=len(off))
    return rows


def gpu_rows(tq, size: int, frames: int):
    """{mode: {pixel_med, pixel_max, seam_*, ms}} of the GPU draw against core.raycast."""
    import gpu

    from tetraquads.core import camera
    from tetraquads.core.normals import angles, image_seams
    from tetraquads.core.raycast import raycast
    from tetraquads.shaders import draw, offscreen
    from tetraquads.shaders.gpu_data import upload

    V, P = camera.frame_bounds(*tq.bounds(), 1.0, margin=0.3)
    ref = raycast(tq, V, P, size, size)

    def eye(n):
        n_eye = n @ V[:3, :3].T
        p_eye = ref.points @ V[:3, :3].T + V[:3, 3]
        return n_eye * np.where((n_eye * -p_eye).sum(-1) < 0, -1.0, 1.0)[..., None]

    rows = {}
    data = upload(tq)
    offscreen_buffer = gpu.types.GPUOffScreen(size, size)
    times = {mode: [] for mode in MODES}
    try:
        for _ in range(frames):
            for mode in MODES:
                settings = draw.DisplaySettings(shading="NORMAL", normal_mode=DISPLAY[mode])
                with offscreen_buffer.bind():
                    fb = gpu.state.active_framebuffer_get()
                    fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
                    t0 = time.perf_counter()
                    draw.draw([(data, np.eye(4), settings)], V, P, (size, size))
                    fb.read_color(0, 0, 1, 1, 4, 0, "FLOAT")
                    times[mode].append(1000.0 * (time.perf_counter() - t0))
    finally:
        offscreen_buffer.free()
    for mode in MODES:
        settings = draw.DisplaySettings(shading="NORMAL", normal_mode=DISPLAY[mode])
        rgba, depth = offscreen.render_tetraquad(tq, V, P, size, size, settings=settings)
        hit = (depth < 1) & ref.hit
        n_gpu = rgba[..., :3].astype(np.float64) * 2 - 1
        n_gpu = np.where(hit[..., None], n_gpu, np.nan)
        n_cpu = eye(ref.normal(mode))
        per_pixel = angles(n_gpu[hit], n_cpu[hit])
        tet = np.where(hit, ref.tet, -1)
        across, within = image_seams(n_gpu, tet, ref.points)
        cpu_across, _ = image_seams(n_cpu, tet, ref.points)
        rows[mode] = dict(pixel_med=pct(per_pixel, 50), pixel_max=float(per_pixel.max()), seam_med=pct(across, 50),
                          seam_p95=pct(across, 95), cpu_seam_med=pct(cpu_across, 50), within_med=pct(within, 50),
                          within_p95=pct(within, 95), ms=float(np.median(times[mode])), pixels=int(hit.sum()))
    data.free()
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", default=",".join((*FILES, *SMOOTH_SHAPES, *RECONSTRUCTION_SHAPES)))
    ap.add_argument("--size", type=int, default=192, help="GPU image size (pixels, square)")
    ap.add_argument("--frames", type=int, default=5, help="timed frames per mode")
    ap.add_argument("--no-gpu", action="store_true", help="skip the GPU part")
    args = ap.parse_args(argv)
    if not args.no_gpu:
        import bpy  # noqa: F401  (before gpu)

        from tetraquads.shaders.gpu_init import ensure_gpu

        ensure_gpu()
    results = []
    with tempfile.TemporaryDirectory(prefix="tq-normals-") as tmp:
        workdir = Path(tmp)
        for name in args.inputs.split(","):
            loaded = load_input(name, workdir)
            if loaded is None:
                continue
            path, v, f, normal = loaded
            t0 = time.perf_counter()
            tq = build(path, workdir)
            built = time.perf_counter() - t0
            rows = core_rows(tq, normal or face_normal_reference(v, f))
            gpu_part = None if args.no_gpu else gpu_rows(tq, args.size, args.frames)
            results.append((name, tq, built, normal is not None, rows, gpu_part))
            _print_input(*results[-1])
    _print_summary(results)
    return 0


def _print_input(name, tq, built, exact_reference, rows, gpu_part) -> None:
    ref = "exact normal" if exact_reference else "nearest input face"
    print(f"\n## {name}: {tq.n_tets} tets (build {built:.1f} s), reference: {ref}")
    print("| mode | jump med | jump p95 | jump max | off input med | off input p95 | off ∇C med | off ∇C p95 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for mode, r in rows.items():
        print(f"| {mode} | {r['jump_med']:.3g} | {r['jump_p95']:.3g} | {r['jump_max']:.3g} | {r['off_med']:.3g} | "
              f"{r['off_p95']:.3g} | {r['grad_med']:.3g} | {r['grad_p95']:.3g} |")
    if gpu_part:
        print("| mode (GPU) | pixel vs CPU med | pixel max | seam med (CPU) | seam p95 | within-tet med | within p95 | ms/frame |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for mode, g in gpu_part.items():
            print(f"| {mode} | {g['pixel_med']:.2g} | {g['pixel_max']:.2g} | {g['seam_med']:.3g} ({g['cpu_seam_med']:.3g}) | "
                  f"{g['seam_p95']:.3g} | {g['within_med']:.3g} | {g['within_p95']:.3g} | {g['ms']:.0f} |")
    sys.stdout.flush()


def _print_summary(results) -> None:
    if not results:
        return
    print("\n## per input: exact → smooth (blended), degrees; frame time smooth ÷ exact")
    print("| input | tets | jump med | jump p95 | jump max | off input med | off input p95 | GPU seam med | frame ÷ |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, tq, _, exact_reference, rows, gpu_part in results:
        e, s, b = rows["exact"], rows["smooth"], rows["blended"]
        cells = [f"{name}{' (exact normal)' if exact_reference else ''}", f"{tq.n_tets:,}"]
        cells += [f"{e[k]:.3g} → {s[k]:.1g}" for k in ("jump_med", "jump_p95", "jump_max")]
        cells += [f"{e[k]:.3g} → {s[k]:.3g} ({b[k]:.3g})" for k in ("off_med", "off_p95")]
        if gpu_part:
            ge, gs, gb = gpu_part["exact"], gpu_part["smooth"], gpu_part["blended"]
            cells += [f"{ge['seam_med']:.3g} → {gs['seam_med']:.3g} ({gb['seam_med']:.3g})", f"{gs['ms'] / ge['ms']:.2f}"]
        else:
            cells += ["", ""]
        print("| " + " | ".join(cells) + " |")
    print("\n## summary over the inputs (median [range]); ratios to the exact gradient of the same input")

    def span(values):
        v = np.asarray(values, dtype=np.float64)
        return f"{np.median(v):.3g} [{v.min():.3g}, {v.max():.3g}]"

    for mode in MODES:
        jm = [r[4][mode]["jump_med"] for r in results]
        jx = [r[4][mode]["jump_max"] for r in results]
        om = [r[4][mode]["off_med"] for r in results]
        ratio = [r[4][mode]["off_med"] / max(r[4]["exact"]["off_med"], 1e-12) for r in results]
        line = f"- {mode}: jump median {span(jm)}°, max {span(jx)}°; off input median {span(om)}°, ÷ exact {span(ratio)}"
        gpus = [r[5][mode] for r in results if r[5]]
        if gpus:
            seam = [g["seam_med"] for g in gpus]
            ms = [g["ms"] / max(r[5]["exact"]["ms"], 1e-9) for r, g in zip([r for r in results if r[5]], gpus)]
            line += f"; GPU seam median {span(seam)}°, frame time ÷ exact {span(ms)}"
        print(line)


if __name__ == "__main__":
    sys.exit(main())
