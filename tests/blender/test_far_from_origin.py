"""Geometry far from the origin for its size, and at extreme scales, end to end.

Command line: a unit sphere and a lumpy, non-symmetric shape, offset by 1e6 … 1e12 and
scaled to 1e-9 and 1e12, build through ``batch.py build``; each ``--mesh`` output (read
back in float64) matches the input surface to the same relative Chamfer distance as the
build of the same shape at the origin, the ``.npz`` carries the origin and ``info``
shows it.  The same TetraQuad given an origin 1e11 / 1e12 away renders (``batch.py
render``, GPU on llvmpipe) like the one at the origin seen from a camera moved by the
offset, and like the CPU reference (core.raycast) of the far one; its ``.blend`` keeps
it exactly through save and reopen.  A file without the ``origin`` key reads as
origin 0.

Blender: the origin survives save / reopen, undo and linked duplicates; *Convert to
Mesh* puts it into the new object's transform and keeps the shape; *Export* writes it
(``.npz``) or adds it (float64 PLY); *Render Screenshot* frames and draws a far object.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

import bpy

from tetraquads import storage
from tetraquads.core import quadric
from tetraquads.core.camera import frame_bounds, pixel_rays, save_camera, window_depth
from tetraquads.core.io import load_geometry, load_npz, save_npz
from tetraquads.core.raycast import raycast
from tetraquads.core.tetraquad import TetraQuad, constant_tetraquad

FAST = ["--samples", "3000", "--resolution", "0.12", "--seed", "1"]
#: offsets along a direction that is not an axis, and scales, of the command-line builds
OFFSETS = (1e6, 1e9, 1e11, 1e12)
SCALES = (1e-9, 1e12)
DIRECTION = np.array([1.0, -0.6, 0.3])
#: a far build's Chamfer distance may exceed the origin's by this factor and this share
#: of the diagonal (two builds of one shape differ: far from the origin its samples round differently)
CHAMFER_FACTOR, CHAMFER_SLACK = 1.5, 5e-5
SIZE = 96


def lumpy():
    """A closed, star-shaped surface without symmetry: an icosphere whose radius varies
    smoothly with direction (odd and even terms in x, y, z)."""
    s = trimesh.creation.icosphere(subdivisions=4)
    x, y, z = s.vertices.T
    r = 1.0 + 0.22 * x + 0.15 * np.sin(2.5 * y + 0.4) * np.cos(1.7 * z) + 0.12 * z * z - 0.08 * x * y
    return s.vertices * r[:, None], s.faces


SHAPES = {"sphere": lambda: (trimesh.creation.icosphere(subdivisions=4).vertices, trimesh.creation.icosphere(subdivisions=4).faces),
          "lumpy": lumpy}


def write_ply(path, v, f):
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty double x\nproperty double y\n"
            f"property double z\nelement face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"], rec["i"] = 3, f
    path.write_bytes(head.encode() + np.asarray(v, "<f8").tobytes() + rec.tobytes())
    return path


def surface_distance(points, v, f, k=12):
    """Distance of each point to the triangle mesh (v, f): the nearest of the closest
    points on the k triangles whose centroids are nearest (trimesh.triangles)."""
    tri = v[f]
    _, cand = cKDTree(tri.mean(axis=1)).query(points, k=k)
    closest = trimesh.triangles.closest_point(tri[cand.ravel()], np.repeat(points, k, axis=0))
    return np.linalg.norm(closest - np.repeat(points, k, axis=0), axis=1).reshape(-1, k).min(axis=1)


def relative_chamfer(a_v, a_f, b_v, b_f, n=20000):
    """Symmetric mean point-to-surface distance between two meshes (area-uniform
    samples of each against the other's triangles), ÷ the diagonal of the second."""
    pa = trimesh.sample.sample_surface(trimesh.Trimesh(a_v, a_f, process=False), n, seed=1)[0]
    pb = trimesh.sample.sample_surface(trimesh.Trimesh(b_v, b_f, process=False), n, seed=2)[0]
    d = 0.5 * (surface_distance(pa, b_v, b_f).mean() + surface_distance(pb, a_v, a_f).mean())
    return float(d / np.linalg.norm(b_v.max(0) - b_v.min(0)))


def transform_cases():
    cases = [("origin", 1.0, 0.0)]
    cases += [(f"offset {o:.0e}", 1.0, o) for o in OFFSETS]
    cases += [(f"scale {s:.0e}", s, 0.0) for s in SCALES]
    return cases


@pytest.fixture(scope="module")
def far_builds(tmp_path_factory, batch_many):
    """Every shape × transform built through the command line (one driver process)."""
    folder = tmp_path_factory.mktemp("far")
    argvs, index = [], []
    for shape, make in SHAPES.items():
        v, f = make()
        for label, scale, offset in transform_cases():
            stem = f"{shape}_{len(index)}"
            src = write_ply(folder / f"{stem}.ply", v * scale + offset * DIRECTION, f)
            argvs.append(["build", src, "--tetraquad", folder / f"{stem}.npz", "--mesh", folder / f"{stem}_mesh.ply", *FAST])
            index.append((shape, label, scale, offset, stem))
    argvs.append(["info", folder / f"{index[4][4]}.npz"])  # the sphere 1e12 away
    results = batch_many(argvs, cwd=folder)
    return folder, index, results


def test_far_and_extreme_builds_keep_the_surface(far_builds, capsys):
    folder, index, results = far_builds
    rows, chamfer = [], {}
    for (shape, label, scale, offset, stem), result in zip(index, results):
        assert result["status"] == 0, (shape, label, result["stderr"][-1500:])
        assert "warning" not in result["stderr"], (shape, label, result["stderr"][-800:])
        v, f = SHAPES[shape]()
        mesh = load_geometry(folder / f"{stem}_mesh.ply")
        assert mesh.vertices.dtype == np.float64
        local = (mesh.vertices - offset * DIRECTION) / scale  # back to the shape's own frame
        chamfer[shape, label] = relative_chamfer(local, mesh.faces, v, f)
        tq = load_npz(folder / f"{stem}.npz").tetraquad
        far = offset > 1e3 * 4.0  # the build's fold distance: 1000 diagonals of about 4
        assert tq.has_origin == far, (shape, label, tq.origin)
        if far:
            np.testing.assert_allclose(tq.origin, offset * DIRECTION, rtol=0, atol=0.2)
            assert np.abs(tq.vertices).max() < np.linalg.norm(v.max(0) - v.min(0))  # the local frame
        rows.append(f"{shape:7s} {label:13s} relative Chamfer {chamfer[shape, label]:.3e}")
    with capsys.disabled():
        print("\n[far from the origin] --mesh against the input surface:\n  " + "\n  ".join(rows))
    for shape, label, *_ in index:
        base = chamfer[shape, "origin"]
        assert base < 2e-3, (shape, base)
        assert chamfer[shape, label] <= CHAMFER_FACTOR * base + CHAMFER_SLACK, (shape, label, chamfer[shape, label], base)
    info = results[-1]
    assert info["status"] == 0, info["stderr"]
    line = next(ln for ln in info["stdout"].splitlines() if ln.strip().startswith("origin"))
    origin = [float(x) for x in line.split("[")[1].split("]")[0].split(",")]
    np.testing.assert_array_equal(origin, load_npz(folder / f"{index[4][4]}.npz").tetraquad.origin)


# ---------------------------------------------------------------------------------------
# rendering and storing one TetraQuad at the origin and far from it


@pytest.fixture(scope="module")
def sphere_tq():
    return constant_tetraquad(quadric.sphere((0.05, -0.1, 0.02), 0.6), n=5, jitter=0.15, seed=2)


def far_copy(tq, origin):
    return TetraQuad(tq.vertices, tq.tets, tq.quadrics, {"note": "far"}, np.asarray(origin, dtype=np.float64))


def moved(view, origin):
    """The view of a camera moved by ``origin``: world p ↦ view (p − origin)."""
    T = np.eye(4)
    T[:3, 3] = -np.asarray(origin, dtype=np.float64)
    return view @ T


def assert_same_depth(a, b, label, rounding=0.0):
    """Two depth images agree (coverage, median and 99th percentile of the window-depth
    difference) to the GPU's float32 and to ``rounding``: the float64 spacing of the
    camera's position when the two views differ by a move 1e12 long (1.2e-4 there)."""
    hit_a, hit_b = a < 1.0, b < 1.0
    assert hit_a.sum() > 0.04 * a.size, label
    assert float((hit_a != hit_b).mean()) <= 0.005, (label, float((hit_a != hit_b).mean()))
    both = hit_a & hit_b
    err = np.abs(a[both].astype(np.float64) - b[both])
    median, p99 = np.median(err), np.percentile(err, 99)
    assert median <= 1e-5 + 0.5 * rounding and p99 <= 1e-4 + rounding, (label, median, p99)


@pytest.mark.gpu
@pytest.mark.parametrize("offset", [1e11, 1e12])
def test_the_command_line_renders_a_far_tetraquad_like_the_one_at_the_origin(tmp_path, batch_many, sphere_tq, offset):
    origin = offset * DIRECTION
    far = far_copy(sphere_tq, origin)
    save_npz(tmp_path / "near.npz", sphere_tq)
    save_npz(tmp_path / "far.npz", far)
    view, projection = frame_bounds(*sphere_tq.bounds(), aspect=1.0, margin=0.8)
    save_camera(tmp_path / "near_cam.npz", view, projection)
    save_camera(tmp_path / "far_cam.npz", moved(view, origin), projection)
    res = ["--resolution", str(SIZE), str(SIZE)]
    storage.create_tetraquad_object(bpy.context, far, "Far")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "far.blend"))
    results = batch_many([
        ["render", tmp_path / "far.blend", "--image", tmp_path / "blend.png", "--depth", tmp_path / "blend_d.npz",
         "--camera", tmp_path / "far_cam.npz", *res],
        ["render", tmp_path / "near.npz", "--image", tmp_path / "near.png", "--depth", tmp_path / "near_d.npz",
         "--camera", tmp_path / "near_cam.npz", *res],
        ["render", tmp_path / "far.npz", "--image", tmp_path / "far.png", "--depth", tmp_path / "far_d.npz",
         "--camera", tmp_path / "far_cam.npz", *res],
        ["render", tmp_path / "far.npz", "--image", tmp_path / "auto.png", "--depth", tmp_path / "auto_d.npz", *res],
    ], cwd=tmp_path)
    for result in results:
        assert result["status"] == 0, result["stderr"][-1500:]
    near_depth = np.load(tmp_path / "near_d.npz")["depth"]
    with np.load(tmp_path / "far_d.npz") as z:
        far_depth, V, P = z["depth"], z["view_matrix"], z["projection_matrix"]
    assert_same_depth(far_depth, near_depth, "far vs at the origin, camera moved", np.spacing(offset))
    # the .blend holding it (its mesh's origin) draws the same
    assert_same_depth(np.load(tmp_path / "blend_d.npz")["depth"], far_depth, "far .blend vs far .npz")
    ref = raycast(far, V, P, SIZE, SIZE)  # the CPU reference of the far TetraQuad itself
    assert_same_depth(far_depth, np.where(ref.hit, ref.depth, 1.0).astype(np.float32), "far vs CPU reference")
    # the automatic framing finds the far object from its float64 bounds
    with np.load(tmp_path / "auto_d.npz") as z:
        auto, Va, Pa = z["depth"], z["view_matrix"], z["projection_matrix"]
    ref = raycast(far, Va, Pa, SIZE, SIZE)
    assert ref.hit.mean() > 0.04  # the sphere in the middle of its tets' box
    assert_same_depth(auto, np.where(ref.hit, ref.depth, 1.0).astype(np.float32), "auto-framed far vs CPU reference")


