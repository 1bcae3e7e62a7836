"""Command line for TetraQuads: build, render, inspect, demo.

    python batch.py build INPUT --tetraquad OUT.npz [--mesh OUT.ply [--subdivisions N] [--crop]]
                          [--blend OUT.blend] [--image OUT.png] [--samples N] [--resolution F]
                          [--method local|global] [--seed N] [--max-tets N] [--max-memory GIB]
                          [--up z|y]
    python batch.py render INPUT.npz|INPUT.blend --image OUT.png [--depth OUT.npz]
                           [--resolution W H] [--camera CAMERA.npz] [--up z|y]
    python batch.py info FILE.npz
    python batch.py demo OUTDIR

The same commands run inside Blender: ``blender -b -P batch.py -- build ...`` (the
arguments after ``--``).  ``bpy`` is imported only by the commands that need it
(``render``, ``demo``, ``build --blend/--image``).

Exit status: 0 on success; 2 with one line on stderr for bad input (missing or
unreadable file, a file that is not a mesh, NaN coordinates, a flat mesh, more
tetrahedra or memory than the budget, a full disk...), in which case no output file is
left behind; 130 after Ctrl-C and 143 after SIGTERM, also with nothing left behind.
Outputs are written under temporary names beside their destination, read back, and
moved into place together; a killed run's partial files are removed by the next run
writing the same output.  Progress of the long stages is printed on stderr; results
on stdout.

Camera files (``--camera``) hold ``view_matrix`` and ``projection_matrix`` (4×4, column
vectors, OpenGL clip space, window depth = 0.5·ndc_z + 0.5).  Depth files (``--depth``)
hold ``depth`` (H×W float32 window depth, 1.0 where there is no surface, row 0 = top of
the image) and the ``view_matrix`` / ``projection_matrix`` used.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib.util
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
PACKAGE = "tetraquads"

EXIT_OK = 0
EXIT_BAD_INPUT = 2
DEFAULT_RESOLUTION = (800, 600)
#: the demo's embedded shape and its (fast) build parameters
DEMO_SHAPE = dict(major_radius=1.0, minor_radius=0.42, major_sections=96, minor_sections=48)
DEMO_SAMPLES = 20_000
DEMO_RESOLUTION = 0.06


def load_package():
    """The package ``tetraquads`` of this folder: imported by name where the environment
    provides it (``scripts/setup.sh`` links the checkout into its venv), else, as when
    Blender runs this script itself (``blender -b -P batch.py``), loaded from this folder
    by path under that name: the one place that turns the folder into the package."""
    if PACKAGE in sys.modules:
        return sys.modules[PACKAGE]
    found = importlib.util.find_spec(PACKAGE)
    if found is not None and found.origin and Path(found.origin).resolve() == ROOT / "__init__.py":
        return importlib.import_module(PACKAGE)
    spec = importlib.util.spec_from_file_location(PACKAGE, ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[PACKAGE] = module
    spec.loader.exec_module(module)
    return module


# ---------------------------------------------------------------------------------------
# errors, progress, outputs


class BadInput(Exception):
    """A user error found by the command line itself (reported in one line, exit 2)."""


def _user_errors() -> tuple[type[BaseException], ...]:
    from tetraquads.core.errors import TetraQuadError

    return (BadInput, TetraQuadError)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that staged outputs are discarded."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def _outputs(*inputs):
    """Staged outputs of one command (``core.outputs``); ``inputs`` may not be overwritten."""
    from tetraquads.core.outputs import StagedOutputs

    return StagedOutputs(inputs)


def _say(message: str) -> None:
    print(f"[tetraquads] {message}", file=sys.stderr, flush=True)


class StderrProgress:
    """``progress(stage, fraction)`` callback of the core: one line per stage change or
    per 10 % step, on stderr."""

    def __init__(self) -> None:
        self._last: tuple[str, int] | None = None
        self._t0 = time.perf_counter()

    def __call__(self, stage: str, fraction: float = 0.0) -> None:
        key = (str(stage), int(max(0.0, min(1.0, float(fraction))) * 10))
        if key != self._last:
            self._last = key
            _say(f"{time.perf_counter() - self._t0:7.1f} s  {key[1] * 10:3d} %  {stage}")


# ---------------------------------------------------------------------------------------
# Blender access (lazy)


def _signals_held(function):
    """Run ``function`` with SIGINT/SIGTERM held back until it returns: Blender's C code
    cannot be unwound by an exception raised in the middle of it (``import bpy`` cut
    short that way crashes the process at exit, past any clean-up), so an interrupt
    waits for the Blender call and then unwinds in Python."""

    @functools.wraps(function)
    def run_held(*args, **kwargs):
        from tetraquads.core.signals import held

        with held():
            return function(*args, **kwargs)

    return run_held


def _finishing():
    """SIGINT/SIGTERM dropped for a block that runs once the outcome is decided: from the
    commit of a command's outputs to its return (a signal then comes too late to undo
    anything, so the command completes with exit status 0: an interrupted command writes
    nothing, one that exits 0 wrote every output), and the clean-up on the way out."""
    from tetraquads.core.signals import held

    return held(deliver=False)


_registered_here = False


@_signals_held
def _blender():
    """Import bpy and register the add-on (once); return (bpy, package)."""
    global _registered_here
    import bpy

    pkg = load_package()
    if not hasattr(bpy.types, "TETRAQUAD_OT_build"):
        pkg.register()
        _registered_here = True
    return bpy, pkg


def _release_blender() -> None:
    """Unregister the add-on if this script registered it.  Blender frees the Python
    classes still registered with its space types in static destructors at process
    exit, after Python is finalised, which crashes (bpy 4.2, Blender 5.2).  The exit
    status is decided by then, so SIGINT/SIGTERM are dropped while Blender's C code
    unregisters (an exception cannot unwind it)."""
    global _registered_here
    if _registered_here:
        _registered_here = False
        with _finishing():
            load_package().unregister()


@_signals_held
def _empty_scene():
    bpy, _pkg = _blender()
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy


@contextlib.contextmanager
def _quiet(fd: int):
    """Silence a C-level stream (Blender's "Info: Saved ..." lines on stdout, the
    harmless EGL lines Mesa prints on stderr while the GPU starts)."""
    stream = sys.stdout if fd == 1 else sys.stderr
    stream.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), fd)
        yield
    finally:
        stream.flush()
        os.dup2(saved, fd)
        os.close(saved)


@_signals_held
def _ensure_gpu() -> None:
    from tetraquads.shaders.gpu_init import ensure_gpu

    try:
        with _quiet(2):
            ensure_gpu()
    except RuntimeError as exc:
        raise RuntimeError(f"cannot render: {exc}") from None


# ---------------------------------------------------------------------------------------
# build


def _build_params(args: argparse.Namespace):
    from tetraquads.core.params import BuildParams

    values = {
        "samples": args.samples,
        "resolution": args.resolution,
        "method": args.method,
        "seed": args.seed,
        "max_tets": args.max_tets,
        "max_memory": args.max_memory,
    }
    params = BuildParams.from_dict({k: v for k, v in values.items() if v is not None})
    params.validate()  # one-line BuildError on a value out of range, before reading INPUT
    return params


def _run_build(vertices, faces, normals, params, label: str):
    """Build from a mesh (faces given) or a point cloud; returns the core's BuildResult."""
    from tetraquads.core import build as core_build

    progress = StderrProgress()
    _say(f"building TetraQuads from {label}")
    if faces is not None and len(faces):
        return core_build.build_from_mesh(vertices, faces, params, progress=progress)
    return core_build.build_from_points(vertices, normals, params, progress=progress)


