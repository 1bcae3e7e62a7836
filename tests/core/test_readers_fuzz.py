"""Property-based test of the readers (hypothesis): valid files of every format the
extension reads — TetraQuad ``.npz`` (compressed and not), camera ``.npz``, OBJ, ASCII
and binary PLY, STL, OFF, GLB, XYZ — mutated (bytes flipped, overwritten, inserted, deleted,
slices repeated, the file cut short) must either read as a valid value or raise the
one-line user error (TetraQuadError) naming the file; never another exception, never
a multi-line message.  Examples are derandomised, so a failure reproduces."""

from __future__ import annotations

import io as _io
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tetraquads.core import quadric
from tetraquads.core.camera import frame_bounds, load_camera, save_camera
from tetraquads.core.errors import TetraQuadError
from tetraquads.core.io import load_geometry, load_npz, save_npz
from tetraquads.core.tetraquad import TetraQuad, constant_tetraquad

SETTINGS = settings(
    max_examples=60, deadline=None, derandomize=True, database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def _valid_files(folder: Path) -> dict[str, bytes]:
    """Name → bytes of one small valid file per format."""
    tq = constant_tetraquad(quadric.sphere((0, 0, 0), 0.6), (-1, -1, -1), (1, 1, 1), 2, 0.0)
    tq.metadata.update(build_params={"resolution": 0.1}, residual={"rms": 1e-3})
    save_npz(folder / "tq.npz", tq, np.random.default_rng(1).normal(size=(8, 3)), np.eye(3)[[0, 1, 2, 0, 1, 2, 0, 1]])
    with open(folder / "plain.npz", "wb") as fh:
        np.savez(fh, vertices=tq.vertices, tets=tq.tets, quadrics=tq.packed_quadrics())
    save_camera(folder / "camera.npz", *frame_bounds((-1, -1, -1), (1, 1, 1)))
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.7)
    for ext in ("obj", "stl", "off", "glb"):
        mesh.export(folder / f"mesh.{ext}")
    mesh.export(folder / "ascii.ply", encoding="ascii")
    mesh.export(folder / "binary.ply")
    points = mesh.vertices
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    (folder / "cloud.xyz").write_text("\n".join(" ".join(f"{x:.6f}" for x in row) for row in np.hstack([points, normals])) + "\n")
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    return _valid_files(tmp_path_factory.mktemp("valid"))


def _mutate(data: bytes, draw) -> bytes:
    """One to four random edits of ``data``."""
    b = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(("flip", "overwrite", "insert", "delete", "repeat", "truncate")))
        n = len(b)
        at = draw(st.integers(0, max(n - 1, 0)))
        if kind == "flip" and n:
            b[at] ^= 1 << draw(st.integers(0, 7))
        elif kind == "overwrite" and n:
            chunk = draw(st.binary(min_size=1, max_size=16))
            b[at : at + len(chunk)] = chunk
        elif kind == "insert":
            b[at:at] = draw(st.binary(min_size=1, max_size=64))
        elif kind == "delete" and n:
            del b[at : at + draw(st.integers(1, 64))]
        elif kind == "repeat" and n:
            length = draw(st.integers(1, 256))
            b[at:at] = b[at : at + length]
        elif kind == "truncate":
            del b[at:]
    return bytes(b)


def _read(path: Path):
    if path.name == "camera.npz":
        return load_camera(path)
    if path.suffix == ".npz":
        return load_npz(path)
    return load_geometry(path)


def _check(value, path: Path) -> None:
    """A read that succeeded must give a valid value."""
    if path.name == "camera.npz":
        view, projection = value
        assert view.shape == projection.shape == (4, 4) and np.isfinite(view).all() and np.isfinite(projection).all()
    elif path.suffix == ".npz":
        assert isinstance(value.tetraquad, TetraQuad)
        assert np.isfinite(value.tetraquad.vertices).all() and np.isfinite(value.tetraquad.quadrics).all()
    else:
        assert value.vertices.ndim == 2 and value.vertices.shape[1] == 3 and np.isfinite(value.vertices).all()
        if value.faces is not None and len(value.faces):
            assert value.faces.min() >= 0 and value.faces.max() < len(value.vertices)


@pytest.mark.parametrize(
    "name", ["tq.npz", "plain.npz", "camera.npz", "mesh.obj", "ascii.ply", "binary.ply", "mesh.stl", "mesh.off", "mesh.glb", "cloud.xyz"]
)
def test_mutated_files_read_or_fail_in_one_line(valid, tmp_path, name):
    @SETTINGS
    @given(st.data())
    def check(data):
        mutated = _mutate(valid[name], data.draw)
        path = tmp_path / name
        path.write_bytes(mutated)
        try:
            value = _read(path)
        except TetraQuadError as exc:
            text = str(exc)
            assert text and "\n" not in text and path.name in text, text
        else:
            _check(value, path)

    check()


def test_the_valid_files_read(valid, tmp_path):
    """The mutations start from files that read (so a refusal is the mutation's doing)."""
    for name, data in valid.items():
        path = tmp_path / name
        path.write_bytes(data)
        _check(_read(path), path)
