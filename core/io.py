"""Files: the TetraQuad ``.npz`` format, and meshes / point clouds through trimesh.

``.npz`` format (numpy zip, read with ``allow_pickle=False``):

=============  ==============  =====================================================
key            shape / dtype   meaning
=============  ==============  =====================================================
``vertices``   (N, 3) float64  tet vertex positions, relative to ``origin``
``tets``       (M, 4) int64    vertex indices of each tetrahedron (positive volume)
``quadrics``   (N, 10) float64 packed quadric per vertex (a..j, see core.quadric),
                               over coordinates relative to ``origin``
``origin``     (3,) float64    optional: the point the two above are relative to
                               (absent: 0); written only when it is not 0, so a file
                               of an origin-0 TetraQuad is the same as before the key
``samples``    (S, 3) float64  optional: the surface samples the fit used
``normals``    (S, 3) float64  optional: their unit normals
``metadata``   () str          optional: JSON object (build parameters, residual...)
=============  ==============  =====================================================

The field C = p̂ Q p̂ᵀ is negative inside.  ``quadrics`` may also be stored as
(N, 4, 4); the reader accepts both and always writes the packed form.  A point p of the
file's coordinates has the local coordinates p − origin, where the vertices and quadrics
are given (core.tetraquad); ``samples`` and ``normals`` are in the file's coordinates.
A reader that ignores ``origin`` reads an origin-0 file right, and puts a file with an
origin at 0 (its shape intact, its placement lost).
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quadric as _q
from .errors import FormatError, TetraQuadError
from .sampling import bounding_diagonal, check_coordinates
from .tetraquad import TetraQuad

NPZ_REQUIRED = ("vertices", "tets", "quadrics")
NPZ_OPTIONAL = ("origin", "samples", "normals", "metadata")
#: Refuse archives whose members would unpack to more than this many bytes.
MAX_UNPACKED_BYTES = 8 * 1024**3


def existing_file(path: str | os.PathLike) -> Path:
    """``path`` as a Path; FormatError (one line, the file's name) unless it is a file."""
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path.name}: file not found")
    if not path.is_file():
        raise FormatError(f"{path.name}: not a file")
    return path


def npz_arrays(
    tq: TetraQuad, samples: NDArray | None = None, normals: NDArray | None = None
) -> dict[str, Any]:
    """The arrays of a TetraQuad ``.npz`` (the keys of the table above)."""
    arrays: dict[str, Any] = {
        "vertices": tq.vertices.astype(np.float64),
        "tets": tq.tets.astype(np.int64),
        "quadrics": tq.packed_quadrics(),
    }
    if tq.has_origin:
        arrays["origin"] = tq.origin.astype(np.float64)
    if samples is not None:
        arrays["samples"] = np.asarray(samples, dtype=np.float64).reshape(-1, 3)
    if normals is not None:
        arrays["normals"] = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if tq.metadata:
        arrays["metadata"] = np.array(metadata_json(tq.metadata))
    return arrays


def write_npz(path: str | os.PathLike, arrays: dict[str, Any]) -> None:
    """Write ``arrays`` as a compressed ``.npz`` (the layout of ``numpy.savez_compressed``)
    straight to ``path`` — no temporary name: for a path already staged by
    ``core.outputs``.  Unlike numpy's writer it closes the archive when a write fails
    (a full disk), so the error surfaces once, here."""
    with open(path, "wb") as fh, zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        for key, value in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def save_npz(
    path: str | os.PathLike,
    tq: TetraQuad,
    samples: NDArray | None = None,
    normals: NDArray | None = None,
) -> None:
    """Write ``tq`` (and optional samples/normals) to ``path`` atomically: complete or
    not at all (OutputError with one line, e.g. on a full disk)."""
    from .outputs import atomic_output

    arrays = npz_arrays(tq, samples, normals)
    atomic_output(path, lambda tmp: write_npz(tmp, arrays), "TetraQuad")


@dataclass
class NpzContents:
    tetraquad: TetraQuad
    samples: NDArray[np.float64] | None = None
    normals: NDArray[np.float64] | None = None