def _write_mesh(path: Path, tq, file_type: str, subdivisions: int | None = None, crop_samples=None) -> None:
    """The zero set C = 0 of ``tq`` as a triangle mesh file: core.extract's adaptive
    extraction (``subdivisions`` = its marching level, default the core's), cut down to
    the parts near ``crop_samples`` when given (core.extract.crop_zero_set), written
    by core.io.write_mesh (float64 positions in PLY, OBJ and OFF)."""
    from tetraquads.core import extract
    from tetraquads.core.io import write_mesh

    n = extract.DEFAULT_SUBDIVISIONS if subdivisions is None else int(subdivisions)
    verts, faces = extract.extract_zero_set(tq, subdivisions=n)
    if len(faces) == 0:
        raise BadInput("the fitted TetraQuad has no zero set to export (C = 0 nowhere in the band)")
    if crop_samples is not None:
        verts, faces = extract.crop_zero_set(tq, verts, faces, crop_samples)
        if len(faces) == 0:
            raise BadInput("--crop removed the whole zero set (no part of it lies near the samples)")
    write_mesh(path, verts, faces, file_type)


@_signals_held
def _save_blend(path: Path, tq, name: str) -> None:
    """Save a .blend holding ``tq`` as object ``name`` and read it back: Blender reports
    success even when the disk filled up mid-write (OSError then, as for any writer)."""
    from tetraquads.core.outputs import check_written, writer_failure

    bpy = _empty_scene()
    from tetraquads import storage

    obj = storage.create_tetraquad_object(bpy.context.scene.collection, tq, name)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    try:
        with _quiet(1):
            bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False, copy=True, compress=True)
    except RuntimeError as exc:
        raise writer_failure(path, f"Blender could not save it ({' '.join(str(exc).split())})") from None
    check_written(path, _blend_problem(bpy, path, obj.name))


