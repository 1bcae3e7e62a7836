"""File > Import / Export operators through bpy.ops: every format, exact .npz round
trip, estimated normals with a warning, and bad files that leave the scene unchanged."""

from __future__ import annotations

import zipfile

import bpy
import numpy as np
import pytest
import trimesh

from tetraquads import storage
from tetraquads.core import quadric
from tetraquads.core.io import load_npz, save_npz
from tetraquads.core.tetraquad import TetraQuad, constant_tetraquad, tet_grid
from tetraquads.operators.import_export import NORMAL_ATTRIBUTE

BOX_EXTENTS = (1.0, 2.0, 3.0)


# ---------------------------------------------------------------------------------------
# helpers


def scene_state() -> tuple:
    """Everything an operator failure must leave untouched."""
    return (
        sorted(o.name for o in bpy.data.objects),
        sorted(m.name for m in bpy.data.meshes),
        sorted(o.name for o in bpy.context.scene.collection.all_objects),
    )


def mesh_arrays(obj):
    mesh = obj.data
    co = np.empty(3 * len(mesh.vertices), dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64), len(mesh.polygons)


def point_normals(obj) -> np.ndarray:
    attr = obj.data.attributes[NORMAL_ATTRIBUTE]
    assert (attr.data_type, attr.domain) == ("FLOAT_VECTOR", "POINT")
    out = np.empty(3 * len(attr.data), dtype=np.float32)
    attr.data.foreach_get("vector", out)
    return out.reshape(-1, 3).astype(np.float64)