def test_a_far_build_saves_a_blend_that_reopens_exactly(tmp_path):
    v, f = lumpy()
    src = write_ply(tmp_path / "far.ply", v + 1e11 * DIRECTION, f)
    import subprocess
    import sys
    from pathlib import Path

    batch = Path(__file__).resolve().parents[2] / "batch.py"
    proc = subprocess.run([sys.executable, str(batch), "build", str(src), "--tetraquad", str(tmp_path / "far.npz"),
                           "--blend", str(tmp_path / "far.blend"), *FAST], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-1500:]
    tq = load_npz(tmp_path / "far.npz").tetraquad
    assert tq.has_origin
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "far.blend"))
    obj = next(o for o in bpy.data.objects if storage.is_tetraquad(o))
    back = storage.object_to_tetraquad(obj)
    np.testing.assert_array_equal(back.origin, tq.origin)
    np.testing.assert_array_equal(back.vertices, tq.vertices)
    np.testing.assert_array_equal(back.quadrics, tq.quadrics)
    np.testing.assert_array_equal(back.tets, tq.tets)


# ---------------------------------------------------------------------------------------
# Blender


def far_object(tq, origin, name="Far", matrix=None):
    obj = storage.create_tetraquad_object(bpy.context, far_copy(tq, origin), name, matrix_world=matrix)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    return obj