def _blend_problem(bpy, path: Path, name: str) -> str | None:
    """Why the .blend at ``path`` does not read back with object ``name`` (None if it does)."""
    try:
        with bpy.data.libraries.load(str(path), link=False) as (source, _target):
            names = list(source.objects)
    except (OSError, RuntimeError, ValueError) as exc:
        return f"the saved .blend does not read back ({' '.join(str(exc).split())})"
    if name not in names:
        return f"the saved .blend does not hold the object {name}"
    return None


#: world → "Z up" rotation of a Y-up input ((x, y, z) ↦ (x, −z, y))
Y_UP_TO_Z_UP = ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -1.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def auto_framing(lower, upper, aspect: float, up: str = "z"):
    """(view, projection) framing the box [lower, upper] with ``core.camera.frame_bounds``;
    with ``up='y'`` the box is framed as if rotated to Z up (for Y-up files such as most
    OBJ and glTF), i.e. view = frame_bounds(R·box) · R."""
    import numpy as np

    from tetraquads.core.camera import frame_bounds

    if up == "z":
        return frame_bounds(lower, upper, aspect=aspect)
    R = np.array(Y_UP_TO_Z_UP)
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    rotated = corners @ R[:3, :3].T
    view, projection = frame_bounds(rotated.min(axis=0), rotated.max(axis=0), aspect=aspect)
    return view @ R, projection


@_signals_held
def _render_tetraquad_png(path: Path, tq, width: int, height: int, camera=None, up: str = "z"):
    """Render ``tq`` (auto-framed unless ``camera`` = (view, projection)) to ``path``;
    return (rgba, depth, view, projection)."""
    _blender()
    _ensure_gpu()
    from tetraquads.shaders import offscreen

    if camera is None:
        view, projection = auto_framing(*tq.bounds(), width / height, up)
    else:
        view, projection = camera
    rgba, depth = offscreen.render_tetraquad(tq, view, projection, width, height)
    offscreen.write_png(path, rgba)
    return rgba, depth, view, projection


def _write_tetraquad(path: Path, result) -> None:
    from tetraquads.core.io import npz_arrays, write_npz

    write_npz(path, npz_arrays(result.tetraquad, result.samples, result.normals))


