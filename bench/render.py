"""Benchmark of the GPU ray caster (not a test): milliseconds per frame.

    .venv/bin/python bench/render.py [--big] [--frames 7] [--sizes 512 1024 1920x1080] [--passes]

For TetraQuads of about 10k, 100k (and with --big 1M) tets (a sphere quadric on a
jittered Kuhn grid) and a bunny-like surface (plane quadrics fitted to the Stanford
bunny's nearest surface points on a tet grid; skipped when ../shared/data is absent),
times the shared draw function offscreen at each size (N for N², or WxH such as
1920x1080 for a GPU run at full HD) against drawing a triangle mesh of
the same surface (its extracted zero set, core.extract) with Blender's builtin
SMOOTH_COLOR shader, in the same process.  Variants go through the draw's explicit
options (shaders/draw.DrawOptions): ``--floor`` times the frame with its math taken out,
a lower bound of its frame (:func:`floor_options`); ``--bounds`` the frame without its
root pass, the budget of any root test (:func:`no_root_options`), and with a free root
test (:func:`free_root_options`); ``--passes`` each pass; ``--inside F`` a camera flown
into the object's box.  Frames of the variants are taken in turns; each time is the
median over the frames and each ratio the median of the per-round ratios to the mesh.
A frame is clear + draw + a one-pixel read back (which waits for the GPU).  Prints a
table with the ratio and the GPU bytes per tetrahedron (over all tets; only tets that
may hold the surface are uploaded).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"



def sphere_case(n: int):
    from tetraquads.core import quadric as q
    from tetraquads.core.tetraquad import constant_tetraquad

    return constant_tetraquad(q.sphere((0.03, -0.02, 0.01), 0.7), n=n, jitter=0.2)


def bunny_case(n: int):
    """Plane quadrics through the nearest scan point (with its normal) at every vertex
    of a tet grid around the bunny: a piecewise-blended signed-distance TetraQuad."""
    import trimesh
    from scipy.spatial import cKDTree

    from tetraquads.core import quadric as q
    from tetraquads.core.io import load_geometry
    from tetraquads.core.tetraquad import TetraQuad, tet_grid

    g = load_geometry(DATA / "stanford-bunny.obj")
    mesh = trimesh.Trimesh(g.vertices, g.faces, process=False)
    pts, face = trimesh.sample.sample_surface(mesh, 200_000, seed=1)
    nrm = mesh.face_normals[face]
    lo, hi = mesh.bounds
    pad = 0.06 * (hi - lo).max()
    v, t = tet_grid(lo - pad, hi + pad, n, jitter=0.15)
    _, k = cKDTree(pts).query(v)
    Q = np.zeros((len(v), 4, 4))
    Q[:, :3, 3] = Q[:, 3, :3] = 0.5 * nrm[k]
    Q[:, 3, 3] = -(nrm[k] * pts[k]).sum(1)
    return TetraQuad.from_arrays(v, t, Q)


def triangle_batch(tq, keep):
    import gpu
    from gpu_extras.batch import batch_for_shader

    from tetraquads.core.extract import extract_zero_set

    # uniform marching tetrahedra, one level (no adaptive refinement): the baseline mesh
    verts, faces = extract_zero_set(tq, subdivisions=1, tets=keep, tolerance=0.0)
    shader = gpu.shader.from_builtin("SMOOTH_COLOR")
    vn = np.zeros_like(verts)
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    for c in range(3):
        np.add.at(vn, faces[:, c], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)
    col = np.concatenate([0.5 + 0.5 * vn, np.ones((len(vn), 1))], axis=1).astype(np.float32)
    batch = batch_for_shader(shader, "TRIS", {"pos": verts.astype(np.float32), "color": col}, indices=faces.astype(np.int32))
    return shader, batch, len(faces)


#: Stand-in bodies for the fragment stages (see :func:`stand_in_options`): the root
#: pass writes the id of every fragment it shades (no chord, no root test, no discard, so
#: the first layer of faces wins the depth test and hides the rest); the resolve only
#: reads that id.  Both still read every input, so nothing is compiled away before them.
TRIVIAL_ROOT = ("tetra_root_frag.glsl",
                "  frag_color = vec4(float(v_tet) + 1e-9 * (v_lambda.x + v_lambda_eye.x + v_s0.x + v_s1.x"
                " + v_s2.x + v_s3.x + v_s4.x), 0.0, 0.0, 1.0);\n")
TRIVIAL_RESOLVE = ("tetra_frag.glsl",
                   "  float m = texelFetch(ids, ivec2(gl_FragCoord.xy), 0).r;\n"
                   "  frag_color = vec4(params.color.rgb + 1e-9 * (m + mvp[0][0]), 0.5);\n")


def stand_in_options(root: tuple[str, str] | None = None, resolve: tuple[str, str] | None = None):
    """DrawOptions with the ``main`` of the root and/or resolve fragment stages replaced by
    the given bodies (``TRIVIAL_*``), built with the product's resources
    (program.make_root_shader, program.make_resolve_shader); vertex stages, passes,
    targets and the composite are the real ones."""
    from tetraquads.shaders import program
    from tetraquads.shaders.draw import DrawOptions

    def stand_in(name: str, body: str) -> str:
        source = program.sources(*program.FRAGMENT_LIBRARY, name)
        return source[: source.index("void main()")] + "void main()\n{\n" + body + "}\n"

    return DrawOptions(
        root_shader=program.make_root_shader(stand_in(*root)) if root else None,
        resolve_shader=program.make_resolve_shader(stand_in(*resolve), "PHONG", "GRADIENT") if resolve else None,
    )


def floor_options():
    """The frame with its math taken out (trivial root and resolve stages), a lower bound
    of its frame on this rasteriser (``--floor``)."""
    return stand_in_options(TRIVIAL_ROOT, TRIVIAL_RESOLVE)


def free_root_options():
    """The frame with a root test that costs nothing but its inputs (trivial root stage,
    real resolve): what the frame would take if the chord test were free (``--bounds``).
    The first layer of faces then wins, so the image loses the pixels whose first tet
    holds no root on their ray; the resolve still solves every pixel."""
    return stand_in_options(TRIVIAL_ROOT)


def no_root_options():
    """The frame without its root pass: the resolve and the composite read the ids the
    frame drawn just before left (the real frame of the same round, same view and
    size), so the frame is everything but the root test: the budget any root test has
    to fit in (``--bounds``)."""
    from tetraquads.shaders.draw import DrawOptions

    return DrawOptions(root_pass=False)


def parse_size(text: str) -> tuple[int, int]:
    """'512' → (512, 512); '1920x1080' → (1920, 1080)."""
    w, _, h = str(text).lower().partition("x")
    return int(w), int(h or w)


def size_label(size: tuple[int, int]) -> str:
    return f"{size[0]}²" if size[0] == size[1] else f"{size[0]}×{size[1]}"


def time_interleaved(fb, size, frames, draws, before_round=None):
    """Per-frame milliseconds of each of ``draws``, frames taken in turns (round r runs
    draws[0], draws[1], … once each, after ``before_round(r)`` when given), so slow
    spells of a noisy machine hit all of them alike; two warm-up rounds dropped.
    Returns one list per draw."""
    import gpu

    out = [[] for _ in draws]
    for i in range(frames + 2):
        if before_round is not None:
            before_round(i)
        for k, draw_once in enumerate(draws):
            t0 = time.perf_counter()
            with fb.bind():
                gpu.state.viewport_set(0, 0, *size)
                fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
                draw_once()
                fb.read_color(0, 0, 1, 1, 4, 0, "FLOAT")
            if i >= 2:  # warm-up rounds dropped
                out[k].append(1000.0 * (time.perf_counter() - t0))
    return out


def orbit_view(V, centre, degrees: float):
    """The view ``V`` turned by ``degrees`` around the vertical axis of its eye space
    through ``centre`` (an orbit around the object)."""
    a = np.radians(degrees)
    R = np.eye(4)
    R[[0, 0, 2, 2], [0, 2, 0, 2]] = np.cos(a), np.sin(a), -np.sin(a), np.cos(a)
    c = (V @ np.append(centre, 1.0))[:3]
    T, Ti = np.eye(4), np.eye(4)
    T[:3, 3], Ti[:3, 3] = c, -c
    return T @ R @ Ti @ V


def ratio_median(a, b):
    """Median of the per-round ratios a[r] / b[r]."""
    return statistics.median(x / y for x, y in zip(a, b))


def pass_times(fb, size, frames, draw_once):
    """Milliseconds of each pass (medians over frames): ``draw_once(options)`` draws with
    DrawOptions whose ``on_pass`` drains the GPU (one-pixel read back) at every pass
    boundary, so the passes do not overlap; ``rest`` = frame time minus the passes
    (clears, Python, read back)."""
    import gpu

    from tetraquads.shaders.draw import DrawOptions

    def sync():
        gpu.state.active_framebuffer_get().read_color(0, 0, 1, 1, 4, 0, "FLOAT")

    acc: dict[str, list[float]] = {}
    mark: list = [None, 0.0]  # the pass running and when it started

    def on_pass(name):
        sync()
        now = time.perf_counter()
        if mark[0] is not None:
            acc.setdefault(mark[0], []).append(1000.0 * (now - mark[1]))
        mark[:] = [None if name == "end" else name, now]

    options = DrawOptions(on_pass=on_pass)
    for i in range(frames + 2):
        t0 = time.perf_counter()
        with fb.bind():
            gpu.state.viewport_set(0, 0, *size)
            fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
            draw_once(options)
            sync()
        acc.setdefault("frame", []).append(1000.0 * (time.perf_counter() - t0))
    med = {k: statistics.median(v[2:]) for k, v in acc.items()}
    med["rest"] = med["frame"] - sum(v for k, v in med.items() if k != "frame")
    return med


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--big", action="store_true", help="include the ~1M-tet case (slow on llvmpipe)")
    ap.add_argument("--frames", type=int, default=7)
    ap.add_argument("--sizes", type=parse_size, nargs="+", default=[(512, 512), (1024, 1024)],
                    help="image sizes: N (square) or WxH, e.g. 1920x1080")
    ap.add_argument("--no-cull", action="store_true", help="also time uploading every tet (no surface culling)")
    ap.add_argument("--passes", action="store_true",
                    help="also print the time of each pass (root, resolve, composite; GPU drained between passes)")
    ap.add_argument("--npz", nargs="*", default=[], metavar="FILE",
                    help="also time these TetraQuad .npz files (e.g. from batch.py build)")
    ap.add_argument("--orbit", type=float, default=0.0, metavar="DEG",
                    help="turn the camera by DEG degrees around the object before every round of frames"
                         " (the per-frame CPU work of a moving view: culling for the new eye, re-sorting)")
    ap.add_argument("--inside", type=float, default=None, metavar="F",
                    help="also time a camera flown into the object: moved towards the box centre to F times the framing"
                         " distance (e.g. 0.3: inside the box, the near plane crossing it), near plane at 1e-3 of the box"
                         " diagonal, against the mesh from the same view")
    ap.add_argument("--floor", action="store_true",
                    help="also time the frame without its math (trivial root and resolve shaders): a lower bound")
    ap.add_argument("--bounds", action="store_true",
                    help="also time the frame without its root pass (resolve and composite over the real frame's ids: the"
                         " budget of any root test) and with a root test that costs nothing (trivial root shader, real"
                         " resolve)")
    args = ap.parse_args(argv)

    import bpy  # noqa: F401

    import gpu

    from tetraquads.core import camera
    from tetraquads.core.bernstein import may_contain_surface
    from tetraquads.shaders import draw as D
    from tetraquads.shaders.gpu_data import upload
    from tetraquads.shaders.offscreen import OffscreenTarget
    from tetraquads.shaders.views import TetView, ViewState
    from tetraquads.shaders.gpu_init import ensure_gpu

    ensure_gpu()
    # (column label, DrawOptions) of the variants timed with the real frame and the mesh;
    # the frame without its root pass right after the real one, whose ids it reads
    extras = [("no-root ms", no_root_options())] if args.bounds else []
    if args.floor:
        extras.append(("floor ms", floor_options()))
    if args.bounds:
        extras.append(("free-root", free_root_options()))
    print(f"# {gpu.platform.backend_type_get()} {gpu.platform.renderer_get()} {gpu.platform.version_get()}")
    cases = [("sphere 10k", lambda: sphere_case(12)), ("sphere 100k", lambda: sphere_case(26))]
    if args.big:
        cases.append(("sphere 1M", lambda: sphere_case(55)))
    if (DATA / "stanford-bunny.obj").exists():
        cases.append(("bunny-like", lambda: bunny_case(40)))
    else:
        print(f"# bunny skipped: {DATA / 'stanford-bunny.obj'} not found")

    for path in args.npz:
        def load(path=path):
            from tetraquads.core.io import load_npz

            return load_npz(path).tetraquad

        cases.append((Path(path).stem, load))

    header = f"{'case':<14}{'tets':>9}{'drawn':>8}{'tris':>8}{'B/tet':>7}{'upload ms':>10}"
    for s in args.sizes:
        w = 13 if s[0] == s[1] else 17
        header += f"{f'TQ {size_label(s)} ms':>{w}}{f'mesh {size_label(s)} ms':>{w + 1}}{'ratio':>7}"
        header += "".join(f"{extra:>11}{'ratio':>7}" for extra, _ in extras)
        if args.inside is not None:
            header += f"{'in-box ms':>11}{'mesh':>7}{'ratio':>7}"
    print(header)
    for label, make in cases:
        tq = make()
        variants = [(label, True)] + ([(label + " nocull", False)] if args.no_cull else [])
        for name, cull in variants:
            t0 = time.perf_counter()
            data = upload(tq, cull=cull)
            up_ms = 1000 * (time.perf_counter() - t0)
            keep = may_contain_surface(tq.vertices, tq.tets, tq.quadrics)
            shader, tri_batch, n_tris = triangle_batch(tq, keep)
            settings = D.DisplaySettings()
            # GPU bytes: the upload and one view's draw order (shaders/views.py)
            per_tet = (data.nbytes + TetView(data).nbytes) / max(tq.n_tets, 1)
            row = f"{name:<14}{tq.n_tets:>9}{data.n_drawn:>8}{n_tris:>8}{per_tet:>7.1f}{up_ms:>10.0f}"
            for size in args.sizes:
                target = OffscreenTarget(*size)
                V0, P = camera.frame_bounds(*tq.bounds(), size[0] / size[1], margin=0.75)
                view, proj = [V0], [P]

                def turn(r, V0=V0, centre=0.5 * np.add(*tq.bounds())):
                    view[0] = orbit_view(V0, centre, args.orbit * r)

                views = ViewState()  # the benchmark's one view, kept across its frames

                def draw_tq(options=D.DEFAULT_OPTIONS):
                    D.draw([(data, np.eye(4), settings)], view[0], proj[0], size, to_framebuffer_space=False,
                           views=views, options=options)

                def draw_mesh():
                    from mathutils import Matrix

                    gpu.state.depth_test_set("LESS_EQUAL")
                    gpu.state.depth_mask_set(True)
                    with gpu.matrix.push_pop(), gpu.matrix.push_pop_projection():
                        gpu.matrix.load_matrix(Matrix(view[0].tolist()))
                        gpu.matrix.load_projection_matrix(Matrix(proj[0].tolist()))
                        tri_batch.draw(shader)
                    gpu.state.depth_test_set("NONE")
                    gpu.state.depth_mask_set(False)

                # the real frame first in every round (the no-root frame, next, reads its ids)
                draws = [draw_tq, draw_mesh] + [lambda options=options: draw_tq(options) for _, options in extras]
                times = time_interleaved(target.framebuffer, size, args.frames, draws, turn if args.orbit else None)
                ms_tq, ms_mesh = statistics.median(times[0]), statistics.median(times[1])
                w = 13 if size[0] == size[1] else 17
                row += f"{ms_tq:>{w}.1f}{ms_mesh:>{w + 1}.1f}{ratio_median(times[0], times[1]):>7.2f}"
                for extra in times[2:]:
                    row += f"{statistics.median(extra):>11.1f}{ratio_median(extra, times[1]):>7.2f}"
                if args.inside is not None:
                    lo, hi = tq.bounds()
                    centre = 0.5 * (lo + hi)
                    diagonal = float(np.linalg.norm(hi - lo))
                    eye = centre + args.inside * (np.linalg.inv(V0)[:3, 3] - centre)
                    view[0] = camera.look_at(eye, centre)
                    proj[0] = camera.perspective(np.radians(40.0), size[0] / size[1], 1e-3 * diagonal, 10.0 * diagonal)
                    t_in, t_mesh = time_interleaved(target.framebuffer, size, args.frames, [draw_tq, draw_mesh])
                    row += f"{statistics.median(t_in):>11.1f}{statistics.median(t_mesh):>7.1f}{ratio_median(t_in, t_mesh):>7.2f}"
            print(row, flush=True)
            if args.passes:
                for size in args.sizes:
                    target = OffscreenTarget(*size)
                    V, P = camera.frame_bounds(*tq.bounds(), size[0] / size[1], margin=0.75)
                    views = ViewState()
                    med = pass_times(target.framebuffer, size, args.frames,
                                     lambda options: D.draw([(data, np.eye(4), settings)], V, P, size,
                                                            to_framebuffer_space=False, views=views, options=options))
                    print(f"#   {name} {size_label(size)} passes ms: " + "  ".join(f"{k} {v:.1f}" for k, v in med.items()), flush=True)
            data.free()


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main(sys.argv[1:])