def read_npz(
    path: str | os.PathLike, required: Sequence[str], optional: Sequence[str] = (), what: str = "TetraQuad .npz"
) -> dict[str, NDArray]:
    """The arrays ``required`` (+ those of ``optional`` present) of a numpy ``.npz``,
    read without pickle; any fault raises a one-line FormatError.

    Before any array is allocated, each member's ``.npy`` header is checked against the
    bytes the member holds (a header may claim any shape), object dtypes are refused
    (they would need pickle) and the whole archive must unpack to at most
    MAX_UNPACKED_BYTES with good CRCs."""
    path = existing_file(path)
    name = path.name
    try:
        is_zip = zipfile.is_zipfile(path)
        if not is_zip:
            with open(path, "rb") as fh:
                head = fh.read(6)
    except OSError as exc:
        raise FormatError(f"{name}: cannot read ({_first_line(exc)})") from None
    if not is_zip:
        if head.startswith(b"PK\x03\x04"):  # zip members but no central directory
            raise FormatError(f"{name}: damaged or truncated file (zip archive without its central directory)")
        if head.startswith(b"\x93NUMPY"):
            raise FormatError(f"{name}: a single .npy array, not a {what} file (a zip archive of arrays)")
        raise FormatError(f"{name}: not a {what} file (not a zip archive)")
    data: dict[str, NDArray] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            total = sum(i.file_size for i in infos)
            if total > MAX_UNPACKED_BYTES:
                raise FormatError(f"{name}: archive would unpack to {total} bytes, refusing")
            bad = zf.testzip()
            if bad is not None:
                raise FormatError(f"{name}: damaged archive (bad CRC in member {bad})")
            members = {i.filename[:-4]: i for i in infos if i.filename.endswith(".npy")}
            missing = [k for k in required if k not in members]
            if missing:
                found = ", ".join(sorted(members)) or "none"
                raise FormatError(f"{name}: missing key(s) {', '.join(missing)} (found: {found})")
            for key in tuple(required) + tuple(optional):
                if key in members:
                    data[key] = _read_member(zf, members[key], name)
    except FormatError:
        raise
    except MemoryError:
        raise FormatError(f"{name}: too large to load into memory") from None
    except ValueError as exc:
        raise FormatError(f"{name}: unreadable array ({_first_line(exc)})") from None
    except (OSError, zipfile.BadZipFile, EOFError, zlib.error, RuntimeError, NotImplementedError) as exc:
        raise FormatError(f"{name}: damaged or truncated file ({_first_line(exc)})") from None
    return data


#: numpy's public .npy header readers (numpy 2 has no private ``_read_array_header``);
#: ``write_array`` writes 1.0, or 2.0 for headers over 64 KiB.
_NPY_HEADER_READERS = {
    (1, 0): np.lib.format.read_array_header_1_0,
    (2, 0): np.lib.format.read_array_header_2_0,
}


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, name: str) -> NDArray:
    """One ``.npy`` member, its header checked before the array is allocated."""
    member = info.filename
    with zf.open(info) as fh:
        try:
            version = np.lib.format.read_magic(fh)
            read_header = _NPY_HEADER_READERS.get(version)
            if read_header is None:
                raise FormatError(f"{name}: member {member} is .npy format {version[0]}.{version[1]}, not 1.0 or 2.0")
            shape, _fortran, dtype = read_header(fh)
        except (ValueError, SyntaxError, TypeError, EOFError) as exc:
            raise FormatError(f"{name}: member {member} has no readable array header ({_first_line(exc)})") from None
        header_bytes = fh.tell()
    if dtype.hasobject:
        raise FormatError(f"{name}: contains object arrays (pickled data), refusing to load")
    count = 1
    for n in shape:
        count *= int(n)
    claimed = count * dtype.itemsize
    held = info.file_size - header_bytes
    if claimed > held:
        raise FormatError(
            f"{name}: damaged member {member}: its header claims shape {tuple(int(n) for n in shape)} "
            f"({claimed} bytes) but it holds {held} bytes"
        )
    with zf.open(info) as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)