def cmd_build(args: argparse.Namespace) -> int:
    from tetraquads.core.io import float32_problem, load_geometry

    with _outputs(args.input) as outputs:
        npz_path = outputs.stage(args.tetraquad, (".npz",), "TetraQuad")
        mesh_path = outputs.stage(args.mesh, (".ply", ".obj", ".stl", ".off", ".glb"), "mesh") if args.mesh else None
        blend_path = outputs.stage(args.blend, (".blend",), "blend") if args.blend else None
        image_path = outputs.stage(args.image, (".png",), "image") if args.image else None
        if (args.crop or args.subdivisions is not None) and mesh_path is None:
            raise BadInput("--crop and --subdivisions shape the --mesh output; give --mesh OUT.ply too")
        params = _build_params(args)
        geometry = load_geometry(args.input)
        problem = float32_problem(geometry.vertices, Path(args.mesh).name, Path(args.mesh).suffix) if args.mesh else None
        if problem:  # before the build: its surface lies where the input does
            raise BadInput(problem)
        result = _run_build(geometry.vertices, geometry.faces, geometry.normals, params, Path(args.input).name)
        tq = result.tetraquad
        _say("writing outputs")
        with outputs.writing(npz_path):
            _write_tetraquad(npz_path, result)
        if mesh_path is not None:
            with outputs.writing(mesh_path):
                _write_mesh(mesh_path, tq, Path(args.mesh).suffix.lower().lstrip("."), args.subdivisions,
                            result.samples if args.crop else None)
        if blend_path is not None:
            with outputs.writing(blend_path):
                _save_blend(blend_path, tq, f"{Path(args.input).stem}_TetraQuad")
        if image_path is not None:
            with outputs.writing(image_path):
                _render_tetraquad_png(image_path, tq, *DEFAULT_RESOLUTION, up=args.up)
        with _finishing():
            written = outputs.commit()
            print(f"built {result.summary}")
            for warning in result.warnings:
                _say(f"warning: {warning}")
            for path in written:
                print(f"wrote {path}")
            return EXIT_OK


# ---------------------------------------------------------------------------------------
# render


@_signals_held
def _blend_tetraquads(path: Path):
    """Open a .blend; return its visible TetraQuad objects (raises BadInput if none)."""
    bpy, _pkg = _blender()
    from tetraquads import storage

    if not path.is_file():
        raise BadInput(f"{path.name}: file not found")
    try:
        with _quiet(1):
            bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False, use_scripts=False)
    except RuntimeError as exc:
        raise BadInput(f"{path.name}: not a readable .blend file ({str(exc).strip().splitlines()[-1]})") from None
    objects = [o for o in bpy.context.scene.objects if storage.is_tetraquad(o) and o.visible_get()]
    if not objects:
        raise BadInput(f"{path.name}: contains no visible TetraQuad object")
    return objects


@_signals_held
def _render_blend_png(path: Path, objects, width: int, height: int, camera=None, up: str = "z"):
    """Render the TetraQuad objects of an opened .blend to ``path``; (depth, view, projection)."""
    _ensure_gpu()
    from tetraquads.shaders import offscreen

    if camera is None:
        view, projection = auto_framing(*offscreen.world_bounds(objects), width / height, up)
    else:
        view, projection = camera
    rgba, depth = offscreen.render_objects(objects, view, projection, width, height)
    offscreen.write_png(path, rgba)
    return depth, view, projection


def cmd_render(args: argparse.Namespace) -> int:
    import numpy as np

    from tetraquads.core.camera import load_camera

    width, height = args.resolution
    if not (1 <= width <= 16384 and 1 <= height <= 16384):
        raise BadInput(f"--resolution must be between 1 and 16384 pixels, got {width} {height}")
    source = Path(args.input)
    suffix = source.suffix.lower()
    if suffix not in (".npz", ".blend"):
        raise BadInput(f"{source.name}: render reads a TetraQuad .npz or a .blend file")
    with _outputs(args.input, args.camera) as outputs:
        image_path = outputs.stage(args.image, (".png",), "image")
        depth_path = outputs.stage(args.depth, (".npz",), "depth") if args.depth else None
        camera = load_camera(args.camera) if args.camera else None
        if suffix == ".npz":
            from tetraquads.core.io import load_npz

            tq = load_npz(source).tetraquad
            _say(f"rendering {tq.n_tets} tets at {width}x{height}")
            with outputs.writing(image_path):
                _rgba, depth, view, projection = _render_tetraquad_png(image_path, tq, width, height, camera, args.up)
        else:
            objects = _blend_tetraquads(source)
            _say(f"rendering {len(objects)} TetraQuad object(s) at {width}x{height}")
            with outputs.writing(image_path):
                depth, view, projection = _render_blend_png(image_path, objects, width, height, camera, args.up)
        if depth_path is not None:
            from tetraquads.core.io import write_npz

            with outputs.writing(depth_path):
                write_npz(depth_path, {
                    "depth": np.ascontiguousarray(depth, dtype=np.float32),
                    "view_matrix": np.asarray(view, dtype=np.float64),
                    "projection_matrix": np.asarray(projection, dtype=np.float64),
                })
        with _finishing():
            written = outputs.commit()
            covered = int((np.asarray(depth) < 1.0).sum())
            print(f"rendered {width}x{height}, {covered} pixels on the surface")
            for path in written:
                print(f"wrote {path}")
            return EXIT_OK