def test_storage_keeps_the_origin_through_save_reopen_undo_and_duplicates(tmp_path, sphere_tq):
    origin = 1e12 * DIRECTION
    obj = far_object(sphere_tq, origin)
    mesh = obj.data
    co = np.empty(3 * len(mesh.vertices), dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    # Blender's own view of the mesh is in object space (float32 of origin + vertex)
    np.testing.assert_array_equal(co.reshape(-1, 3), (sphere_tq.vertices + origin).astype(np.float32))
    lo, hi = storage.object_bounds(obj)
    np.testing.assert_array_equal(lo, sphere_tq.vertices.min(0) + origin)
    duplicate = bpy.data.objects.new("Twin", mesh)  # a linked duplicate: the same mesh, moved
    bpy.context.scene.collection.objects.link(duplicate)
    duplicate.location = (3.0, 0.0, 0.0)
    for o in (obj, duplicate):
        back = storage.object_to_tetraquad(o)
        np.testing.assert_array_equal(back.origin, origin)
        np.testing.assert_array_equal(back.vertices, sphere_tq.vertices)
        np.testing.assert_array_equal(back.quadrics, sphere_tq.quadrics)
    path = tmp_path / "far.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    for name in ("Far", "Twin"):
        back = storage.object_to_tetraquad(bpy.data.objects[name])
        np.testing.assert_array_equal(back.origin, origin)
        np.testing.assert_array_equal(back.vertices, sphere_tq.vertices)
    # undo: a rebuilt TetraQuad without origin replaces it, and undo brings the origin back
    window = bpy.context.window_manager.windows[0]
    with bpy.context.temp_override(window=window, screen=window.screen):
        bpy.ops.ed.undo_push(message="start")
        storage.tetraquad_to_mesh(sphere_tq, mesh=bpy.data.objects["Far"].data)
        bpy.ops.ed.undo_push(message="replaced")
        assert not storage.object_to_tetraquad(bpy.data.objects["Far"]).has_origin
        assert bpy.ops.ed.undo() == {"FINISHED"}
    np.testing.assert_array_equal(storage.object_to_tetraquad(bpy.data.objects["Far"]).origin, origin)


def test_samples_are_kept_relative_to_the_origin(sphere_tq):
    origin = 1e11 * DIRECTION
    obj = far_object(sphere_tq, origin)
    rng = np.random.default_rng(1)
    local = rng.normal(size=(50, 3))
    local *= 0.6 / np.linalg.norm(local, axis=1, keepdims=True)
    samples = local + origin
    storage.set_samples(obj, samples)
    back = storage.get_samples(obj)
    # float32 of the local values (6e-8 at 0.6), not of 1e11 (4096), and one float64
    # rounding at 1e11 on the way back
    assert np.abs(back - samples).max() <= 6e-8 + np.spacing(1e11)


def test_convert_to_mesh_moves_the_origin_into_the_transform(sphere_tq):
    origin = 1e11 * DIRECTION
    far_object(sphere_tq, origin)
    assert bpy.ops.tetraquad.convert_to_mesh() == {"FINISHED"}
    out = bpy.context.active_object
    co = np.empty(3 * len(out.data.vertices), dtype=np.float32)
    out.data.vertices.foreach_get("co", co)
    local = co.reshape(-1, 3).astype(np.float64)
    radius = np.linalg.norm(local - np.array([0.05, -0.1, 0.02]), axis=1)
    assert len(local) > 100 and np.abs(radius - 0.6).max() < 1e-3  # the shape kept in the mesh
    t = np.array(out.matrix_world, dtype=np.float64)[:3, 3]
    np.testing.assert_allclose(t, origin, rtol=1e-7)  # the placement, as float32 holds it


def test_exports_write_the_origin(tmp_path, sphere_tq):
    from tetraquads.core.extract import extract_zero_set

    origin = 1e12 * DIRECTION
    far = far_copy(sphere_tq, origin)
    far_object(sphere_tq, origin)
    assert bpy.ops.tetraquad.export_npz(filepath=str(tmp_path / "out.npz")) == {"FINISHED"}
    back = load_npz(tmp_path / "out.npz").tetraquad
    np.testing.assert_array_equal(back.origin, origin)
    np.testing.assert_array_equal(back.vertices, sphere_tq.vertices)
    assert bpy.ops.tetraquad.export_mesh(filepath=str(tmp_path / "out.ply")) == {"FINISHED"}
    mesh = load_geometry(tmp_path / "out.ply")
    expected, _ = extract_zero_set(far)
    assert len(mesh.vertices) == len(expected)
    np.testing.assert_allclose(mesh.vertices, expected, rtol=0, atol=4 * np.spacing(1e12))
    radius = np.linalg.norm(mesh.vertices - (origin + [0.05, -0.1, 0.02]), axis=1)
    assert np.abs(radius - 0.6).max() < 1e-3 + 4 * np.spacing(1e12)


@pytest.mark.gpu
def test_screenshot_of_a_far_object(gpu_ready, tmp_path, sphere_tq):
    from tetraquads.shaders.offscreen import frame_objects, read_png

    origin = 1e11 * DIRECTION
    obj = far_object(sphere_tq, origin)
    out = tmp_path / "far.png"
    assert bpy.ops.tetraquad.render_screenshot(filepath=str(out), width=SIZE, height=SIZE, use_scene_camera=False) == {"FINISHED"}
    alpha = read_png(out)[..., 3] > 0.5
    view, projection = frame_objects([obj], 1.0)
    ref = raycast(storage.object_to_tetraquad(obj), view, projection, SIZE, SIZE)
    assert ref.hit.mean() > 0.04
    assert float((alpha != ref.hit).mean()) < 0.01


def test_import_of_a_far_mesh_keeps_its_shape_and_builds(tmp_path, capfd):
    """A unit lumpy shape 1e11 away in float32 would collapse to a few points; the mesh
    is kept relative to its centre and the object's location carries the offset, so a
    build from it sees the shape (and returns origin 0 in that object's space)."""
    from tetraquads.core.io import write_mesh

    v, f = lumpy()
    offset = 1e11 * DIRECTION
    write_mesh(tmp_path / "far.ply", v + offset, f, "ply")
    assert bpy.ops.tetraquad.import_file(filepath=str(tmp_path / "far.ply")) == {"FINISHED"}
    printed = capfd.readouterr()
    assert "too far for Blender's float32" in printed.out + printed.err
    obj = bpy.data.objects["far"]
    co = np.empty(3 * len(obj.data.vertices), dtype=np.float32)
    obj.data.vertices.foreach_get("co", co)
    centre = 0.5 * (v.min(0) + v.max(0))
    # the file's shape relative to its box centre: float32 of values near 1 (and the
    # file's own rounding at 1e11)
    expected = (v + offset) - (offset + centre)
    assert np.abs(co.reshape(-1, 3) - expected).max() < 1e-6 + 2 * np.spacing(1e11)
    np.testing.assert_allclose(np.array(obj.location), offset + centre, rtol=1e-7)
    s = obj.tetraquad_build
    s.samples, s.resolution, s.seed = 3000, 0.12, 1
    assert bpy.ops.tetraquad.build() == {"FINISHED"}
    built = bpy.context.active_object
    tq = storage.object_to_tetraquad(built)
    assert not tq.has_origin and np.abs(tq.vertices).max() < 4.0
    np.testing.assert_array_equal(np.array(built.matrix_world), np.array(obj.matrix_world))


def test_build_and_rebuild_of_a_mesh_far_from_its_object_origin():
    """A source whose mesh lies 2900 of its diagonals from its object's origin (what
    float32 still holds: steps of 0.06 on a 200-unit sphere 1e6 away): Build and Rebuild
    store a TetraQuad with an origin, and its zero set is the sphere."""
    from tetraquads.core.extract import extract_zero_set

    sphere = trimesh.creation.icosphere(subdivisions=3)
    centre = np.array([1e6, -2e5, 3e5])
    mesh = bpy.data.meshes.new("FarSphere")
    mesh.from_pydata((sphere.vertices * 100.0 + centre).tolist(), [], sphere.faces.tolist())
    src = bpy.data.objects.new("FarSphere", mesh)
    bpy.context.scene.collection.objects.link(src)
    bpy.context.view_layer.objects.active = src
    src.select_set(True)
    s = src.tetraquad_build
    s.samples, s.resolution, s.seed = 3000, 0.12, 1
    assert bpy.ops.tetraquad.build() == {"FINISHED"}
    built = bpy.context.active_object
    for step in ("build", "rebuild"):
        tq = storage.object_to_tetraquad(built)
        assert tq.has_origin, step
        np.testing.assert_allclose(tq.origin, centre, rtol=0, atol=10.0)
        v, _ = extract_zero_set(tq)
        radius = np.linalg.norm(v - centre, axis=1)
        assert np.abs(radius - 100.0).max() < 3.0, step  # a fraction of the resolution (41)
        if step == "build":
            assert bpy.ops.tetraquad.rebuild() == {"FINISHED"}