def load_npz(path: str | os.PathLike) -> NpzContents:
    """Read a TetraQuad ``.npz``; any fault raises a one-line FormatError/TetraQuadError."""
    name = Path(path).name
    data = read_npz(path, NPZ_REQUIRED, NPZ_OPTIONAL)
    q = data["quadrics"]
    if q.ndim == 2 and q.shape[1] == 10:
        if not np.issubdtype(q.dtype, np.number) or np.iscomplexobj(q):
            raise FormatError(f"{name}: quadrics must be real numbers, got dtype {q.dtype}")
        q = _q.unpack(q)
    elif not (q.ndim == 3 and q.shape[1:] == (4, 4)):
        raise FormatError(f"{name}: quadrics must have shape (N, 10) or (N, 4, 4), got {q.shape}")
    metadata: dict[str, Any] = {}
    if "metadata" in data:
        metadata = parse_metadata(data["metadata"], name)
    origin = None
    if "origin" in data:
        o = data["origin"]
        if o.shape != (3,) or not np.issubdtype(o.dtype, np.number) or np.iscomplexobj(o):
            raise FormatError(f"{name}: origin must be three real numbers, got {o.shape} {o.dtype}")
        origin = o.astype(np.float64)
    try:
        tq = TetraQuad(data["vertices"], data["tets"], q, metadata, origin)
    except TetraQuadError as exc:
        raise FormatError(f"{name}: {exc}") from None
    except MemoryError:
        raise FormatError(f"{name}: too large to load into memory") from None
    samples = _optional_points(data, "samples", name)
    normals = _optional_points(data, "normals", name)
    if samples is not None and normals is not None and len(samples) != len(normals):
        raise FormatError(f"{name}: {len(samples)} samples but {len(normals)} normals")
    return NpzContents(tq, samples, normals)


def parse_metadata(m: NDArray, name: str) -> dict[str, Any]:
    """The JSON object of a ``metadata`` array (FormatError if it is anything else)."""
    try:
        if m.size != 1:
            raise ValueError(f"expected one string, got shape {m.shape}")
        value = m.reshape(-1)[0]
        text = value.decode("utf-8") if isinstance(value, bytes) else str(value)
        metadata = load_metadata_json(text)
    except (ValueError, IndexError, UnicodeDecodeError) as exc:
        raise FormatError(f"{name}: metadata is not a JSON object ({_first_line(exc)})") from None
    return metadata


def load_metadata_json(text: str) -> dict[str, Any]:
    """A JSON object from ``text``; ValueError (one line) for anything else, including
    nesting too deep for the parser."""
    try:
        value = json.loads(text)
    except RecursionError:
        raise ValueError("nested too deeply") from None
    if not isinstance(value, dict):
        raise ValueError("not an object")
    return value