# ---------------------------------------------------------------------------------------
# info


def _shortest(x: float) -> str:
    """The shortest decimal that reads back as the same float64 (Python's repr), without
    a trailing ".0": positions 1e12 from the origin keep their last digits."""
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


def tetraquad_statistics(contents) -> list[tuple[str, str]]:
    """(label, value) lines describing a loaded TetraQuad file."""
    import json

    import numpy as np

    from tetraquads.core import quadric as _q

    tq = contents.tetraquad
    lo, hi = tq.bounds()
    vol = tq.volumes() if callable(getattr(tq, "volumes", None)) else None
    c_vertex = _q.evaluate(tq.quadrics, tq.vertices)  # C at each vertex (its own quadric, local frame)
    fmt = lambda a: "[" + ", ".join(_shortest(x) for x in np.asarray(a, dtype=float)) + "]"  # noqa: E731
    rows = [
        ("vertices", str(tq.n_vertices)),
        ("tets", str(tq.n_tets)),
        ("origin", fmt(tq.origin) + ("" if tq.has_origin else " (none: vertices and quadrics in the file's coordinates)")),
        ("bounds min", fmt(lo)),
        ("bounds max", fmt(hi)),
        ("bounding-box diagonal", f"{float(np.linalg.norm(hi - lo)):.6g}"),
    ]
    if vol is not None:
        rows.append(("tet volume", f"total {float(vol.sum()):.6g}, min {float(vol.min()):.3g}, max {float(vol.max()):.3g}"))
    rows.append(("field at vertices", f"min {float(c_vertex.min()):.6g}, max {float(c_vertex.max()):.6g}"))
    inside = int((c_vertex < 0).sum())
    rows.append(("vertices inside (C < 0)", f"{inside} of {tq.n_vertices}"))
    if contents.samples is not None:
        c = np.abs(tq.field(contents.samples))
        diag = max(float(np.linalg.norm(hi - lo)), 1e-300)
        rows.append(("samples", str(len(contents.samples))))
        rows.append(("|C| at samples", f"mean {float(c.mean()):.3g}, max {float(c.max()):.3g} (diagonal {diag:.3g})"))
    if contents.normals is not None:
        rows.append(("normals", str(len(contents.normals))))
    for key, value in sorted(tq.metadata.items()):
        text = value if isinstance(value, str) else json.dumps(value, sort_keys=True, default=str)
        rows.append((f"metadata.{key}", text if len(text) <= 200 else text[:197] + "..."))
    return rows


def cmd_info(args: argparse.Namespace) -> int:
    from tetraquads.core.io import load_npz

    path = Path(args.file)
    if path.suffix.lower() != ".npz":
        raise BadInput(f"{path.name}: info reads a TetraQuad .npz file")
    contents = load_npz(path)
    rows = tetraquad_statistics(contents)
    width = max(len(label) for label, _ in rows)
    print(f"{path}")
    for label, value in rows:
        print(f"  {label.ljust(width)}  {value}")
    return EXIT_OK


# ---------------------------------------------------------------------------------------
# demo


