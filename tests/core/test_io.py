"""core.io: the .npz format (exact round trip; every damaged or hostile file gives a
one-line error naming the problem) and load_geometry on meshes and point clouds."""

from __future__ import annotations

import json
import re
import zipfile

import numpy as np
import pytest

from tetraquads.core import io
from tetraquads.core import quadric as q
from tetraquads.core.errors import FormatError, TetraQuadError
from tetraquads.core.tetraquad import TetraQuad, tet_grid

trimesh = pytest.importorskip("trimesh")


@pytest.fixture
def tq(rng):
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 2, jitter=0.2, seed=2)
    A = rng.normal(size=(len(v), 4, 4))
    return TetraQuad(v, t, 0.5 * (A + np.swapaxes(A, 1, 2)), {"method": "local", "residual": 1.5e-4})


def raises(message):
    return pytest.raises(FormatError, match=re.escape(message))


def one_line(exc_info):
    assert "\n" not in str(exc_info.value)


def refused(path, message):
    """load_npz refuses ``path`` with a one-line FormatError containing ``message``;
    returns the exception info."""
    with raises(message) as e:
        io.load_npz(path)
    one_line(e)
    return e


def write_npz(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def good_arrays(tq):
    return {"vertices": tq.vertices, "tets": tq.tets, "quadrics": tq.packed_quadrics()}


# -- .npz round trip ------------------------------------------------------------------


def test_round_trip_is_exact(tmp_path, tq, rng):
    samples, normals = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    path = tmp_path / "a.npz"
    io.save_npz(path, tq, samples, normals)
    got = io.load_npz(path)
    np.testing.assert_array_equal(got.tetraquad.vertices, tq.vertices)
    np.testing.assert_array_equal(got.tetraquad.tets, tq.tets)
    np.testing.assert_array_equal(got.tetraquad.quadrics, tq.quadrics)
    assert got.tetraquad.metadata == tq.metadata
    np.testing.assert_array_equal(got.samples, samples)
    np.testing.assert_array_equal(got.normals, normals)
    assert not list(tmp_path.glob("*.part"))  # atomic write leaves no temporary file


def test_file_layout_is_the_documented_one(tmp_path, tq):
    path = tmp_path / "a.npz"
    io.save_npz(path, tq)
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) == {"vertices", "tets", "quadrics", "metadata"}
        assert z["vertices"].dtype == np.float64 and z["vertices"].shape == (tq.n_vertices, 3)
        assert z["tets"].dtype == np.int64 and z["tets"].shape == (tq.n_tets, 4)
        assert z["quadrics"].shape == (tq.n_vertices, 10)
        np.testing.assert_array_equal(q.unpack(z["quadrics"]), tq.quadrics)
        assert json.loads(str(z["metadata"])) == tq.metadata
    got = io.load_npz(path)
    assert got.samples is None and got.normals is None


def test_reader_accepts_full_matrices_and_no_metadata(tmp_path, tq):
    path = write_npz(tmp_path / "m.npz", vertices=tq.vertices, tets=tq.tets, quadrics=tq.quadrics)
    got = io.load_npz(path).tetraquad
    np.testing.assert_array_equal(got.quadrics, tq.quadrics)
    assert got.metadata == {}


# -- bad .npz files -------------------------------------------------------------------


def test_missing_file_and_directory(tmp_path):
    refused(tmp_path / "nope.npz", "nope.npz: file not found")
    with raises(f"{tmp_path.name}: not a file"):
        io.load_npz(tmp_path)


@pytest.mark.parametrize("content", [b"", b"hello, I am text\n", bytes(range(256)) * 4])
def test_not_a_zip(tmp_path, content):
    path = tmp_path / "x.npz"
    path.write_bytes(content)
    refused(path, "x.npz: not a TetraQuad .npz file (not a zip archive)")


def test_truncated_file(tmp_path, tq):
    path = tmp_path / "t.npz"
    io.save_npz(path, tq)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    refused(path, "t.npz: damaged or truncated file")


def test_corrupted_member(tmp_path, tq):
    path = tmp_path / "c.npz"
    io.save_npz(path, tq)
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("tets.npy")
    data = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + 8  # inside the compressed data
    for k in range(start, start + 40):
        data[k] ^= 0xA5
    path.write_bytes(bytes(data))
    with pytest.raises(FormatError, match=r"c\.npz: damaged (or truncated file|archive \(bad CRC in member tets\.npy\))") as e:
        io.load_npz(path)
    one_line(e)


