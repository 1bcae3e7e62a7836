"""A corpus of hostile and careless inputs, made here, tried on the command line and on
the operators.

Command line (``batch.py``, many command lines per subprocess through batch_driver.py,
a few as processes of their own): garbage in every supported extension, empty files,
truncated archives, wrong dtypes, missing keys, pickles and .blend scripts that would run
code, JSON nested
past the parser's stack, ``.npy`` headers claiming 10¹² rows, archives claiming
terabytes, NaN / infinite / 1e308 coordinates, flat and degenerate meshes, face indices
out of range, PLY files whose data disagrees with their header, point clouds of four
distinct points, coordinates beyond 10¹⁵, a float32 mesh output of a surface far from
the origin for its size, parts smaller than the
tetrahedra, bad option values of every option, output paths that are folders, missing,
equal to an input or with the wrong extension, and broken camera files.  Every one must
end with exit status 2 and exactly one error line, no traceback, no file left in its
output folder (nor anywhere beside the inputs), every input byte for byte unchanged,
and no pickle executed.

Operators (``bpy.ops.tetraquad.*``): the same files through *Import*, hostile source
objects through *Build* and *Rebuild*, bad paths through the exports and *Render
Screenshot*, cameras and objects of zero scale; each must return CANCELLED (RuntimeError
from bpy.ops) with one line, print no traceback, and leave the scene and the disk as
they were.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import bpy
import numpy as np
import pytest
import trimesh

from tetraquads import storage
from tetraquads.core import quadric
from tetraquads.core.camera import frame_bounds, save_camera
from tetraquads.core.io import save_npz
from tetraquads.core.tetraquad import constant_tetraquad

from mesh_checks import write_obj

ROOT = Path(__file__).resolve().parents[2]
FAST = ["--samples", "3000", "--resolution", "0.12", "--seed", "1"]
MESH_EXTENSIONS = ("obj", "ply", "stl", "off", "glb", "gltf")
POINT_EXTENSIONS = ("xyz", "pts", "txt")


class Payload:
    """Unpickling this creates the marker file: proof that a pickle was executed."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


# ---------------------------------------------------------------------------------------
# the corpus


def _sphere_tq(n: int = 4):
    return constant_tetraquad(quadric.sphere((0, 0, 0), 0.7), (-1, -1, -1), (1, 1, 1), n, 0.0)


def _arrays(tq) -> dict:
    return {"vertices": tq.vertices, "tets": tq.tets, "quadrics": tq.packed_quadrics()}


def _npz(path: Path, **arrays) -> Path:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _ascii_ply(path: Path, vertices, faces, claim_vertices=None, claim_faces=None) -> Path:
    v, f = np.asarray(vertices, float), np.asarray(faces)
    head = [
        "ply", "format ascii 1.0", f"element vertex {len(v) if claim_vertices is None else claim_vertices}",
        "property float x", "property float y", "property float z",
        f"element face {len(f) if claim_faces is None else claim_faces}", "property list uchar int vertex_indices",
        "end_header",
    ]
    body = [f"{x!r} {y!r} {z!r}" for x, y, z in v.tolist()] + [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_text("\n".join(head + body) + "\n")
    return path


def _binary_ply(path: Path, vertices, faces) -> Path:
    v, f = np.asarray(vertices, "<f8"), np.asarray(faces)
    head = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty double x\nproperty double y\n"
        f"property double z\nelement face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"], rec["i"] = 3, f
    path.write_bytes(head.encode() + v.tobytes() + rec.tobytes())
    return path


def _huge_header_npz(path: Path, good: dict) -> Path:
    """A valid archive whose vertices member's header claims shape (10¹², 3)."""
    import io as _io

    member = _io.BytesIO()
    np.lib.format.write_array_header_1_0(member, {"descr": "<f8", "fortran_order": False, "shape": (10**12, 3)})
    member.write(b"\0" * 64)
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("vertices.npy", member.getvalue())
        for key in ("tets", "quadrics"):
            buf = _io.BytesIO()
            np.save(buf, good[key])
            zf.writestr(f"{key}.npy", buf.getvalue())
    return path