def demo_shape():
    """The demo's embedded input: a torus (genus one, curved everywhere), as (V, F)."""
    import numpy as np
    import trimesh

    mesh = trimesh.creation.torus(**DEMO_SHAPE)
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def _demo_outputs(outdir: Path) -> int:
    """Build the demo torus and write its four files into ``outdir``."""
    from tetraquads.core.params import BuildParams

    with _outputs() as outputs:
        paths = {
            "npz": outputs.stage(outdir / "demo.npz", (".npz",), "TetraQuad"),
            "blend": outputs.stage(outdir / "demo.blend", (".blend",), "blend"),
            "png": outputs.stage(outdir / "demo.png", (".png",), "image"),
            "ply": outputs.stage(outdir / "demo_mesh.ply", (".ply",), "mesh"),
        }
        vertices, faces = demo_shape()
        params = BuildParams.from_dict(dict(samples=DEMO_SAMPLES, resolution=DEMO_RESOLUTION, seed=0))
        result = _run_build(vertices, faces, None, params, "the demo torus")
        tq = result.tetraquad
        _say("writing outputs")
        with outputs.writing(paths["npz"]):
            _write_tetraquad(paths["npz"], result)
        with outputs.writing(paths["ply"]):
            _write_mesh(paths["ply"], tq, "ply")
        with outputs.writing(paths["blend"]):
            _save_blend(paths["blend"], tq, "Demo_TetraQuad")
        with outputs.writing(paths["png"]):
            _render_tetraquad_png(paths["png"], tq, *DEFAULT_RESOLUTION)
        with _finishing():
            written = outputs.commit()
            print(f"demo: built {result.summary}")
            for path in written:
                print(f"wrote {path}")
            return EXIT_OK


def cmd_demo(args: argparse.Namespace) -> int:
    outdir = Path(args.outdir).expanduser().absolute()
    if outdir.exists() and not outdir.is_dir():
        raise BadInput(f"{outdir} exists and is not a folder")
    created = not outdir.exists()
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"cannot create the folder {outdir}: {exc.strerror or exc}") from None
    try:
        return _demo_outputs(outdir)
    except BaseException:
        if created:  # leave no empty folder behind either
            with contextlib.suppress(OSError):
                outdir.rmdir()
        raise