def test_bad_crc_is_named(tmp_path, tq):
    # an uncompressed archive with one flipped data byte: inflates fine, CRC fails
    path = write_npz(tmp_path / "crc.npz", **good_arrays(tq))
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("vertices.npy")
    data = bytearray(path.read_bytes())
    data[info.header_offset + 30 + len(info.filename) + info.file_size - 3] ^= 0xFF
    path.write_bytes(bytes(data))
    with raises("crc.npz: damaged archive (bad CRC in member vertices.npy)"):
        io.load_npz(path)


@pytest.mark.parametrize("drop", ["vertices", "tets", "quadrics"])
def test_missing_key(tmp_path, tq, drop):
    arrays = good_arrays(tq)
    del arrays[drop]
    path = write_npz(tmp_path / "k.npz", **arrays)
    refused(path, f"k.npz: missing key(s) {drop} (found: ")


def test_object_array_is_refused(tmp_path, tq):
    arrays = good_arrays(tq)
    arrays["vertices"] = np.array([object()] * 3, dtype=object)
    path = tmp_path / "p.npz"
    with open(path, "wb") as fh:
        np.savez(fh, **arrays, allow_pickle=True)
    with raises("p.npz: contains object arrays (pickled data), refusing to load"):
        io.load_npz(path)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("vertices", lambda tq: tq.vertices[:, :2], "vertices must have shape (N, 3), got (27, 2)"),
        ("tets", lambda tq: tq.tets[:, :3], "tets must have shape (M, 4), got (48, 3)"),
        ("quadrics", lambda tq: tq.packed_quadrics()[:, :9], "quadrics must have shape (N, 10) or (N, 4, 4), got (27, 9)"),
        ("quadrics", lambda tq: tq.packed_quadrics()[:5], "quadrics must have one entry per vertex: 5 quadrics for 27 vertices"),
        ("quadrics", lambda tq: tq.packed_quadrics().astype(complex), "quadrics must be real numbers, got dtype complex128"),
        ("tets", lambda tq: np.where(tq.tets == 5, 99, tq.tets), "tet vertex indices out of range"),
        ("tets", lambda tq: tq.tets[:, [1, 0, 2, 3]], "48 tets are inverted (negative volume"),
    ],
)
def test_bad_arrays(tmp_path, tq, key, value, message):
    arrays = good_arrays(tq)
    arrays[key] = value(tq)
    path = write_npz(tmp_path / "s.npz", **arrays)
    e = refused(path, f"s.npz: {message}")
    assert isinstance(e.value, TetraQuadError)


@pytest.mark.parametrize("key", ["vertices", "quadrics"])
def test_nan_values(tmp_path, tq, key):
    arrays = good_arrays(tq)
    a = arrays[key].copy()
    a[3, 0] = np.nan
    arrays[key] = a
    path = write_npz(tmp_path / "n.npz", **arrays)
    with raises(f"n.npz: {key} contain NaN or infinite values"):
        io.load_npz(path)


@pytest.mark.parametrize("meta", ["{not json", "[1, 2, 3]", "42"])
def test_metadata_not_a_json_object(tmp_path, tq, meta):
    path = write_npz(tmp_path / "j.npz", **good_arrays(tq), metadata=np.array(meta))
    refused(path, "j.npz: metadata is not a JSON object")


def test_bad_samples_and_normals(tmp_path, tq, rng):
    path = write_npz(tmp_path / "a.npz", **good_arrays(tq), samples=rng.normal(size=(4, 2)))
    with raises("a.npz: samples must be a real (S, 3) array, got (4, 2)"):
        io.load_npz(path)
    s = rng.normal(size=(4, 3))
    s[1, 1] = np.inf
    path = write_npz(tmp_path / "b.npz", **good_arrays(tq), samples=s)
    with raises("b.npz: samples contain NaN or infinite values"):
        io.load_npz(path)
    path = write_npz(tmp_path / "c.npz", **good_arrays(tq), samples=rng.normal(size=(4, 3)), normals=rng.normal(size=(5, 3)))
    with raises("c.npz: 4 samples but 5 normals"):
        io.load_npz(path)