def _claims_terabytes(path: Path, good: dict) -> Path:
    """A valid archive whose central directory says each member unpacks to 4 GB."""
    _npz(path, **good)
    data = bytearray(path.read_bytes())
    pos = 0
    while True:
        pos = data.find(b"PK\x01\x02", pos)
        if pos < 0:
            break
        data[pos + 24 : pos + 28] = struct.pack("<I", 0xFFFFFFF0)  # uncompressed size
        pos += 4
    path.write_bytes(bytes(data))
    return path


def make_inputs(folder: Path, marker: Path) -> dict[str, Path]:
    """Every hostile file of the corpus (and the good ones the cases need), by name."""
    rng = np.random.default_rng(7)
    files: dict[str, Path] = {}

    def put(name: str, data) -> Path:
        path = folder / name
        if isinstance(data, bytes):
            path.write_bytes(data)
        else:
            path.write_text(data)
        files[name] = path
        return path

    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
    files["ball.obj"] = write_obj(folder / "ball.obj", ball.vertices, ball.faces)
    sphere = _sphere_tq()
    good = _arrays(sphere)
    files["sphere.npz"] = folder / "sphere.npz"
    save_npz(files["sphere.npz"], sphere)
    view, projection = frame_bounds((-1, -1, -1), (1, 1, 1), aspect=4 / 3)
    files["camera.npz"] = folder / "camera.npz"
    save_camera(files["camera.npz"], view, projection)

    # garbage, empty and text junk in every extension
    for ext in MESH_EXTENSIONS + POINT_EXTENSIONS + ("npz", "blend"):
        put(f"junk.{ext}", rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
        put(f"empty.{ext}", b"")
        put(f"text.{ext}", "this is not geometry\n{\"json\": [1, 2, 3]}\n")
    # truncated archives and .blend
    data = files["sphere.npz"].read_bytes()
    for fraction in (0.1, 0.5, 0.9):
        put(f"cut{int(fraction * 100)}.npz", data[: int(len(data) * fraction)])
    put("cut-1.npz", data[:-1])
    # wrong dtypes, missing keys, bad shapes, hostile contents
    n = len(sphere.vertices)
    files["str_vertices.npz"] = _npz(folder / "str_vertices.npz", **{**good, "vertices": np.full((n, 3), "x")})
    files["complex_vertices.npz"] = _npz(folder / "complex_vertices.npz", **{**good, "vertices": sphere.vertices + 1j})
    files["float_tets.npz"] = _npz(folder / "float_tets.npz", **{**good, "tets": sphere.tets + 0.5})
    files["bool_tets.npz"] = _npz(folder / "bool_tets.npz", **{**good, "tets": sphere.tets > 3})
    files["str_quadrics.npz"] = _npz(folder / "str_quadrics.npz", **{**good, "quadrics": np.full((n, 10), "q")})
    files["int_metadata.npz"] = _npz(folder / "int_metadata.npz", **good, metadata=np.arange(3))
    files["str_samples.npz"] = _npz(folder / "str_samples.npz", **good, samples=np.full((5, 3), "s"))
    for key in ("vertices", "tets", "quadrics"):
        files[f"no_{key}.npz"] = _npz(folder / f"no_{key}.npz", **{k: v for k, v in good.items() if k != key})
    files["flat_vertices.npz"] = _npz(folder / "flat_vertices.npz", **{**good, "vertices": sphere.vertices[:, :2]})
    files["short_quadrics.npz"] = _npz(folder / "short_quadrics.npz", **{**good, "quadrics": good["quadrics"][:, :9]})
    nan = sphere.vertices.copy()
    nan[3, 1] = np.nan
    files["nan_vertices.npz"] = _npz(folder / "nan_vertices.npz", **{**good, "vertices": nan})
    files["huge_vertices.npz"] = _npz(folder / "huge_vertices.npz", **{**good, "vertices": sphere.vertices * 1e300})
    files["nan_origin.npz"] = _npz(folder / "nan_origin.npz", **good, origin=np.array([0.0, np.nan, 0.0]))
    files["short_origin.npz"] = _npz(folder / "short_origin.npz", **good, origin=np.zeros(2))
    files["beyond_origin.npz"] = _npz(folder / "beyond_origin.npz", **good, origin=np.array([3e15, 0.0, 0.0]))
    files["inverted.npz"] = _npz(folder / "inverted.npz", **{**good, "tets": sphere.tets[:, [1, 0, 2, 3]]})
    files["out_of_range.npz"] = _npz(folder / "out_of_range.npz", **{**good, "tets": sphere.tets + n})
    path = folder / "pickle.npz"
    with open(path, "wb") as fh:
        np.savez(fh, **{**good, "vertices": np.array([Payload(marker)], dtype=object)}, allow_pickle=True)
    files["pickle.npz"] = path
    deep = '{"a": ' + "[" * 100_000 + "]" * 100_000 + "}"
    files["nested.npz"] = _npz(folder / "nested.npz", **good, metadata=np.array(deep))
    files["huge_header.npz"] = _huge_header_npz(folder / "huge_header.npz", good)
    files["terabytes.npz"] = _claims_terabytes(folder / "terabytes.npz", good)
    # hostile meshes and point clouds
    v, f = ball.vertices.copy(), ball.faces
    bad = v.copy()
    bad[5] = np.nan
    files["nan.obj"] = write_obj(folder / "nan.obj", bad, f)
    bad[5] = np.inf
    files["inf.obj"] = write_obj(folder / "inf.obj", bad, f)
    files["e308.obj"] = write_obj(folder / "e308.obj", v * 1e308, f)
    files["flat.obj"] = write_obj(folder / "flat.obj", [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    files["triangle.obj"] = write_obj(folder / "triangle.obj", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    files["collinear.obj"] = write_obj(folder / "collinear.obj", [[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]])
    files["coincident.obj"] = write_obj(folder / "coincident.obj", np.ones((4, 3)), [[0, 1, 2], [0, 2, 3]])
    put("faces_out_of_range.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 99\n")
    files["claims_more.ply"] = _ascii_ply(folder / "claims_more.ply", v, f, claim_vertices=len(v) + 40)
    files["claims_fewer.ply"] = _ascii_ply(folder / "claims_fewer.ply", v, f, claim_faces=len(f) - 30)
    files["faces_out_of_range.ply"] = _ascii_ply(folder / "faces_out_of_range.ply", v[:10], f[:40])
    binary = _binary_ply(folder / "binary.ply", v, f).read_bytes()
    (folder / "binary.ply").unlink()
    put("truncated_binary.ply", binary[: len(binary) * 2 // 3])
    corner = "\n".join(f"{x} {y} {z}" for x, y, z in np.tile(np.eye(3).tolist() + [[0, 0, 0]], (5, 1)))
    put("four_points.xyz", corner + "\n")
    put("three_points.xyz", "0 0 0\n1 0 0\n0 1 0\n")
    put("nan_points.xyz", "\n".join(f"{x} {y} {z}" for x, y, z in rng.normal(size=(40, 3))) + "\nnan 0 0\n")
    put("words.xyz", "one two three\nfour five six\n" * 20)
    put("latin1.xyz", "0 0 0\n".encode() + b"\xff\xfe\xfa 1 2\n" * 20)
    put("count_only.pts", "1000\n")
    put("short_rows.xyz", "1 2\n3 4\n" * 20)
    # a unit ball 1e11 from the origin builds (in its local frame), but STL's float32 would
    # round it to steps of 8192; one 2e15 away is beyond the coordinates read
    files["far.obj"] = write_obj(folder / "far.obj", ball.vertices + 1e11, f)
    files["beyond.obj"] = write_obj(folder / "beyond.obj", ball.vertices + 2e15, f)
    a = trimesh.creation.icosphere(subdivisions=2, radius=1e-3)
    b = a.copy()
    b.apply_translation([1e3, 0, 0])
    two = trimesh.util.concatenate([a, b])
    files["tiny_parts.obj"] = write_obj(folder / "tiny_parts.obj", two.vertices, two.faces)
    # broken camera files
    files["nan_camera.npz"] = _npz(folder / "nan_camera.npz", view_matrix=np.full((4, 4), np.nan), projection_matrix=projection)
    files["e300_camera.npz"] = _npz(folder / "e300_camera.npz", view_matrix=view * 1e300, projection_matrix=projection)
    files["singular_camera.npz"] = _npz(folder / "singular_camera.npz", view_matrix=np.zeros((4, 4)), projection_matrix=projection)
    files["half_camera.npz"] = _npz(folder / "half_camera.npz", view_matrix=view)
    files["small_camera.npz"] = _npz(folder / "small_camera.npz", view_matrix=view[:3, :3], projection_matrix=projection)
    files["str_camera.npz"] = _npz(folder / "str_camera.npz", view_matrix=np.full((4, 4), "v"), projection_matrix=projection)
    path = folder / "pickle_camera.npz"
    with open(path, "wb") as fh:
        np.savez(fh, view_matrix=np.array([Payload(marker)], dtype=object), projection_matrix=projection, allow_pickle=True)
    files["pickle_camera.npz"] = path
    return files


def command_cases(inp: dict[str, Path], out: Path) -> list[list]:
    """(argument list) per case; ``{out}`` folders are made per case by the caller."""
    ball, sphere, camera = inp["ball.obj"], inp["sphere.npz"], inp["camera.npz"]
    cases: list[list] = []

    def build(source, *options):
        cases.append(["build", source, "--tetraquad", "{out}/x.npz", *options])

    def render(source, *options):
        cases.append(["render", source, "--image", "{out}/x.png", *options])

    for ext in MESH_EXTENSIONS + POINT_EXTENSIONS:
        for kind in ("junk", "empty", "text"):
            build(inp[f"{kind}.{ext}"], *FAST)
    for kind in ("junk", "empty", "text"):
        render(inp[f"{kind}.npz"])
        render(inp[f"{kind}.blend"])
        cases.append(["info", inp[f"{kind}.npz"]])
    for name in ("cut10.npz", "cut50.npz", "cut90.npz", "cut-1.npz"):
        render(inp[name])
    cases.append(["render", inp["cut50.blend"] if "cut50.blend" in inp else inp["junk.blend"], "--image", "{out}/x.png"])
    if "script.blend" in inp:  # scripts in a .blend never run
        cases.append(["render", inp["script.blend"], "--image", "{out}/x.png"])
    for name in (
        "str_vertices.npz", "complex_vertices.npz", "float_tets.npz", "bool_tets.npz", "str_quadrics.npz",
        "int_metadata.npz", "str_samples.npz", "no_vertices.npz", "no_tets.npz", "no_quadrics.npz",
        "flat_vertices.npz", "short_quadrics.npz", "nan_vertices.npz", "huge_vertices.npz", "inverted.npz",
        "nan_origin.npz", "short_origin.npz", "beyond_origin.npz",
        "out_of_range.npz", "pickle.npz", "nested.npz", "huge_header.npz", "terabytes.npz",
    ):
        cases.append(["info", inp[name]])
    for name in ("pickle.npz", "nested.npz", "huge_header.npz", "huge_vertices.npz", "nan_origin.npz"):
        render(inp[name])
    for name in (
        "nan.obj", "inf.obj", "e308.obj", "flat.obj", "triangle.obj", "collinear.obj", "coincident.obj",
        "faces_out_of_range.obj", "claims_more.ply", "claims_fewer.ply", "faces_out_of_range.ply",
        "truncated_binary.ply", "four_points.xyz", "three_points.xyz", "nan_points.xyz", "words.xyz",
        "latin1.xyz", "count_only.pts", "short_rows.xyz", "beyond.obj", "tiny_parts.obj",
    ):
        build(inp[name], *FAST)
    build(inp["far.obj"], "--mesh", "{out}/x.stl", *FAST)
    # bad option values
    for option, value in (
        ("--samples", "0"), ("--samples", "-5"), ("--samples", "abc"), ("--samples", "1e9"), ("--samples", "1000000000"),
        ("--resolution", "0"), ("--resolution", "-1"), ("--resolution", "nan"), ("--resolution", "inf"),
        ("--resolution", "0.6"), ("--resolution", "abc"), ("--resolution", "5e-324"), ("--resolution", "1e-300"),
        ("--resolution", "1e-3"), ("--seed", "-1"), ("--seed", "abc"), ("--seed", str(2**70)), ("--max-tets", "0"),
        ("--max-tets", "-1"), ("--max-tets", "100"), ("--max-memory", "0"), ("--max-memory", "-1"),
        ("--max-memory", "nan"), ("--max-memory", "abc"), ("--max-memory", "0.001"), ("--method", "foo"),
        ("--up", "x"), ("--subdivisions", "0"), ("--subdivisions", "99"),
    ):
        build(ball, option, value)
    build(ball, "--crop")
    build(ball, "--frobnicate")
    cases.append(["build", ball])
    # output paths
    build(ball, "--mesh", "{out}/x.xyz")
    cases.append(["build", ball, "--tetraquad", "{out}/x.txt"])
    cases.append(["build", ball, "--tetraquad", "{out}/"])
    cases.append(["build", ball, "--tetraquad", "{out}"])
    cases.append(["build", ball, "--tetraquad", "{out}/missing/x.npz"])
    build(ball, "--mesh", ball, *FAST)  # the output is the input
    build(ball, "--mesh", "{out}/x.ply", "--blend", "{out}/x.jpg")
    render(sphere, "--depth", sphere)  # the depth file would overwrite the input
    render(sphere, "--camera", camera, "--depth", camera)
    cases.append(["render", sphere, "--image", "{out}/x.jpg"])
    cases.append(["render", sphere, "--image", "{out}/x.png", "--depth", "{out}/x.png"])
    cases.append(["build", out / "no_such_file.obj", "--tetraquad", "{out}/x.npz"])
    cases.append(["build", out, "--tetraquad", "{out}/x.npz"])
    cases.append(["build", inp["junk.npz"], "--tetraquad", "{out}/x.npz"])
    cases.append(["info", ball])
    render(ball)
    cases.append(["demo", ball])
    for resolution in (("0", "5"), ("20000", "20000"), ("abc", "5")):
        render(sphere, "--resolution", *resolution)
    # broken camera files
    for name in ("junk.npz", "empty.npz", "text.npz", "nan_camera.npz", "e300_camera.npz", "singular_camera.npz",
                 "half_camera.npz", "small_camera.npz", "str_camera.npz", "pickle_camera.npz"):
        render(sphere, "--camera", inp[name])
    return cases


def digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith(("[tetraquads]", "EGL"))]


# ---------------------------------------------------------------------------------------
# command line


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    folder = tmp_path_factory.mktemp("corpus")
    inputs = folder / "inputs"
    inputs.mkdir()
    marker = folder / "PICKLE_WAS_EXECUTED"
    files = make_inputs(inputs, marker)
    # a .blend with a TetraQuad, cut in half
    bpy.ops.wm.read_homefile(use_empty=True)
    storage.create_tetraquad_object(bpy.context.scene.collection, _sphere_tq(), "Ball")
    whole = folder / "whole.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(whole), copy=True, compress=True)
    data = whole.read_bytes()
    whole.unlink()
    (inputs / "cut50.blend").write_bytes(data[: len(data) // 2])
    files["cut50.blend"] = inputs / "cut50.blend"
    # a .blend whose text block would run on opening if scripts were trusted
    bpy.ops.wm.read_homefile(use_empty=True)
    text = bpy.data.texts.new("autorun.py")
    text.write(f"open({str(marker)!r}, 'w').close()\n")
    text.use_module = True
    files["script.blend"] = inputs / "script.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(files["script.blend"]), copy=True)
    bpy.ops.wm.read_homefile(use_empty=True)
    return folder, inputs, files, marker


def test_every_hostile_input_on_the_command_line(corpus, batch_many, capsys):
    folder, inputs, files, marker = corpus
    outs = folder / "outputs"
    outs.mkdir()
    cases = command_cases(files, outs)
    argvs = []
    for i, case in enumerate(cases):
        out = outs / f"case{i:03d}"
        out.mkdir()
        argvs.append([str(a).replace("{out}", str(out)) for a in case])
    before = digest(inputs)
    work = folder / "cwd"
    work.mkdir()
    results = batch_many(argvs, cwd=work)
    problems = {"traceback": [], "exit status": [], "lines": [], "files left": []}
    for i, (argv, result) in enumerate(zip(argvs, results)):
        label = " ".join(Path(a).name if os.sep in a else a for a in argv)
        if "Traceback" in result["stderr"]:
            problems["traceback"].append((label, result["stderr"][-1500:]))
        if result["status"] != 2:
            problems["exit status"].append((label, result["status"], result["stderr"][-600:]))
        lines = error_lines(result["stderr"])
        if len(lines) != 1 or "error" not in lines[0]:
            problems["lines"].append((label, lines))
        left = sorted(p.name for p in (outs / f"case{i:03d}").iterdir())
        if left:
            problems["files left"].append((label, left))
    altered = sorted(name for name, h in digest(inputs).items() if before.get(name) != h) + sorted(set(before) - set(digest(inputs)))
    stray = sorted(p.name for p in work.iterdir())
    with capsys.disabled():
        print(
            f"\n[hostile corpus] command line: {len(cases)} inputs tried, {len(problems['traceback'])} tracebacks, "
            f"{len(problems['exit status'])} wrong exit codes, {len(problems['files left'])} with files left, "
            f"{len(altered)} inputs altered, {len(problems['lines'])} not one line"
        )
    assert len(cases) >= 60
    assert not any(problems.values()), json.dumps(problems, indent=1, default=str)[:8000]
    assert not altered, altered
    assert not stray, stray
    assert not marker.exists(), "a pickle or a script in a hostile file was executed"


@pytest.mark.parametrize(
    "args",
    [
        ["build", "junk.obj", "--tetraquad", "{out}/x.npz"],
        ["info", "pickle.npz"],
        ["info", "nested.npz"],
        ["render", "sphere.npz", "--image", "{out}/x.png", "--camera", "nan_camera.npz"],
        ["build", "ball.obj", "--tetraquad", "{out}/x.npz", "--seed", "-1"],
    ],
)
def test_a_few_as_processes_of_their_own(corpus, tmp_path, args):
    """The process's own exit status and stderr, as a shell sees them."""
    folder, inputs, files, marker = corpus
    argv = [a.replace("{out}", str(tmp_path)) if "{out}" in a else (str(files[a]) if a in files else a) for a in args]
    proc = subprocess.run([sys.executable, str(ROOT / "batch.py"), *argv], capture_output=True, text=True, timeout=120, cwd=str(tmp_path))
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = error_lines(proc.stderr)
    assert len(lines) == 1 and "error" in lines[0], lines
    assert list(tmp_path.iterdir()) == []
    assert not marker.exists()


# ---------------------------------------------------------------------------------------
# operators


def scene_state() -> tuple:
    """Everything a failed operator must leave as it was."""
    data = tuple(
        tuple(sorted(x.name for x in getattr(bpy.data, kind)))
        for kind in ("objects", "meshes", "cameras", "images", "materials", "collections", "texts", "libraries")
    )
    active = bpy.context.view_layer.objects.active
    selected = tuple(sorted(o.name for o in bpy.context.view_layer.objects if o.select_get()))
    return data, active.name if active else None, selected, tuple(sorted(o.name for o in bpy.context.scene.collection.all_objects))


def expect_cancelled(call, what: str, capfd) -> str:
    """Run an operator that must fail: CANCELLED or refused by its poll (RuntimeError
    either way), one line, no traceback printed, the scene unchanged.  Returns the
    message."""
    before = scene_state()
    capfd.readouterr()
    with pytest.raises(RuntimeError) as info:
        call()
    printed = capfd.readouterr()
    message = str(info.value).strip()
    assert message.startswith(("Error: ", "Operator bpy.ops.tetraquad.")) and "\n" not in message, (what, message)
    assert "Traceback" not in printed.err + printed.out, (what, printed.err[-2000:])
    assert scene_state() == before, what
    return message


IMPORT_FILES = (
    [f"{kind}.{ext}" for ext in MESH_EXTENSIONS + POINT_EXTENSIONS + ("npz",) for kind in ("junk", "empty", "text")]
    + ["cut10.npz", "cut50.npz", "cut90.npz", "cut-1.npz", "str_vertices.npz", "complex_vertices.npz",
       "float_tets.npz", "bool_tets.npz", "str_quadrics.npz", "int_metadata.npz", "str_samples.npz", "no_vertices.npz",
       "no_tets.npz", "no_quadrics.npz", "flat_vertices.npz", "short_quadrics.npz", "nan_vertices.npz",
       "inverted.npz", "out_of_range.npz", "pickle.npz", "nested.npz", "huge_header.npz", "terabytes.npz",
       "nan_origin.npz", "short_origin.npz", "beyond_origin.npz", "beyond.obj", "nan.obj", "inf.obj", "e308.obj", "faces_out_of_range.obj", "claims_more.ply", "claims_fewer.ply",
       "faces_out_of_range.ply", "truncated_binary.ply", "nan_points.xyz", "words.xyz",
       "latin1.xyz", "count_only.pts", "short_rows.xyz", "junk.blend"]
)


def test_every_hostile_file_through_import(corpus, capfd):
    folder, inputs, files, marker = corpus
    bpy.ops.mesh.primitive_cube_add()
    before = digest(inputs)
    for name in IMPORT_FILES:
        message = expect_cancelled(lambda: bpy.ops.tetraquad.import_file(filepath=str(files[name])), name, capfd)
        assert name in message or Path(name).stem in message, (name, message)
    assert digest(inputs) == before
    assert not marker.exists(), "a pickle or a script in a hostile file was executed"
    assert not [m for m in bpy.data.meshes if m.users == 0]
    assert len(IMPORT_FILES) >= 60


def _mesh_object(name, vertices, faces=None):
    mesh = bpy.data.meshes.new(name)
    v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    mesh.vertices.add(len(v))
    mesh.vertices.foreach_set("co", v.ravel())
    if faces is not None:
        f = np.asarray(faces, dtype=np.int32)
        mesh.loops.add(f.size)
        mesh.polygons.add(len(f))
        mesh.loops.foreach_set("vertex_index", f.ravel())
        mesh.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
    mesh.update(calc_edges=True)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    s = obj.tetraquad_build
    s.samples, s.resolution, s.seed = 3000, 0.12, 1
    return obj


def test_hostile_sources_through_build(capfd):
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
    nan = ball.vertices.copy()
    nan[4] = np.nan
    a = trimesh.creation.icosphere(subdivisions=2, radius=1e-3)
    b = a.copy()
    b.apply_translation([1e3, 0, 0])
    two = trimesh.util.concatenate([a, b])
    sources = {
        "NaN": (nan, ball.faces),
        "Flat": ([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]]),
        "Triangle": ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]),
        "Collinear": ([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]]),
        "Corners": (np.tile(np.eye(3).tolist() + [[0, 0, 0]], (5, 1)), None),  # 4 distinct points, 20 points
        "Far": (ball.vertices * 1e20, ball.faces),
        "TinyParts": (two.vertices, two.faces),
        "Empty": (np.zeros((0, 3)), None),
    }
    tried = 0
    for name, (vertices, faces) in sources.items():
        bpy.ops.wm.read_homefile(use_empty=True)
        _mesh_object(name, vertices, faces)
        expect_cancelled(lambda: bpy.ops.tetraquad.build(), name, capfd)
        tried += 1
    for setting, value, match in (("max_tets", 1000, "budget"), ("max_memory", 0.001, "memory budget")):
        bpy.ops.wm.read_homefile(use_empty=True)
        obj = _mesh_object("Ball", ball.vertices, ball.faces)
        obj.tetraquad_build.resolution = 0.01
        setattr(obj.tetraquad_build, setting, value)
        message = expect_cancelled(lambda: bpy.ops.tetraquad.build(), setting, capfd)
        assert match in message, message
        tried += 1
    assert tried == 10


def _tetraquad_object(name="Ball", tq=None):
    obj = storage.create_tetraquad_object(bpy.context, tq or _sphere_tq(), name)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    return obj


def test_rebuild_and_exports_with_hostile_metadata(tmp_path, capfd):
    obj = _tetraquad_object()
    obj.data[storage.METADATA_KEY] = '{"source_object": ' + "[" * 100_000 + "]" * 100_000 + "}"
    assert not bpy.ops.tetraquad.rebuild.poll()  # answers (no RecursionError on every redraw)
    expect_cancelled(lambda: bpy.ops.tetraquad.rebuild(), "rebuild", capfd)
    assert bpy.ops.tetraquad.export_npz(filepath=str(tmp_path / "x.npz")) == {"FINISHED"}  # the metadata is dropped
    inside = _tetraquad_object("Inside", constant_tetraquad(quadric.sphere((0, 0, 0), 10.0), n=2))  # C < 0 everywhere
    bpy.context.view_layer.objects.active = inside
    expect_cancelled(lambda: bpy.ops.tetraquad.convert_to_mesh(), "convert", capfd)
    expect_cancelled(lambda: bpy.ops.tetraquad.export_mesh(filepath=str(tmp_path / "y.ply")), "export mesh", capfd)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npz"]


def test_bad_paths_through_the_exports_and_the_screenshot(gpu_ready, tmp_path, capfd):
    _tetraquad_object()
    folder = tmp_path / "folder.png"
    folder.mkdir()
    (tmp_path / "folder.npz").mkdir()
    (tmp_path / "folder.ply").mkdir()
    paths = [str(tmp_path / "dir") + os.sep, str(tmp_path / "missing" / "x"), "/dev/full"]
    tried = 0
    for path in paths + [str(folder)]:
        expect_cancelled(lambda: bpy.ops.tetraquad.render_screenshot(filepath=path, width=64, height=48), path, capfd)
        tried += 1
    for path in paths + [str(tmp_path / "folder.npz")]:
        expect_cancelled(lambda: bpy.ops.tetraquad.export_npz(filepath=path), path, capfd)
        tried += 1
    for path in paths + [str(tmp_path / "folder.ply"), str(tmp_path / "x.stl")]:
        expect_cancelled(lambda: bpy.ops.tetraquad.export_mesh(filepath=path), path, capfd)
        tried += 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.npz", "folder.ply", "folder.png"]
    assert not Path("/dev/full.png").exists() and not Path("/dev/full.npz").exists()
    assert tried == 13


def test_zero_scale_camera_and_objects_in_the_screenshot(gpu_ready, tmp_path, capfd):
    obj = _tetraquad_object()
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    cam.scale = (0.0, 0.0, 0.0)
    bpy.context.view_layer.update()
    message = expect_cancelled(
        lambda: bpy.ops.tetraquad.render_screenshot(filepath=str(tmp_path / "a.png"), width=64, height=48), "camera", capfd
    )
    assert "zero scale" in message
    cam.scale = (1.0, 1.0, 1.0)
    obj.scale = (0.0, 1.0, 1.0)
    bpy.context.view_layer.update()
    message = expect_cancelled(
        lambda: bpy.ops.tetraquad.render_screenshot(filepath=str(tmp_path / "b.png"), width=64, height=48,
                                                    use_scene_camera=False), "object", capfd
    )
    assert "zero scale" in message
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("scale", [1e-9, 1e12])
def test_import_keeps_the_vertices_at_any_scale(tmp_path, scale):
    sphere = trimesh.creation.icosphere(subdivisions=3)
    path = write_obj(tmp_path / "s.obj", sphere.vertices * scale, sphere.faces)
    assert bpy.ops.tetraquad.import_file(filepath=str(path)) == {"FINISHED"}
    mesh = bpy.data.objects["s"].data
    assert len(mesh.vertices) == len(sphere.vertices) and len(mesh.polygons) == len(sphere.faces)
    co = np.empty(3 * len(mesh.vertices), dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    np.testing.assert_allclose(co.reshape(-1, 3), sphere.vertices * scale, rtol=1e-6, atol=0)
