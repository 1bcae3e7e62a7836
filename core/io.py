"""Files: the TetraQuad ``.npz`` format, and meshes / point clouds through trimesh.

``.npz`` format (numpy zip, read with ``allow_pickle=False``):

=============  ==============  =====================================================
key            shape / dtype   meaning
=============  ==============  =====================================================
``vertices``   (N, 3) float64  tet vertex positions
``tets``       (M, 4) int64    vertex indices of each tetrahedron (positive volume)
``quadrics``   (N, 10) float64 packed quadric per vertex (a..j, see core.quadric)
``samples``    (S, 3) float64  optional: the surface samples the fit used
``normals``    (S, 3) float64  optional: their unit normals
``metadata``   () str          optional: JSON object (build parameters, residual...)
=============  ==============  =====================================================

The field C = p̂ Q p̂ᵀ is negative inside.  ``quadrics`` may also be stored as
(N, 4, 4); the reader accepts both and always writes the packed form.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import quadric as _q
from .errors import FormatError, TetraQuadError
from .tetraquad import TetraQuad

NPZ_REQUIRED = ("vertices", "tets", "quadrics")
NPZ_OPTIONAL = ("samples", "normals", "metadata")
#: Refuse archives whose members would unpack to more than this many bytes.
MAX_UNPACKED_BYTES = 8 * 1024**3


def save_npz(
    path: str | os.PathLike,
    tq: TetraQuad,
    samples: NDArray | None = None,
    normals: NDArray | None = None,
) -> None:
    """Write ``tq`` (and optional samples/normals) to ``path`` atomically."""
    path = Path(path)
    arrays: dict[str, Any] = {
        "vertices": tq.vertices.astype(np.float64),
        "tets": tq.tets.astype(np.int64),
        "quadrics": tq.packed_quadrics(),
    }
    if samples is not None:
        arrays["samples"] = np.asarray(samples, dtype=np.float64).reshape(-1, 3)
    if normals is not None:
        arrays["normals"] = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if tq.metadata:
        arrays["metadata"] = np.array(metadata_json(tq.metadata))
    tmp = path.with_name(path.name + ".part")
    try:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@dataclass
class NpzContents:
    tetraquad: TetraQuad
    samples: NDArray[np.float64] | None = None
    normals: NDArray[np.float64] | None = None


def load_npz(path: str | os.PathLike) -> NpzContents:
    """Read a TetraQuad ``.npz``; any fault raises a one-line FormatError/TetraQuadError."""
    path = Path(path)
    name = path.name
    if not path.exists():
        raise FormatError(f"{name}: file not found")
    if not path.is_file():
        raise FormatError(f"{name}: not a file")
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as fh:
            if fh.read(4) == b"PK\x03\x04":  # zip members but no central directory
                raise FormatError(f"{name}: damaged or truncated file (zip archive without its central directory)")
        raise FormatError(f"{name}: not a TetraQuad .npz file (not a zip archive)")
    try:
        with zipfile.ZipFile(path) as zf:
            total = sum(i.file_size for i in zf.infolist())
            if total > MAX_UNPACKED_BYTES:
                raise FormatError(f"{name}: archive would unpack to {total} bytes, refusing")
            bad = zf.testzip()
            if bad is not None:
                raise FormatError(f"{name}: damaged archive (bad CRC in member {bad})")
        data: dict[str, NDArray] = {}
        with np.load(path, allow_pickle=False) as npz:
            keys = set(npz.files)
            missing = [k for k in NPZ_REQUIRED if k not in keys]
            if missing:
                raise FormatError(f"{name}: missing key(s) {', '.join(missing)} (found: {', '.join(sorted(keys)) or 'none'})")
            for k in NPZ_REQUIRED + NPZ_OPTIONAL:
                if k in keys:
                    data[k] = npz[k]
    except FormatError:
        raise
    except ValueError as exc:  # object arrays need pickle
        if "pickle" in str(exc).lower():
            raise FormatError(f"{name}: contains object arrays (pickled data), refusing to load") from None
        raise FormatError(f"{name}: unreadable array ({_first_line(exc)})") from None
    except (OSError, zipfile.BadZipFile, EOFError, zlib.error) as exc:
        raise FormatError(f"{name}: damaged or truncated file ({_first_line(exc)})") from None

    q = data["quadrics"]
    if q.ndim == 2 and q.shape[1] == 10:
        if not np.issubdtype(q.dtype, np.number) or np.iscomplexobj(q):
            raise FormatError(f"{name}: quadrics must be real numbers, got dtype {q.dtype}")
        q = _q.unpack(q)
    elif not (q.ndim == 3 and q.shape[1:] == (4, 4)):
        raise FormatError(f"{name}: quadrics must have shape (N, 10) or (N, 4, 4), got {q.shape}")
    metadata: dict[str, Any] = {}
    if "metadata" in data:
        m = data["metadata"]
        try:
            metadata = json.loads(str(m.item() if m.ndim == 0 else m.reshape(-1)[0]))
            if not isinstance(metadata, dict):
                raise ValueError("not an object")
        except (ValueError, IndexError) as exc:
            raise FormatError(f"{name}: metadata is not a JSON object ({_first_line(exc)})") from None
    try:
        tq = TetraQuad(data["vertices"], data["tets"], q, metadata)
    except TetraQuadError as exc:
        raise FormatError(f"{name}: {exc}") from None
    samples = _optional_points(data, "samples", name)
    normals = _optional_points(data, "normals", name)
    if samples is not None and normals is not None and len(samples) != len(normals):
        raise FormatError(f"{name}: {len(samples)} samples but {len(normals)} normals")
    return NpzContents(tq, samples, normals)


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
    the one serialisation used by the .npz files and the Blender storage."""
    return json.dumps(dict(metadata or {}), default=_json_default)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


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
    text: x y z [nx ny nz] per line).  Vertices split at UV seams are merged; NaN or
    infinite coordinates are rejected.  Raises FormatError with a one-line message."""
    path = Path(path)
    name = path.name
    if not path.exists():
        raise FormatError(f"{name}: file not found")
    if not path.is_file():
        raise FormatError(f"{name}: not a file")
    ext = path.suffix.lower()
    if ext in POINT_EXTENSIONS:
        geom = _load_text_points(path)
    elif ext in MESH_EXTENSIONS:
        geom = _load_trimesh(path)
    else:
        raise FormatError(
            f"{name}: unsupported file type '{ext}' (meshes: {' '.join(MESH_EXTENSIONS)}; point clouds: {' '.join(POINT_EXTENSIONS)})"
        )
    v = geom.vertices
    if len(v) == 0:
        raise FormatError(f"{name}: contains no vertices")
    if not np.isfinite(v).all():
        raise FormatError(f"{name}: vertex coordinates contain NaN or infinite values")
    if geom.normals is not None and (geom.normals.shape != v.shape or not np.isfinite(geom.normals).all()):
        geom.normals = None
    return geom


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
        raise FormatError(f"{name}: not a readable mesh ({_first_line(exc)})") from None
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
        if len(f) == 0:
            return Geometry(v, None, _vertex_normals_attr(loaded))
        if not np.isfinite(v).all():
            raise FormatError(f"{name}: vertex coordinates contain NaN or infinite values")
        # merge vertices split at UV seams / normals (geometry only)
        mesh = trimesh.Trimesh(v, f, process=False)
        mesh.merge_vertices(merge_tex=True, merge_norm=True)
        return Geometry(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64), None)
    if isinstance(loaded, trimesh.PointCloud):
        v = np.asarray(loaded.vertices, dtype=np.float64)
        return Geometry(v, None, _ply_normals(loaded, len(v)))
    raise FormatError(f"{name}: not a mesh or point cloud ({type(loaded).__name__})")


def _vertex_normals_attr(mesh: Any) -> NDArray[np.float64] | None:
    n = getattr(mesh, "_cache", {}).get("vertex_normals") if hasattr(mesh, "_cache") else None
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