def test_oversized_archive_is_refused(tmp_path, tq, monkeypatch):
    path = tmp_path / "big.npz"
    io.save_npz(path, tq)
    monkeypatch.setattr(io, "MAX_UNPACKED_BYTES", 100)
    with raises("big.npz: archive would unpack to"):
        io.load_npz(path)


# -- load_geometry --------------------------------------------------------------------


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "off", "glb"])
def test_mesh_formats(tmp_path, ext):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
    path = tmp_path / f"sphere.{ext}"
    mesh.export(path)
    g = io.load_geometry(path)
    assert not g.is_point_cloud
    assert g.vertices.dtype == np.float64 and g.faces.dtype == np.int64
    assert g.vertices.shape == mesh.vertices.shape and g.faces.shape == mesh.faces.shape
    np.testing.assert_allclose(np.linalg.norm(g.vertices, axis=1), 0.7, rtol=1e-5)
    loaded = trimesh.Trimesh(g.vertices, g.faces, process=False)
    assert loaded.is_watertight
    np.testing.assert_allclose(loaded.volume, mesh.volume, rtol=1e-5)


CUBE_WITH_SEAMS = """\
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
v 1 0 1
v 1 1 1
v 0 1 1
vt 0 0
vt 1 0
vt 1 1
vt 0 1
f 1/1 4/2 3/3
f 1/1 3/3 2/4
f 5/1 6/2 7/3
f 5/1 7/3 8/4
f 1/1 2/2 6/3
f 1/1 6/3 5/4
f 2/1 3/2 7/3
f 2/1 7/3 6/4
f 3/1 4/2 8/3
f 3/1 8/3 7/4
f 4/1 1/2 5/3
f 4/1 5/3 8/4
"""


def test_obj_with_uv_seams_merges_to_watertight(tmp_path):
    path = tmp_path / "cube.obj"
    path.write_text(CUBE_WITH_SEAMS)
    raw = trimesh.load(path, process=False, skip_materials=True)
    split = trimesh.Trimesh(np.asarray(raw.vertices), np.asarray(raw.faces), process=False)
    assert len(split.vertices) > 8 and not split.is_watertight  # the seams split vertices
    g = io.load_geometry(path)
    assert g.vertices.shape == (8, 3) and g.faces.shape == (12, 3)
    mesh = trimesh.Trimesh(g.vertices, g.faces, process=False)
    assert mesh.is_watertight
    np.testing.assert_allclose(abs(mesh.volume), 1.0)


def test_xyz_and_pts_point_clouds(tmp_path, rng):
    p = rng.normal(size=(30, 3))
    n = rng.normal(size=(30, 3))
    path = tmp_path / "cloud.xyz"
    np.savetxt(path, np.hstack([p, n]))
    g = io.load_geometry(path)
    assert g.is_point_cloud
    np.testing.assert_allclose(g.vertices, p)
    np.testing.assert_allclose(g.normals, n / np.linalg.norm(n, axis=1, keepdims=True))
    path = tmp_path / "cloud.pts"
    path.write_text("30\n" + "\n".join(" ".join(repr(float(c)) for c in r) for r in p) + "\n")
    g = io.load_geometry(path)
    np.testing.assert_array_equal(g.vertices, p)
    assert g.normals is None