def sphere_points(rng, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    p = rng.normal(size=(n, 3))
    nrm = p / np.linalg.norm(p, axis=1, keepdims=True)
    return 2.0 * nrm + np.array([0.5, -0.25, 1.0]), nrm


def write_ply_points(path, points, normals=None, binary=False):
    """A PLY point cloud without faces (with or without nx ny nz)."""
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    data = points if normals is None else np.hstack([points, normals])
    fmt = "binary_little_endian" if binary else "ascii"
    head = f"ply\nformat {fmt} 1.0\nelement vertex {len(points)}\n"
    head += "".join(f"property float {p}\n" for p in props) + "end_header\n"
    with open(path, "wb") as fh:
        fh.write(head.encode())
        if binary:
            fh.write(data.astype("<f4").tobytes())
        else:
            np.savetxt(fh, data, fmt="%.9g")


def random_tetraquad(rng) -> TetraQuad:
    v, t = tet_grid((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 3, jitter=0.2, seed=7)
    a = rng.normal(size=(len(v), 4, 4))
    return TetraQuad(v, t, a + np.swapaxes(a, 1, 2), {"residual": 0.25, "source_object": "Scan"})


def import_file(path):
    return bpy.ops.tetraquad.import_file(filepath=str(path))


# ---------------------------------------------------------------------------------------
# import: meshes


@pytest.mark.parametrize("ext", ["ply", "obj", "off", "stl", "glb"])
def test_import_mesh_formats(tmp_path, ext):
    box = trimesh.creation.box(extents=BOX_EXTENTS)
    path = tmp_path / f"box.{ext}"
    box.export(str(path))
    assert import_file(path) == {"FINISHED"}
    obj = bpy.context.active_object
    assert obj.name == "box" and obj.type == "MESH" and obj.select_get()
    verts, n_faces = mesh_arrays(obj)
    # STL stores a triangle soup, OBJ/GLB may split vertices: all must come back welded
    assert len(verts) == 8 and n_faces == 12
    assert np.allclose(np.sort(np.abs(verts), axis=0), np.full((8, 3), np.array(BOX_EXTENTS) / 2))
    assert all(len(p.vertices) == 3 for p in obj.data.polygons)
    # a closed mesh: every edge shared by two triangles
    assert len(obj.data.edges) == 18
    assert NORMAL_ATTRIBUTE not in obj.data.attributes


def test_import_y_up_file_stands_up(tmp_path):
    tall = trimesh.creation.box(extents=(0.2, 2.0, 0.4))  # tall along the file's Y
    path = tmp_path / "tall.obj"
    tall.export(str(path))
    assert bpy.ops.tetraquad.import_file(filepath=str(path), up_axis="Y") == {"FINISHED"}
    obj = bpy.context.active_object
    verts, _ = mesh_arrays(obj)
    assert np.ptp(verts[:, 1]) == pytest.approx(2.0)  # the data keeps the file's coordinates
    world = np.array([obj.matrix_world @ v.co for v in obj.data.vertices])
    assert np.ptp(world, axis=0) == pytest.approx([0.2, 0.4, 2.0], abs=1e-5)  # tall along Blender's Z


def test_import_ply_mesh_with_normals(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    path = tmp_path / "ball.ply"
    sphere.export(str(path), vertex_normal=True)
    assert b"nx" in path.read_bytes()[:400]
    assert import_file(path) == {"FINISHED"}
    verts, n_faces = mesh_arrays(bpy.context.active_object)
    assert (len(verts), n_faces) == (len(sphere.vertices), len(sphere.faces))


# ---------------------------------------------------------------------------------------
# import: point clouds


@pytest.mark.parametrize("binary", [False, True])
def test_import_ply_point_cloud_with_normals(tmp_path, rng, binary, capfd):
    pts, nrm = sphere_points(rng)
    path = tmp_path / "cloud.ply"
    write_ply_points(path, pts, nrm, binary=binary)
    assert import_file(path) == {"FINISHED"}
    obj = bpy.context.active_object
    verts, n_faces = mesh_arrays(obj)
    assert n_faces == 0 and len(obj.data.edges) == 0
    assert np.allclose(verts, pts, atol=1e-6)
    assert np.allclose(point_normals(obj), nrm, atol=1e-6)
    assert "estimated" not in capfd.readouterr().out


@pytest.mark.parametrize("fmt", ["ply", "ply_binary", "xyz", "pts"])
def test_point_cloud_without_normals_gets_outward_normals_and_a_warning(tmp_path, rng, fmt, capfd):
    pts, nrm = sphere_points(rng)
    if fmt.startswith("ply"):
        path = tmp_path / "bare.ply"
        write_ply_points(path, pts, None, binary=fmt == "ply_binary")
    elif fmt == "xyz":
        path = tmp_path / "bare.xyz"
        np.savetxt(path, pts)
    else:
        path = tmp_path / "bare.pts"
        path.write_text(f"{len(pts)}\n" + "\n".join(" ".join(f"{c:.9g}" for c in p) for p in pts) + "\n")
    capfd.readouterr()
    assert import_file(path) == {"FINISHED"}
    out = capfd.readouterr().out
    assert "Warning" in out and "no normals" in out
    obj = bpy.context.active_object
    verts, _ = mesh_arrays(obj)
    assert np.allclose(verts, pts, atol=1e-5)
    n = point_normals(obj)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    # PCA normals of a sampled sphere, oriented outward: close to the radial direction
    cos = np.einsum("ij,ij->i", n, nrm)
    assert cos.min() > 0.9


def test_import_xyz_with_normals(tmp_path, rng, capfd):
    pts, nrm = sphere_points(rng)
    path = tmp_path / "cloud.xyz"
    np.savetxt(path, np.hstack([pts, nrm * 3.0]))  # unnormalised in the file
    assert import_file(path) == {"FINISHED"}
    assert "no normals" not in capfd.readouterr().out
    assert np.allclose(point_normals(bpy.context.active_object), nrm, atol=1e-6)


# ---------------------------------------------------------------------------------------
# npz


def test_import_npz_and_export_reimports_identically(tmp_path, rng):
    tq = random_tetraquad(rng)
    src = tmp_path / "model.npz"
    save_npz(src, tq)
    assert import_file(src) == {"FINISHED"}
    obj = bpy.context.active_object
    assert obj.name == "model" and storage.is_tetraquad(obj) and obj.hide_render

    out = tmp_path / "again.npz"
    assert bpy.ops.tetraquad.export_npz(filepath=str(out)) == {"FINISHED"}
    back = load_npz(out).tetraquad
    assert np.array_equal(back.vertices, tq.vertices)
    assert np.array_equal(back.tets, tq.tets)
    assert np.array_equal(back.quadrics, tq.quadrics)
    assert back.metadata == tq.metadata

    assert import_file(out) == {"FINISHED"}
    again = storage.object_to_tetraquad(bpy.context.active_object)
    assert bpy.context.active_object.name == "again"
    assert np.array_equal(again.vertices, tq.vertices) and np.array_equal(again.quadrics, tq.quadrics)
    assert not list(tmp_path.glob("*.part*"))


def test_export_npz_adds_extension(tmp_path, rng):
    storage.create_tetraquad_object(bpy.context, random_tetraquad(rng), "TQ")
    bpy.context.view_layer.objects.active = bpy.data.objects["TQ"]
    assert bpy.ops.tetraquad.export_npz(filepath=str(tmp_path / "noext")) == {"FINISHED"}
    assert (tmp_path / "noext.npz").is_file()


@pytest.mark.parametrize("ext", ["ply", "obj"])
def test_export_mesh_writes_the_zero_set(tmp_path, ext):
    tq = constant_tetraquad(quadric.sphere((0.1, 0.0, -0.1), 0.7), n=6)
    obj = storage.create_tetraquad_object(bpy.context, tq, "Ball")
    bpy.context.view_layer.objects.active = obj
    path = tmp_path / f"ball.{ext}"
    assert bpy.ops.tetraquad.export_mesh(filepath=str(path)) == {"FINISHED"}
    mesh = trimesh.load(str(path), process=False, force="mesh")
    assert len(mesh.faces) > 100
    r = np.linalg.norm(np.asarray(mesh.vertices) - [0.1, 0.0, -0.1], axis=1)
    assert np.abs(r - 0.7).max() < 1e-6  # a constant sphere quadric: exact surface


def test_export_mesh_world_space(tmp_path):
    tq = constant_tetraquad(quadric.sphere((0.0, 0.0, 0.0), 0.5), n=4)
    obj = storage.create_tetraquad_object(bpy.context, tq, "Ball", matrix_world=np.array(
        [[2.0, 0, 0, 5.0], [0, 2.0, 0, 0], [0, 0, 2.0, 0], [0, 0, 0, 1]]))
    bpy.context.view_layer.objects.active = obj
    path = tmp_path / "world.ply"
    assert bpy.ops.tetraquad.export_mesh(filepath=str(path), use_world_space=True) == {"FINISHED"}
    v = np.asarray(trimesh.load(str(path), process=False).vertices)
    assert np.abs(np.linalg.norm(v - [5.0, 0, 0], axis=1) - 1.0).max() < 1e-5


# ---------------------------------------------------------------------------------------
# failures: one line, CANCELLED, scene unchanged


def _bad_files(tmp_path, rng):
    files = {}
    files["garbage.ply"] = b"this is not a ply file\n"
    files["garbage.obj"] = bytes(rng.integers(0, 256, 300, dtype=np.uint8))
    files["garbage.stl"] = b"solid x\nfacet normal oops\n"
    files["garbage.glb"] = b"glTF\x02\x00\x00\x00garbage"
    files["garbage.off"] = b"OFF\n3 1 0\n0 0 0\n1 1\n"
    files["words.xyz"] = b"one two three\nfour five six\n"
    files["empty.xyz"] = b""
    files["two.xyz"] = b"0 0 0\n1 1 1\n"
    files["nan.xyz"] = b"0 0 0\nnan 1 1\n1 0 0\n0 1 0\n"
    files["notzip.npz"] = b"PK\x03\x04 not really a zip"
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    good = tmp_path / "good.npz"
    save_npz(good, random_tetraquad(rng))
    data = good.read_bytes()
    (tmp_path / "truncated.npz").write_bytes(data[: len(data) // 2])
    with zipfile.ZipFile(tmp_path / "missing.npz", "w") as zf:
        zf.writestr("vertices.npy", b"")
    np.savez(tmp_path / "nan.npz", vertices=np.full((4, 3), np.nan), tets=np.array([[0, 1, 2, 3]]), quadrics=np.zeros((4, 10)))
    (tmp_path / "unknown.foo").write_bytes(b"x")
    return sorted(p.name for p in tmp_path.iterdir() if p.name != "good.npz") + ["does_not_exist.ply"]


def test_bad_files_fail_with_one_line_and_leave_the_scene(tmp_path, rng):
    bpy.ops.mesh.primitive_cube_add()
    names = _bad_files(tmp_path, rng)
    assert len(names) == 15
    for name in names:
        before = scene_state()
        with pytest.raises(RuntimeError) as info:
            import_file(tmp_path / name)
        msg = str(info.value).strip()
        assert msg.startswith("Error: ") and "\n" not in msg, (name, msg)
        assert name in msg or name.rpartition(".")[0] in msg, (name, msg)
        assert scene_state() == before, name
        assert not [m for m in bpy.data.meshes if m.users == 0], name


def test_export_mesh_rejects_other_extensions(tmp_path):
    tq = constant_tetraquad(quadric.sphere((0.0, 0.0, 0.0), 0.5), n=3)
    bpy.context.view_layer.objects.active = storage.create_tetraquad_object(bpy.context, tq, "Ball")
    with pytest.raises(RuntimeError, match="ply or .obj"):
        bpy.ops.tetraquad.export_mesh(filepath=str(tmp_path / "ball.stl"))
    assert not list(tmp_path.iterdir())


def test_export_into_missing_folder_fails(tmp_path, rng):
    bpy.context.view_layer.objects.active = storage.create_tetraquad_object(bpy.context, random_tetraquad(rng), "TQ")
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.tetraquad.export_npz(filepath=str(tmp_path / "nope" / "x.npz"))


def test_export_of_empty_zero_set_fails(tmp_path):
    tq = constant_tetraquad(quadric.sphere((0.0, 0.0, 0.0), 10.0), n=2)  # C < 0 everywhere
    bpy.context.view_layer.objects.active = storage.create_tetraquad_object(bpy.context, tq, "Inside")
    with pytest.raises(RuntimeError, match="empty"):
        bpy.ops.tetraquad.export_mesh(filepath=str(tmp_path / "x.ply"))
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("op", ["export_npz", "export_mesh"])
def test_export_polls(op):
    operator = getattr(bpy.ops.tetraquad, op)
    bpy.context.view_layer.objects.active = None
    assert not operator.poll()
    with pytest.raises(RuntimeError, match="No active object"):
        operator(filepath="/tmp/never.npz")
    bpy.ops.mesh.primitive_cube_add()
    assert not operator.poll()
    with pytest.raises(RuntimeError, match="not a TetraQuad"):
        operator(filepath="/tmp/never.npz")


def test_operators_are_in_the_file_menus():
    imports = [f.__name__ for f in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()]
    exports = [f.__name__ for f in bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()]
    assert "menu_import" in imports and "menu_export" in exports
    glob = bpy.ops.tetraquad.import_file.get_rna_type().properties["filter_glob"].default
    assert set(glob.split(";")) == {"*.npz", "*.ply", "*.obj", "*.off", "*.stl", "*.glb", "*.xyz", "*.pts"}


def test_import_several_files_at_once(tmp_path, rng):
    pts, nrm = sphere_points(rng)
    np.savetxt(tmp_path / "a.xyz", np.hstack([pts, nrm]))
    save_npz(tmp_path / "b.npz", random_tetraquad(rng))
    files = [{"name": "a.xyz"}, {"name": "b.npz"}]
    assert bpy.ops.tetraquad.import_file(directory=str(tmp_path), files=files) == {"FINISHED"}
    assert {"a", "b"} <= set(bpy.data.objects.keys())
    assert storage.is_tetraquad(bpy.data.objects["b"]) and not storage.is_tetraquad(bpy.data.objects["a"])
    assert bpy.data.objects["a"].select_get() and bpy.data.objects["b"].select_get()


def test_several_files_are_all_or_nothing(tmp_path, rng):
    save_npz(tmp_path / "good.npz", random_tetraquad(rng))
    (tmp_path / "bad.npz").write_bytes(b"nope")
    before = scene_state()
    with pytest.raises(RuntimeError, match="bad.npz"):
        bpy.ops.tetraquad.import_file(directory=str(tmp_path), files=[{"name": "good.npz"}, {"name": "bad.npz"}])
    assert scene_state() == before
    assert not [m for m in bpy.data.meshes if m.users == 0]


def test_drag_and_drop_handler_is_registered():
    handler = bpy.types.TETRAQUAD_FH_import
    assert handler.bl_import_operator == "tetraquad.import_file"
    assert set(handler.bl_file_extensions.split(";")) == {".npz", ".xyz", ".pts"}