# ---------------------------------------------------------------------------------------
# argument parsing


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors in one line (exit 2)."""

    def error(self, message: str) -> None:  # noqa: D401
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


#: largest --subdivisions (the core accepts up to 16; n³ sub-tets per tet)
MAX_MESH_SUBDIVISIONS = 8


def _subdivisions(text: str) -> int:
    value = _positive_int(text)
    if value > MAX_MESH_SUBDIVISIONS:
        raise argparse.ArgumentTypeError(f"expected at most {MAX_MESH_SUBDIVISIONS}, got {value}")
    return value


def _extract_default() -> int:
    load_package()
    from tetraquads.core.extract import DEFAULT_SUBDIVISIONS

    return DEFAULT_SUBDIVISIONS


def _size_gib(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a size in GiB, got {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive size in GiB, got {text}")
    return value


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text}")
    return value


def _build_defaults() -> dict:
    """Default build parameters of the core (for --help)."""
    load_package()
    from tetraquads.core.params import BuildParams

    return BuildParams().as_dict()


def build_parser() -> argparse.ArgumentParser:
    defaults = _build_defaults()
    parser = _Parser(
        prog="batch.py",
        description="TetraQuads from the command line (python batch.py ... or blender -b -P batch.py -- ...).",
        epilog="Exit status: 0 on success, 2 with a one-line message on bad input (no output is left behind).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    b = sub.add_parser(
        "build",
        help="fit TetraQuads to a mesh or point cloud",
        description="Fit TetraQuads to INPUT; every output is in INPUT's coordinates.",
    )
    b.add_argument("input", metavar="INPUT", help="mesh (OBJ incl. UV seams, PLY, STL, OFF, GLB) or point cloud (PLY, XYZ, PTS)")
    b.add_argument("--tetraquad", metavar="OUT.npz", required=True, help="write the TetraQuad (.npz: vertices, tets, quadrics, samples, normals, metadata)")
    b.add_argument("--mesh", metavar="OUT.ply", help="also write the extracted zero set C = 0 as a triangle mesh (.ply, .obj, .stl, .off, .glb)")
    b.add_argument("--subdivisions", type=_subdivisions, metavar="N", help=f"--mesh: marching-tetrahedra level of each tetrahedron before the adaptive refinement where the surface curves (1-{MAX_MESH_SUBDIVISIONS}, default {_extract_default()})")
    b.add_argument("--crop", action="store_true", help="--mesh: drop the parts of the surface the samples do not support, far from every sample or beyond their edge (open scans keep their holes; the TetraQuad is unchanged)")
    b.add_argument("--blend", metavar="OUT.blend", help="also write a .blend holding the TetraQuad object")
    b.add_argument("--image", metavar="OUT.png", help=f"also render a screenshot, framed automatically ({DEFAULT_RESOLUTION[0]}x{DEFAULT_RESOLUTION[1]}, transparent background)")
    b.add_argument("--samples", type=_positive_int, metavar="N", help=f"number of surface samples drawn from a mesh (default {defaults['samples']})")
    b.add_argument("--resolution", type=_finite_float, metavar="F", help=f"tetrahedron edge length relative to the bounding-box diagonal, in (0, 0.5] (default {defaults['resolution']})")
    b.add_argument("--method", choices=("local", "global"), help=f"least-squares fit: fast per-vertex 'local' or sparse 'global' (default {defaults['method']})")
    b.add_argument("--seed", type=int, metavar="N", help=f"random seed of the sampling (default {defaults['seed']})")
    b.add_argument("--up", choices=("z", "y"), default="z", help="up axis of INPUT for the --image framing (default z, Blender's; most OBJ/glTF files are y)")
    b.add_argument("--max-tets", type=_positive_int, metavar="N", dest="max_tets", help=f"tetrahedron budget; the build fails rather than exceed it (default {defaults['max_tets']})")
    b.add_argument("--max-memory", type=_size_gib, metavar="GIB", dest="max_memory", help="memory budget in GiB, checked before anything large is allocated; the build fails rather than exceed it (default: half of this machine's memory)")
    b.set_defaults(func=cmd_build)

    r = sub.add_parser(
        "render",
        help="render a TetraQuad file to a PNG (and a depth image)",
        description="Render the TetraQuad(s) of INPUT by GPU ray casting, transparent background.",
    )
    r.add_argument("input", metavar="INPUT", help="a TetraQuad .npz or a .blend with TetraQuad objects")
    r.add_argument("--image", metavar="OUT.png", required=True, help="write the RGBA screenshot here")
    r.add_argument("--depth", metavar="OUT.npz", help="also write depth (HxW float32 window depth, 1.0 = no surface, row 0 = top) with view_matrix and projection_matrix")
    r.add_argument("--resolution", type=_positive_int, nargs=2, metavar=("W", "H"), default=list(DEFAULT_RESOLUTION), help=f"image size in pixels (default {DEFAULT_RESOLUTION[0]} {DEFAULT_RESOLUTION[1]})")
    r.add_argument("--camera", metavar="CAMERA.npz", help="view_matrix and projection_matrix (4x4, column vectors, OpenGL clip space); default: frame the object automatically")
    r.add_argument("--up", choices=("z", "y"), default="z", help="up axis for the automatic framing (default z, Blender's; y for Y-up data such as most OBJ/glTF)")
    r.set_defaults(func=cmd_render)

    i = sub.add_parser("info", help="print statistics of a TetraQuad .npz", description="Print vertices, tets, bounds, volume, field range, samples and metadata of FILE.")
    i.add_argument("file", metavar="FILE.npz", help="a TetraQuad .npz file")
    i.set_defaults(func=cmd_info)

    d = sub.add_parser(
        "demo",
        help="build, save and render the embedded demo shape (no input needed)",
        description="Build TetraQuads of an embedded torus and write OUTDIR/demo.npz, demo.blend, demo.png and demo_mesh.ply.",
    )
    d.add_argument("outdir", metavar="OUTDIR", help="folder for the outputs (created if missing)")
    d.set_defaults(func=cmd_demo)
    return parser


def script_arguments(argv: list[str]) -> list[str]:
    """The command's arguments: those after ``--`` inside Blender, else argv[1:]."""
    if "bpy" in sys.modules:  # blender [options] -P batch.py -- ARGS
        return argv[argv.index("--") + 1 :] if "--" in argv else []
    return argv[1:]


EXIT_INTERRUPTED = 130  # 128 + SIGINT
EXIT_TERMINATED = 143  # 128 + SIGTERM