def _optional_points(data: dict, key: str, name: str) -> NDArray[np.float64] | None:
    if key not in data:
        return None
    a = data[key]
    if a.ndim != 2 or a.shape[1] != 3 or not np.issubdtype(a.dtype, np.number):
        raise FormatError(f"{name}: {key} must be a real (S, 3) array, got {a.shape} {a.dtype}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise FormatError(f"{name}: {key} contain NaN or infinite values")
    return a


def _first_line(exc: BaseException) -> str:
    s = str(exc).strip().splitlines()
    return s[0] if s else type(exc).__name__


def metadata_json(metadata: dict[str, Any]) -> str:
    """TetraQuad metadata as a JSON object string (numpy scalars and arrays converted);
    the one serialisation used by the .npz files and the Blender storage.  Raises
    TetraQuadError (one line) for metadata JSON cannot hold (too deeply nested, circular)."""
    try:
        return json.dumps(dict(metadata or {}), default=_json_default)
    except RecursionError:
        raise TetraQuadError("the metadata is nested too deeply to be written as JSON") from None
    except (TypeError, ValueError) as exc:
        raise TetraQuadError(f"the metadata cannot be written as JSON ({_first_line(exc)})") from None


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


# ---------------------------------------------------------------------------------------
# writing triangle meshes

#: Mesh files the writer makes; PLY (binary, double), OBJ and OFF (17 significant digits)
#: keep float64 positions; STL and glTF binary store float32 by their specifications.
MESH_WRITE_EXTENSIONS = (".ply", ".obj", ".off", ".stl", ".glb")
FLOAT32_FORMATS = (".stl", ".glb")
#: Rounding to float32 (half a unit in the last place of the largest coordinate), ÷ the
#: mesh's diagonal, above which a float32 format is refused: a 1-unit object 10¹¹ from
#: the origin would be rounded to steps of 8192.
FLOAT32_LIMIT = 1e-4


def float32_problem(vertices: ArrayLike, name: str, file_type: str) -> str | None:
    """Why a float32 mesh format cannot hold ``vertices`` (None when it can): rounding to
    float32 moves them by more than FLOAT32_LIMIT of their diagonal."""
    kind = str(file_type).lower().lstrip(".")
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if "." + kind not in FLOAT32_FORMATS or len(v) == 0:
        return None
    if not float32_frame(v).any():
        return None
    top = float(np.abs(v).max())
    rounding = top * 2.0**-24
    diagonal = bounding_diagonal(v)
    return (f"{name}: {kind.upper()} stores float32 coordinates, which round these vertices (up to {top:.3g} from the "
            f"origin) by up to {rounding:.3g}, {rounding / max(diagonal, 1e-300):.2g} of the surface's size; write PLY, "
            "OBJ or OFF (float64) instead")


def float32_frame(vertices: ArrayLike) -> NDArray[np.float64]:
    """The offset (3,) a float32 copy of ``vertices`` should be taken relative to: the
    centre of their box where float32 would round them by more than FLOAT32_LIMIT of
    their diagonal (a Blender mesh far from the origin for its size, its object's
    location carrying the offset), else zeros."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0 or float(np.abs(v).max()) * 2.0**-24 <= FLOAT32_LIMIT * bounding_diagonal(v):
        return np.zeros(3)
    return 0.5 * (v.min(axis=0) + v.max(axis=0))


def write_mesh(path: str | os.PathLike, vertices: ArrayLike, faces: ArrayLike, file_type: str) -> None:
    """Write a triangle mesh straight to ``path`` (a path already staged by core.outputs)
    as ``file_type`` (ply, obj, off, stl, glb).  PLY, OBJ and OFF keep the float64
    positions (PLY's ``double`` properties; 17 significant digits, which read back to the
    same float64, in the text formats) at any scale and offset.  STL and GLB hold float32
    only: TetraQuadError (one line) when float32 would move the vertices by more than
    FLOAT32_LIMIT of the diagonal."""
    v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    kind = str(file_type).lower().lstrip(".")
    name = Path(path).name
    if kind == "ply":
        head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty double x\n"
                f"property double y\nproperty double z\nelement face {len(f)}\n"
                "property list uchar int vertex_indices\nend_header\n")
        rows = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        rows["n"], rows["i"] = 3, f
        with open(path, "wb") as fh:
            fh.write(head.encode("ascii"))
            fh.write(v.astype("<f8").tobytes())
            fh.write(rows.tobytes())
    elif kind in ("obj", "off"):
        with open(path, "w", encoding="ascii", newline="\n") as fh:
            if kind == "obj":
                np.savetxt(fh, v, fmt="v %.17g %.17g %.17g")
                np.savetxt(fh, f + 1, fmt="f %d %d %d")
            else:
                fh.write(f"OFF\n{len(v)} {len(f)} 0\n")
                np.savetxt(fh, v, fmt="%.17g %.17g %.17g")
                np.savetxt(fh, f, fmt="3 %d %d %d")
    elif "." + kind in FLOAT32_FORMATS:
        import trimesh

        problem = float32_problem(v, name, kind)
        if problem:
            raise TetraQuadError(problem)
        trimesh.Trimesh(v, f, process=False).export(str(path), file_type=kind)
    else:
        raise TetraQuadError(f"{name}: meshes are written as {' '.join(MESH_WRITE_EXTENSIONS)}, not '.{kind}'")


# ---------------------------------------------------------------------------------------
# meshes and point clouds

MESH_EXTENSIONS = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
POINT_EXTENSIONS = (".xyz", ".pts", ".txt")


@dataclass
class Geometry:
    """A surface read from a file: vertices (V,3), faces (F,3) or None for a point
    cloud, and per-vertex normals (V,3) or None when the file has none."""

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64] | None
    normals: NDArray[np.float64] | None = None

    @property
    def is_point_cloud(self) -> bool:
        return self.faces is None or len(self.faces) == 0


def load_geometry(path: str | os.PathLike) -> Geometry:
    """Read a mesh (OBJ, PLY, STL, OFF, GLB) or point cloud (PLY without faces, XYZ/PTS
    text: x y z [nx ny nz] per line).  Vertices at the same position (UV seams, STL's
    per-face corners) are merged with a tolerance relative to the bounding box, so any
    scale and offset keeps its vertices; NaN, infinite or out-of-range coordinates and
    PLY files whose data does not match their header are rejected.  Raises FormatError
    with a one-line message."""
    path = existing_file(path)
    name = path.name
    ext = path.suffix.lower()
    try:
        if ext in POINT_EXTENSIONS:
            geom = _load_text_points(path)
        elif ext in MESH_EXTENSIONS:
            if ext == ".ply":
                check_ply_counts(path)
            geom = _load_trimesh(path)
        else:
            raise FormatError(
                f"{name}: unsupported file type '{ext}' (meshes: {' '.join(MESH_EXTENSIONS)}; point clouds: {' '.join(POINT_EXTENSIONS)})"
            )
    except MemoryError:
        raise FormatError(f"{name}: too large to load into memory") from None
    v = geom.vertices
    if v.ndim != 2 or (len(v) and v.shape[1] != 3):
        raise FormatError(f"{name}: damaged vertex data (expected x y z per vertex, got shape {v.shape})")
    if len(v) == 0:
        raise FormatError(f"{name}: contains no vertices")
    if not np.isfinite(v).all():
        raise FormatError(f"{name}: vertex coordinates contain NaN or infinite values")
    try:
        check_coordinates(v, "vertex coordinates")
    except TetraQuadError as exc:
        raise FormatError(f"{name}: {exc}") from None
    if geom.normals is not None and (geom.normals.shape != v.shape or not np.isfinite(geom.normals).all()):
        geom.normals = None
    return geom


#: Vertices closer than this × the bounding-box diagonal (per axis) are one vertex.
MERGE_TOLERANCE = 1e-12


def merge_coincident_vertices(
    vertices: NDArray[np.float64], faces: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Merge vertices at the same position, keeping the first of each in file order.

    Positions are compared on a grid of MERGE_TOLERANCE × the bounding-box diagonal
    anchored at the box's minimum, so the test is relative (the same at 1e-9 and 1e12,
    at any offset) and the integer keys stay below 1/MERGE_TOLERANCE (no overflow)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(v) == 0:
        return v, f
    lo = v.min(axis=0)
    step = MERGE_TOLERANCE * bounding_diagonal(v)
    if not np.isfinite(step) or step <= 0.0:  # all vertices at one point
        step = 1.0
    key = np.floor((v - lo) / step + 0.5).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first, kind="stable")  # merged vertices in first-seen order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return v[first[order]], rank[inverse][f]


_PLY_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8,
}


def check_ply_counts(path: Path) -> None:
    """Refuse a PLY whose data does not match its header: an ASCII file must hold one
    line per declared element, a binary one at least the bytes its elements need (the
    mesh reader would otherwise drop the missing faces or vertices silently)."""
    name = path.name
    try:
        with open(path, "rb") as fh:
            head = fh.read(1 << 16)
            if not head.startswith(b"ply"):
                return  # not a PLY at all: the reader's own message
            end = head.find(b"end_header")
            if end < 0:
                raise FormatError(f"{name}: damaged PLY header (no end_header line)")
            newline = head.find(b"\n", end)
            if newline < 0:
                raise FormatError(f"{name}: damaged PLY header (nothing after end_header)")
            text = head[:end].decode("ascii", "replace").splitlines()
            body_start = newline + 1
            fmt, elements = None, []
            for line in text:
                words = line.split()
                if not words:
                    continue
                if words[0] == "format" and len(words) >= 2:
                    fmt = words[1]
                elif words[0] == "element" and len(words) >= 3:
                    try:
                        count = int(words[2])
                    except ValueError:
                        raise FormatError(f"{name}: damaged PLY header (element count '{words[2]}')") from None
                    if count < 0:
                        raise FormatError(f"{name}: damaged PLY header (negative element count {count})")
                    elements.append([words[1], count, 0, 0])  # name, count, fixed bytes, list count bytes
                elif words[0] == "property" and elements and len(words) >= 3:
                    if words[1] == "list" and len(words) >= 5:
                        elements[-1][3] += _PLY_SIZES.get(words[2], 1)
                    else:
                        elements[-1][2] += _PLY_SIZES.get(words[1], 0)
            if fmt is None:
                raise FormatError(f"{name}: damaged PLY header (no format line)")
            declared = ", ".join(f"{count} {kind}" for kind, count, _f, _l in elements)
            if fmt == "ascii":
                fh.seek(body_start)
                lines = sum(1 for line in fh if line.strip())
                wanted = sum(count for _kind, count, _f, _l in elements)
                if lines != wanted:
                    raise FormatError(
                        f"{name}: the PLY header declares {declared} ({wanted} lines) but the file holds {lines} data lines"
                    )
            else:
                held = os.path.getsize(path) - body_start
                least = sum(count * (fixed + lists) for _kind, count, fixed, lists in elements)
                if held < least:
                    raise FormatError(
                        f"{name}: truncated PLY: the header declares {declared} (at least {least} bytes) but the file holds {held} bytes"
                    )
    except OSError as exc:
        raise FormatError(f"{name}: cannot read ({_first_line(exc)})") from None


def _load_text_points(path: Path) -> Geometry:
    name = path.name
    try:
        with open(path, "r", encoding="utf-8", errors="strict") as fh:
            rows = [ln.split() for ln in fh if ln.strip() and not ln.lstrip().startswith(("#", "//"))]
    except UnicodeDecodeError:
        raise FormatError(f"{name}: not a text point cloud (binary data)") from None
    except OSError as exc:
        raise FormatError(f"{name}: cannot read ({_first_line(exc)})") from None
    if rows and len(rows[0]) == 1:  # PTS files may start with a point count
        rows = rows[1:]
    if not rows:
        raise FormatError(f"{name}: contains no points")
    width = min(len(r) for r in rows)
    if width < 3:
        raise FormatError(f"{name}: each line needs at least x y z")
    try:
        arr = np.array([r[: 6 if width >= 6 else 3] for r in rows], dtype=np.float64)
    except ValueError:
        raise FormatError(f"{name}: not a point cloud (non-numeric values)") from None
    pts = arr[:, :3]
    normals = None
    if arr.shape[1] >= 6 and width >= 6:
        n = arr[:, 3:6]
        ln = np.linalg.norm(n, axis=1)
        if (ln > 1e-12).all():
            normals = n / ln[:, None]
    return Geometry(np.ascontiguousarray(pts), None, normals)


def _load_trimesh(path: Path) -> Geometry:
    import trimesh

    name = path.name
    try:
        loaded = trimesh.load(str(path), process=False, force=None, skip_materials=True)
    except Exception as exc:  # trimesh raises many types for bad files
        detail = _first_line(exc)
        if isinstance(exc, (KeyError, IndexError, AttributeError, TypeError)):  # a bare name or index says little
            detail = f"{type(exc).__name__}: {detail}"
        raise FormatError(f"{name}: not a readable mesh ({detail})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump(concatenate=False) if hasattr(g, "vertices")] if loaded.geometry else []
        meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh)]
        if meshes:
            loaded = trimesh.util.concatenate(meshes)
        elif geoms:
            loaded = geoms[0]
        else:
            raise FormatError(f"{name}: contains no geometry")
    if isinstance(loaded, trimesh.Trimesh):
        v = np.asarray(loaded.vertices, dtype=np.float64)
        f = np.asarray(loaded.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise FormatError(f"{name}: damaged vertex data (expected x y z per vertex, got shape {v.shape})")
        if len(f) == 0:
            return Geometry(v, None, _vertex_normals_attr(loaded))
        if not np.isfinite(v).all():
            raise FormatError(f"{name}: vertex coordinates contain NaN or infinite values")
        if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v):
            raise FormatError(f"{name}: face vertex indices out of range (the file has {len(v)} vertices)")
        try:
            check_coordinates(v, "vertex coordinates")
        except TetraQuadError as exc:
            raise FormatError(f"{name}: {exc}") from None
        # merge vertices split at UV seams / normals (geometry only)
        v, f = merge_coincident_vertices(v, f)
        return Geometry(v, f, None)
    if isinstance(loaded, trimesh.PointCloud):
        v = np.asarray(loaded.vertices, dtype=np.float64)
        return Geometry(v, None, _ply_normals(loaded, len(v)))
    raise FormatError(f"{name}: not a mesh or point cloud ({type(loaded).__name__})")


def _vertex_normals_attr(mesh: Any) -> NDArray[np.float64] | None:
    """Vertex normals the file itself gave a face-less mesh (trimesh keeps them in its
    cache; computing them would need faces)."""
    try:
        n = mesh._cache.cache.get("vertex_normals")
    except (AttributeError, KeyError, TypeError):
        return None
    return None if n is None else np.asarray(n, dtype=np.float64)


def _ply_normals(cloud: Any, count: int) -> NDArray[np.float64] | None:
    """Per-vertex nx, ny, nz properties of a PLY point cloud (ASCII or binary), if present.

    trimesh keeps the parsed PLY elements in ``metadata['_ply_raw']``; the vertex data is
    a dict of columns (ASCII) or a structured array (binary)."""
    try:
        vx = cloud.metadata["_ply_raw"]["vertex"]["data"]
        names = set(vx.keys()) if isinstance(vx, dict) else set(vx.dtype.names or ())
        if not {"nx", "ny", "nz"} <= names:
            return None
        n = np.stack([np.asarray(vx[k], dtype=np.float64).ravel() for k in ("nx", "ny", "nz")], axis=1)
    except (AttributeError, KeyError, TypeError, ValueError):
        return None
    if len(n) == count:
        ln = np.linalg.norm(n, axis=1)
        if (ln > 1e-12).all():
            return n / ln[:, None]
    return None
