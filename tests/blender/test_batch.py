"""batch.py, the command-line contract, run as real subprocesses:
``python batch.py build|render|info|demo ...`` and the ``blender -b -P batch.py -- ...``
form (simulated with the bpy wheel: bpy imported first, arguments after ``--``).

Checked: --help documents every option; build writes .npz / mesh / .blend / .png in the
input's coordinates; render writes a PNG and a depth file in the documented convention
(row 0 = top, window depth, 1.0 = empty), honours --camera and frames automatically
without it; info prints the statistics; demo writes its four files; every bad input
exits 2 with one error line, no traceback and no output left behind.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import bpy
import numpy as np
import pytest
import trimesh

from tetraquads import storage
from tetraquads.core import quadric
from tetraquads.core.camera import frame_bounds, look_at, perspective, pixel_rays, save_camera, window_depth
from tetraquads.core.io import load_npz, save_npz
from tetraquads.core.tetraquad import constant_tetraquad
from tetraquads.shaders.offscreen import read_png

ROOT = Path(__file__).resolve().parents[2]
BATCH = ROOT / "batch.py"
#: fast build parameters for the tests
FAST = ["--samples", "3000", "--resolution", "0.12", "--seed", "1"]
CENTER = np.array([0.0, 0.0, 0.0])
RADIUS = 0.7


def run(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(BATCH), *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=str(ROOT)
    )


def run_as_blender_script(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    """``blender -b -P batch.py -- ARGS``: bpy already imported, argv with Blender's own
    options before ``--``."""
    code = (
        "import bpy, runpy, sys\n"
        f"sys.argv = ['blender', '-b', '-P', {str(BATCH)!r}, '--', *{list(map(str, args))!r}]\n"
        f"runpy.run_path({str(BATCH)!r}, run_name='__main__')\n"
    )
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, cwd=str(ROOT))


def error_lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [ln for ln in proc.stderr.splitlines() if "error" in ln.lower() and not ln.startswith("EGL")]


def assert_bad_input(proc: subprocess.CompletedProcess, match: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = error_lines(proc)
    assert len(lines) == 1, proc.stderr
    assert match.lower() in lines[0].lower(), lines[0]


def sphere_npz(path: Path, center=CENTER, radius=RADIUS) -> None:
    tq = constant_tetraquad(quadric.sphere(center, radius), np.asarray(center) - 1.0, np.asarray(center) + 1.0, 4, 0.0)
    save_npz(path, tq)


def sphere_depth(view, projection, width, height, center=CENTER, radius=RADIUS):
    """Analytic window depth of the sphere per pixel (1.0 where the ray misses)."""
    p_near, _p_far, d = pixel_rays(view, projection, width, height)
    oc = p_near - np.asarray(center)
    b = np.einsum("hwk,hwk->hw", oc, d)
    disc = b * b - (np.einsum("hwk,hwk->hw", oc, oc) - radius**2)
    hit = disc > 0
    s = -b - np.sqrt(np.where(hit, disc, 0.0))
    depth = np.ones((height, width))
    depth[hit] = window_depth((p_near + s[..., None] * d)[hit], view, projection)
    return depth


def uv_seam_obj(path: Path, mesh: trimesh.Trimesh) -> None:
    """``mesh`` as OBJ with texture coordinates: every face has its own UV corners, so
    faces share positions but not (position, uv) pairs, i.e. UV seams everywhere."""
    lines = [f"v {x:.12g} {y:.12g} {z:.12g}" for x, y, z in mesh.vertices]
    for k, face in enumerate(mesh.faces):
        lines += [f"vt {0.1 * (k % 7):.3f} {0.1 * (k % 5):.3f}"] * 3
        a, b, c = face + 1
        t = 3 * k + 1
        lines.append(f"f {a}/{t} {b}/{t + 1} {c}/{t + 2}")
    path.write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------------
# help


def test_help_documents_every_option():
    top = run("--help")
    assert top.returncode == 0
    for command in ("build", "render", "info", "demo"):
        assert command in top.stdout
    expected = {
        "build": ["INPUT", "--tetraquad", "--mesh", "--subdivisions", "--crop", "--blend", "--image", "--samples", "--resolution", "--method", "--seed", "--max-tets"],
        "render": ["INPUT", "--image", "--depth", "--resolution", "--camera"],
        "info": ["FILE.npz"],
        "demo": ["OUTDIR"],
    }
    for command, options in expected.items():
        proc = run(command, "--help")
        assert proc.returncode == 0, proc.stderr
        for option in options:
            assert option in proc.stdout, f"{command} --help lacks {option}"
    assert "local" in run("build", "--help").stdout and "global" in run("build", "--help").stdout


def test_usage_errors_exit_2_in_one_line(tmp_path):
    assert_bad_input(run(), "required")
    assert_bad_input(run_as_blender_script(), "required")  # blender -b -P batch.py --
    assert_bad_input(run_as_blender_script("info", tmp_path / "none.npz"), "file not found")
    assert_bad_input(run("build", str(tmp_path / "x.obj")), "--tetraquad")
    assert_bad_input(run("render", str(tmp_path / "x.npz"), "--image", str(tmp_path / "x.png"), "--resolution", "0", "5"), "positive")
    assert_bad_input(run("frobnicate"), "invalid choice")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------
# render


def test_render_depth_convention_and_camera(tmp_path):
    npz = tmp_path / "sphere.npz"
    sphere_npz(npz)
    W, H = 64, 48
    # a camera looking at a point below the sphere: the sphere is only in the top half
    view = look_at((0.0, -5.0, -1.2), (0.0, 0.0, -1.2), up=(0.0, 0.0, 1.0))
    proj = perspective(np.radians(45.0), W / H, 1.0, 10.0)
    camera = tmp_path / "camera.npz"
    save_camera(camera, view, proj)
    image, depth_file = tmp_path / "out.png", tmp_path / "depth.npz"
    proc = run("render", npz, "--image", image, "--depth", depth_file, "--resolution", W, H, "--camera", camera)
    assert proc.returncode == 0, proc.stderr
    with np.load(depth_file) as z:
        assert set(z.files) == {"depth", "view_matrix", "projection_matrix"}
        depth, V, P = z["depth"], z["view_matrix"], z["projection_matrix"]
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    np.testing.assert_allclose(V, view)
    np.testing.assert_allclose(P, proj)
    hit = depth < 1.0
    assert hit[: H // 2].sum() > 50, "the sphere must appear in the top half (row 0 = top)"
    assert not hit[H // 2 + 2 :].any(), "nothing may appear in the bottom half"
    expected = sphere_depth(view, proj, W, H)
    both = hit & (expected < 1.0)
    assert float((hit != (expected < 1.0)).mean()) < 0.01
    assert np.median(np.abs(depth[both] - expected[both])) < 1e-4
    px = read_png(image)
    assert px.shape == (H, W, 4)
    assert float(((px[..., 3] > 0.5) != hit).mean()) < 0.005, "PNG coverage matches the depth file"


def test_render_frames_automatically_without_camera(tmp_path):
    center = np.array([10.0, -3.0, 2.0])
    npz = tmp_path / "far.npz"
    sphere_npz(npz, center=center, radius=0.5)
    W, H = 80, 40
    proc = run("render", npz, "--image", tmp_path / "a.png", "--depth", tmp_path / "a.npz", "--resolution", W, H)
    assert proc.returncode == 0, proc.stderr
    with np.load(tmp_path / "a.npz") as z:
        V, P, depth = z["view_matrix"], z["projection_matrix"], z["depth"]
    view, proj = frame_bounds(center - 1.0, center + 1.0, aspect=W / H)
    np.testing.assert_allclose(V, view, atol=1e-12)
    np.testing.assert_allclose(P, proj, atol=1e-12)
    expected = sphere_depth(V, P, W, H, center, 0.5)
    assert float(((depth < 1.0) != (expected < 1.0)).mean()) < 0.01
    rows, cols = np.nonzero(depth < 1.0)
    assert abs(rows.mean() - H / 2) < 3 and abs(cols.mean() - W / 2) < 3, "framed in the middle"


def test_render_up_y_frames_y_up_data_upright(tmp_path):
    npz = tmp_path / "s.npz"
    sphere_npz(npz)
    proc = run("render", npz, "--image", tmp_path / "y.png", "--depth", tmp_path / "y.npz", "--resolution", 40, 30, "--up", "y")
    assert proc.returncode == 0, proc.stderr
    with np.load(tmp_path / "y.npz") as z:
        V, P, depth = z["view_matrix"], z["projection_matrix"], z["depth"]
    clip = (P @ V @ np.array([[0, 0, 0, 1.0], [0, 0.5, 0, 1.0], [0, 0, 0.5, 1.0]]).T).T
    ndc = clip[:, :2] / clip[:, 3:]
    assert ndc[1, 1] - ndc[0, 1] > 0.1, "world +Y points up in the image"
    assert abs(ndc[2, 0] - ndc[0, 0]) > abs(ndc[2, 1] - ndc[0, 1]), "world +Z is (mostly) horizontal"
    assert np.allclose(ndc[0], 0.0, atol=1e-9), "the sphere's centre is framed in the middle"
    assert (depth < 1.0).sum() > 50


def test_render_blend_input_and_blender_script_form(tmp_path):
    # a .blend with a moved TetraQuad object, rendered through the -P form
    bpy.ops.wm.read_homefile(use_empty=True)
    tq = constant_tetraquad(quadric.sphere((0, 0, 0), RADIUS), (-1, -1, -1), (1, 1, 1), 4, 0.0)
    obj = storage.create_tetraquad_object(bpy.context.scene.collection, tq, "Moved")
    obj.location = (0.0, 0.0, 3.0)
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)
    W, H = 48, 48
    view = look_at((0.4, -6.0, 3.3), (0.0, 0.0, 3.0))
    proj = perspective(np.radians(40.0), 1.0, 1.0, 20.0)
    save_camera(tmp_path / "cam.npz", view, proj)
    proc = run_as_blender_script(
        "render", blend, "--image", tmp_path / "b.png", "--depth", tmp_path / "b.npz", "--resolution", W, H, "--camera", tmp_path / "cam.npz"
    )
    assert proc.returncode == 0, proc.stderr
    with np.load(tmp_path / "b.npz") as z:
        depth = z["depth"]
    expected = sphere_depth(view, proj, W, H, center=(0.0, 0.0, 3.0))
    assert (expected < 1).sum() > 100
    assert float(((depth < 1.0) != (expected < 1.0)).mean()) < 0.01
    assert (tmp_path / "b.png").is_file()


def test_render_bad_inputs_leave_nothing(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    npz = tmp_path / "s.npz"
    sphere_npz(npz)
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 this is not a zip archive at all")
    (tmp_path / "bad_cam.npz").write_bytes(np.zeros(3).tobytes())
    save_camera(tmp_path / "singular.npz", np.zeros((4, 4)), np.eye(4))
    cases = [
        ((tmp_path / "missing.npz", "--image", out / "a.png"), "file not found"),
        ((tmp_path / "junk.npz", "--image", out / "a.png"), "junk.npz"),
        ((npz, "--image", out / "a.png", "--camera", tmp_path / "bad_cam.npz"), "camera"),
        ((npz, "--image", out / "a.png", "--camera", tmp_path / "singular.npz"), "singular"),
        ((npz, "--image", out / "a.jpg"), ".png"),
        ((npz, "--image", out / "nowhere" / "a.png"), "does not exist"),
        ((tmp_path / "s.obj", "--image", out / "a.png"), ".npz or a .blend"),
    ]
    for args, match in cases:
        assert_bad_input(run("render", *args), match)
    assert list(out.iterdir()) == []


# ---------------------------------------------------------------------------------------
# info


def test_info_prints_statistics(tmp_path):
    npz = tmp_path / "s.npz"
    tq = constant_tetraquad(quadric.sphere((0, 0, 0), RADIUS), (-1, -1, -1), (1, 1, 1), 3, 0.0)
    tq.metadata["note"] = "hello"
    samples = np.array([[RADIUS, 0, 0], [0, -RADIUS, 0]])
    save_npz(npz, tq, samples=samples, normals=samples / RADIUS)
    proc = run("info", npz)
    assert proc.returncode == 0, proc.stderr
    lines = dict(re.match(r"^\s+(.+?)\s{2,}(.*)$", ln).groups() for ln in proc.stdout.splitlines()[1:])
    assert lines["vertices"] == str(tq.n_vertices)
    assert lines["tets"] == str(tq.n_tets)
    assert lines["samples"] == "2" and lines["normals"] == "2"
    assert lines["bounds min"] == "[-1, -1, -1]" and lines["bounds max"] == "[1, 1, 1]"
    assert lines["tet volume"].startswith("total 8,")
    c = quadric.evaluate(tq.quadrics, tq.vertices)
    assert lines["field at vertices"] == f"min {c.min():.6g}, max {c.max():.6g}"
    assert lines["metadata.note"] == "hello"
    c_max = float(re.search(r"max (\S+)", lines["|C| at samples"]).group(1))
    assert c_max < 1e-12  # the samples lie on the sphere
    assert_bad_input(run("info", tmp_path / "nope.npz"), "file not found")
    assert_bad_input(run("info", tmp_path), "info reads")


# ---------------------------------------------------------------------------------------
# build


def test_build_all_outputs_in_input_coordinates(tmp_path):
    # tiny units far from the origin, an OBJ with UV seams everywhere
    center, radius = np.array([100.0, 50.0, -20.0]), 0.01
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    sphere.apply_translation(center)
    obj_file = tmp_path / "ball.obj"
    uv_seam_obj(obj_file, sphere)
    out = tmp_path / "out"
    out.mkdir()
    proc = run(
        "build", obj_file, "--tetraquad", out / "ball.npz", "--mesh", out / "ball.ply", "--blend", out / "ball.blend",
        "--image", out / "ball.png", "--method", "local", *FAST,
    )
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["ball.blend", "ball.npz", "ball.ply", "ball.png"]
    assert "tets" in proc.stdout and "%" in proc.stderr, "result on stdout, progress on stderr"
    contents = load_npz(out / "ball.npz")
    tq = contents.tetraquad
    lo, hi = tq.bounds()
    assert (lo <= sphere.bounds[0]).all() and (hi >= sphere.bounds[1]).all()
    assert float(np.linalg.norm(hi - lo)) < 3 * float(np.linalg.norm(sphere.extents))
    assert contents.samples is not None and len(contents.samples) == 3000
    r = np.linalg.norm(contents.samples - center, axis=1)
    assert r.max() <= radius * (1 + 1e-9) and r.min() > 0.98 * radius, "samples on the input, in its units"
    assert tq.metadata["build_params"]["method"] == "local" and tq.metadata["build_params"]["seed"] == 1
    inner, outer = tq.field(center + np.array([[0.92 * radius, 0, 0], [0, 1.08 * radius, 0]]))
    assert inner < 0 < outer, "C < 0 inside, in the input's coordinates"
    mesh = trimesh.load(out / "ball.ply", process=False)
    d = np.abs(np.linalg.norm(np.asarray(mesh.vertices) - center, axis=1) - radius)
    assert np.median(d) < 0.01 * radius and d.max() < 0.05 * radius
    # the .blend reopens with the TetraQuad object, identical to the .npz
    bpy.ops.wm.open_mainfile(filepath=str(out / "ball.blend"))
    objects = [o for o in bpy.data.objects if storage.is_tetraquad(o)]
    assert [o.name for o in objects] == ["ball_TetraQuad"]
    stored = storage.object_to_tetraquad(objects[0])
    np.testing.assert_array_equal(stored.vertices, tq.vertices)
    np.testing.assert_array_equal(stored.tets, tq.tets)
    np.testing.assert_array_equal(stored.quadrics, tq.quadrics)
    bpy.ops.wm.read_homefile(use_empty=True)
    px = read_png(out / "ball.png")
    assert px.shape[2] == 4 and (px[..., 3] > 0.5).mean() > 0.02 and px[0, 0, 3] == 0.0


def test_build_point_cloud_as_blender_script(tmp_path):
    rng = np.random.default_rng(1)
    n = rng.normal(size=(3000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p = 2.0 + 0.5 * n
    xyz = tmp_path / "cloud.xyz"
    np.savetxt(xyz, np.hstack([p, n]), fmt="%.9f")
    proc = run_as_blender_script("build", xyz, "--tetraquad", tmp_path / "cloud.npz", "--resolution", "0.12")
    assert proc.returncode == 0, proc.stderr
    tq = load_npz(tmp_path / "cloud.npz").tetraquad
    c = tq.field(np.array([[2.0, 2.0, 2.45], [2.0, 2.0, 2.55]]))  # inside / outside, in the band
    assert c[0] < 0 < c[1]
    on = 2.0 + 0.5 * n[:50]
    assert np.abs(tq.field(on)).max() < 0.01


def test_build_mesh_crop_keeps_the_hole_of_an_open_scan(tmp_path):
    # a sphere with its bottom cap missing, as an oriented point cloud
    rng = np.random.default_rng(2)
    n = rng.normal(size=(12000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = n[n[:, 2] > -0.98]  # a hole of radius 0.1 (6 % of the diagonal: the band spans it)
    xyz = tmp_path / "open.xyz"
    np.savetxt(xyz, np.hstack([0.5 * n, n]), fmt="%.9f")
    meshes = {}
    for tag, extra in (("whole", []), ("crop", ["--crop"]), ("coarse", ["--subdivisions", "1"])):
        proc = run("build", xyz, "--tetraquad", tmp_path / f"{tag}.npz", "--mesh", tmp_path / f"{tag}.ply",
                   "--resolution", "0.06", *extra)
        assert proc.returncode == 0, proc.stderr
        meshes[tag] = trimesh.load(tmp_path / f"{tag}.ply", process=False)
    assert meshes["whole"].is_watertight and not meshes["crop"].is_watertight
    whole, crop = (np.asarray(meshes[k].vertices) for k in ("whole", "crop"))
    def axis_distance(p):  # of the lowest points, to the axis through the hole
        low = p[p[:, 2] < -0.45]
        return np.hypot(low[:, 0], low[:, 1]).min()

    assert axis_distance(whole) < 0.01 and axis_distance(crop) > 0.03  # the middle of the fill is gone
    assert np.abs(np.linalg.norm(crop, axis=1) - 0.5).max() < 0.02  # the rest is the sphere
    coarse = meshes["coarse"]  # marching level 1, refined to the same tolerance
    assert coarse.is_watertight and np.abs(np.linalg.norm(coarse.vertices, axis=1) - 0.5).max() < 0.03
    assert_bad_input(run("build", xyz, "--tetraquad", tmp_path / "x.npz", "--crop"), "give --mesh")
    assert_bad_input(run("build", xyz, "--tetraquad", tmp_path / "x.npz", "--mesh", tmp_path / "x.ply",
                         "--subdivisions", "9"), "at most 8")


def write_obj(path: Path, vertices, faces) -> None:
    lines = [f"v {x} {y} {z}" for x, y, z in vertices] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def test_build_bad_inputs_exit_2_and_leave_nothing(tmp_path):
    inputs = tmp_path / "in"
    inputs.mkdir()
    box = trimesh.creation.box()
    write_obj(inputs / "nan.obj", np.where(np.arange(8)[:, None] == 3, np.nan, box.vertices), box.faces)
    write_obj(inputs / "flat.obj", [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [(0, 1, 2), (0, 2, 3)])
    write_obj(inputs / "tri.obj", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)])
    write_obj(inputs / "box.obj", box.vertices, box.faces)
    (inputs / "junk.ply").write_bytes(bytes(range(256)) * 8)
    (inputs / "empty.stl").write_bytes(b"")
    (inputs / "notes.txt").write_text("these are not coordinates\n")
    out = tmp_path / "out"
    out.mkdir()
    outputs = ["--tetraquad", out / "r.npz", "--mesh", out / "r.ply", "--blend", out / "r.blend", "--image", out / "r.png"]
    cases = [
        ("missing.obj", [], "file not found"),
        ("junk.ply", [], "junk.ply"),
        ("empty.stl", [], "empty.stl"),
        ("notes.txt", [], "notes.txt"),
        ("nan.obj", [], "NaN"),
        ("flat.obj", [], "flat"),
        ("tri.obj", [], "single triangle"),
        ("box.obj", ["--max-tets", "10"], "budget"),
        ("box.obj", ["--resolution", "0.9"], "resolution"),
        ("box.obj", ["--tetraquad", out / "r.txt"], ".npz"),
    ]
    for name, extra, match in cases:
        args = ["build", inputs / name, *outputs, *FAST, *extra]
        proc = run(*args)
        assert_bad_input(proc, match)
        assert list(out.iterdir()) == [], f"{name}: left {list(out.iterdir())}"
    assert sorted(p.name for p in inputs.iterdir()) == sorted(
        ["nan.obj", "flat.obj", "tri.obj", "box.obj", "junk.ply", "empty.stl", "notes.txt"]
    )


# ---------------------------------------------------------------------------------------
# demo


def test_demo_writes_its_four_files(tmp_path):
    outdir = tmp_path / "demo"
    proc = run("demo", outdir)
    assert proc.returncode == 0, proc.stderr
    names = ["demo.blend", "demo.npz", "demo.png", "demo_mesh.ply"]
    assert sorted(p.name for p in outdir.iterdir()) == names
    for name in names:
        assert str(outdir / name) in proc.stdout
    tq = load_npz(outdir / "demo.npz").tetraquad
    mesh = trimesh.load(outdir / "demo_mesh.ply", process=False)
    assert mesh.is_watertight and abs(mesh.euler_number) == 0, "a torus: genus one"
    px = read_png(outdir / "demo.png")
    assert (px[..., 3] > 0.5).mean() > 0.03 and px[0, 0, 3] == 0.0
    bpy.ops.wm.open_mainfile(filepath=str(outdir / "demo.blend"))
    objects = [o for o in bpy.data.objects if storage.is_tetraquad(o)]
    assert len(objects) == 1 and objects[0].data.attributes[storage.QUADRIC_ATTRIBUTE].data_type == "FLOAT4X4"
    assert storage.object_to_tetraquad(objects[0]).n_tets == tq.n_tets
    bpy.ops.wm.read_homefile(use_empty=True)