@contextlib.contextmanager
def _interruptible():
    """SIGTERM raises Terminated in the main thread (like Ctrl-C's KeyboardInterrupt), so
    both unwind through the staged outputs, which then leave nothing behind; numpy's
    RuntimeWarnings (overflow in a hostile file's numbers...) stay off stderr, whose
    contract is progress lines and one error line."""
    import signal
    import threading
    import warnings

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main_thread else None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            yield
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def main(argv: list[str] | None = None) -> int:
    """Run one command; ``argv`` excludes the program name.  Returns the exit status."""
    load_package()
    from tetraquads.core.process import with_build_environment

    with_build_environment()  # before numpy's first import (the parser's defaults make it)
    parser = build_parser()
    args = parser.parse_args(script_arguments(sys.argv) if argv is None else argv)
    try:
        with _interruptible():
            return args.func(args)
    except _user_errors() as exc:
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"batch.py {args.command}: error: {message}", file=sys.stderr, flush=True)
        return EXIT_BAD_INPUT
    except MemoryError:
        print(
            f"batch.py {args.command}: error: out of memory (lower --samples or raise --resolution)",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as exc:
        terminated = isinstance(exc, Terminated)
        print(f"batch.py {args.command}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr, flush=True)
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED
    except ModuleNotFoundError as exc:  # a dependency missing from this Python
        print(
            f"batch.py {args.command}: error: Python module '{exc.name}' is not installed for {sys.executable} "
            "(install requirements.txt, or run inside a Blender that has the TetraQuads extension)",
            file=sys.stderr,
            flush=True,
        )
        return 1


def inside_blender_binary() -> bool:
    """True when this script runs in a Blender executable (``blender -b -P batch.py``),
    not under a Python with the bpy module (whose ``bpy.app.binary_path`` is empty)."""
    bpy = sys.modules.get("bpy")
    return bool(bpy is not None and getattr(bpy.app, "binary_path", ""))


def run_script() -> int:
    """:func:`main` with every way out turned into an exit status (argparse's SystemExit
    for ``--help`` and usage errors keeps its code, an unexpected exception prints its
    traceback and gives 1), the add-on unregistered before the script ends."""
    try:
        try:
            return main()
        finally:
            _release_blender()
    except SystemExit as exc:
        code = exc.code
        if code is None or isinstance(code, int):
            return code or 0
        print(code, file=sys.stderr)
        return 1
    except Exception:
        import traceback

        traceback.print_exc()
        return 1


def _end_process(status: int) -> None:
    """Flush the output, remove Blender's session temporary folder (what Blender's own
    exit does) and end the process with ``status`` without running static destructors."""
    sys.stdout.flush()
    sys.stderr.flush()
    bpy = sys.modules.get("bpy")
    tempdir = getattr(getattr(bpy, "app", None), "tempdir", "") if bpy is not None else ""
    if tempdir and Path(tempdir).name.startswith("blender_"):
        import shutil

        shutil.rmtree(tempdir, ignore_errors=True)
    os._exit(status)


def exit_program(status: int) -> None:
    """End the program with ``status``, the same way in every Blender.

    - Plain Python without bpy: ``sys.exit``.
    - Python with the bpy module: the process ends through :func:`_end_process`.  Some
      bpy wheels fail in their static destructors at process exit, after Python is
      finalised: 4.2 crashes once any Python property update callback was registered
      (even after unregistering), 4.5 hangs while one is still registered.
    - Inside a Blender executable (``blender -b -P batch.py``): a SystemExit from a
      ``-P`` script makes Blender finalise Python from inside the script (``Py_Exit``);
      while Python still holds gpu objects (the drawing code's cached shaders,
      textures, offscreen buffers) freeing them there crashes (Blender 4.3.2 and
      5.2.2: exit 139 with one GPUOffScreen alive, 0 when the script returns), and a
      script that fails by raising still exits 0.  So success returns from the script
      (Blender exits 0 on its own path) and a failure ends the process through
      :func:`_end_process`.

    Where this ends the process itself, SIGINT and SIGTERM are ignored from here on: the
    outcome is decided, and one arriving while Python finalises would otherwise end the
    process by that signal instead of ``status``."""
    if "bpy" not in sys.modules:
        _ignore_signals()
        sys.exit(status)
    if not inside_blender_binary() or status != 0:
        _ignore_signals()
        _end_process(status)


def _ignore_signals() -> None:
    """SIGINT and SIGTERM ignored for the rest of the process (main thread only)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        for name in ("SIGINT", "SIGTERM"):
            if hasattr(signal, name):
                signal.signal(getattr(signal, name), signal.SIG_IGN)


if __name__ == "__main__":
    exit_program(run_script())