def test_ply_point_cloud(tmp_path, rng):
    p = rng.normal(size=(25, 3))
    path = tmp_path / "cloud.ply"
    trimesh.PointCloud(p).export(path)
    g = io.load_geometry(path)
    assert g.is_point_cloud
    np.testing.assert_allclose(g.vertices, p)


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("empty.obj", "", "empty.obj: contains no geometry"),
        ("empty.xyz", "", "empty.xyz: contains no points"),
        ("words.obj", "hello world\nthis is not a mesh\n", "words.obj: contains no geometry"),
        ("words.ply", "hello world\n", "words.ply: not a readable mesh"),
        ("words.xyz", "a b c\nd e f\n", "words.xyz: not a point cloud (non-numeric values)"),
        ("short.xyz", "0 0\n1 1\n", "short.xyz: each line needs at least x y z"),
        ("nan.obj", "v 0 0 0\nv 1 0 0\nv 0 nan 0\nf 1 2 3\n", "nan.obj: vertex coordinates contain NaN or infinite values"),
        ("inf.xyz", "0 0 0\n1 inf 0\n", "inf.xyz: vertex coordinates contain NaN or infinite values"),
        ("image.png", "x", "image.png: unsupported file type '.png'"),
    ],
)
def test_bad_geometry_files(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_text(content)
    with raises(message) as e:
        io.load_geometry(path)
    one_line(e)


def test_binary_junk_and_missing_geometry_files(tmp_path):
    path = tmp_path / "junk.xyz"
    path.write_bytes(bytes(range(256)))
    with raises("junk.xyz: not a text point cloud (binary data)"):
        io.load_geometry(path)
    with raises("gone.obj: file not found"):
        io.load_geometry(tmp_path / "gone.obj")
    with raises(f"{tmp_path.name}: not a file"):
        io.load_geometry(tmp_path)


# -- the origin ------------------------------------------------------------------------


def test_an_origin_round_trips_and_origin_zero_files_stay_as_they_were(tmp_path, tq):
    far = TetraQuad(tq.vertices, tq.tets, tq.quadrics, tq.metadata, np.array([1e12, -3.5e11, 7.25]))
    io.save_npz(tmp_path / "far.npz", far)
    back = io.load_npz(tmp_path / "far.npz").tetraquad
    np.testing.assert_array_equal(back.origin, far.origin)
    np.testing.assert_array_equal(back.vertices, far.vertices)
    np.testing.assert_array_equal(back.quadrics, far.quadrics)
    with np.load(tmp_path / "far.npz", allow_pickle=False) as z:
        assert z["origin"].dtype == np.float64 and z["origin"].shape == (3,)
    # an origin-0 TetraQuad writes no origin key: readers that predate it read it right
    io.save_npz(tmp_path / "near.npz", tq)
    with np.load(tmp_path / "near.npz", allow_pickle=False) as z:
        assert "origin" not in z.files


def test_a_file_without_an_origin_reads_as_origin_zero(tmp_path, tq):
    path = write_npz(tmp_path / "old.npz", **good_arrays(tq))
    back = io.load_npz(path).tetraquad
    assert not back.has_origin
    np.testing.assert_array_equal(back.vertices, tq.vertices)


@pytest.mark.parametrize("origin, message", [
    (np.zeros(2), "origin must be three real numbers"),
    (np.zeros((1, 3)), "origin must be three real numbers"),
    (np.array([True, False, True]), "origin must be three real numbers"),
    (np.array([1.0, np.inf, 0.0]), "origin contains NaN or infinite values"),
    (np.array([1e16, 0.0, 0.0]), "vertices reach"),
])
def test_bad_origins_are_refused(tmp_path, tq, origin, message):
    refused(write_npz(tmp_path / "o.npz", origin=origin, **good_arrays(tq)), message)


@pytest.mark.parametrize("scale, offset", [(1.0, 1e12), (1e-9, 0.0), (1e12, 0.0), (1e-9, 1e3)])
@pytest.mark.parametrize("kind", ["ply", "obj", "off"])
def test_mesh_writer_keeps_float64_at_any_scale_and_offset(tmp_path, scale, offset, kind):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v = sphere.vertices * scale + offset + np.array([0.0, 1.0, 2.0]) * scale * 0.1
    path = tmp_path / f"m.{kind}"
    io.write_mesh(path, v, sphere.faces, kind)
    g = io.load_geometry(path)
    np.testing.assert_array_equal(g.vertices, v)
    np.testing.assert_array_equal(g.faces, sphere.faces)


def test_float32_formats_are_refused_where_they_would_move_the_vertices(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    for kind in ("stl", "glb"):
        with pytest.raises(TetraQuadError, match="stores float32 coordinates") as e:
            io.write_mesh(tmp_path / f"far.{kind}", sphere.vertices + 1e11, sphere.faces, kind)
        one_line(e)
        assert not (tmp_path / f"far.{kind}").exists()
        io.write_mesh(tmp_path / f"near.{kind}", sphere.vertices + 10.0, sphere.faces, kind)  # 1e-6 of the size
        g = io.load_geometry(tmp_path / f"near.{kind}")
        assert np.abs(g.vertices[g.faces] - (sphere.vertices + 10.0)[sphere.faces]).max() < 1e-5
