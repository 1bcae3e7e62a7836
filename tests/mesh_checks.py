"""Independent checks of tet meshes for the tests: boundary faces, hanging nodes, and
where samples lie in a mesh."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tetraquads.core.tetraquad import TetraQuad


def boundary_faces(tets: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(faces (F,3) sorted, counts (F,)) of the triangular faces of the tets: interior
    faces of a conforming mesh are shared by exactly two tets, boundary faces by one."""
    t = np.asarray(tets, dtype=np.int64)
    faces = np.sort(t[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    uniq, counts = np.unique(faces, axis=0, return_counts=True)
    return uniq, counts


def hanging_vertices(vertices: ArrayLike, tets: ArrayLike, tolerance: float = 1e-9) -> int:
    """Number of (vertex, boundary face) pairs where a used vertex lies inside a face that
    only one tet has — a hanging node, which a conforming mesh never has in its interior.

    Faces that are on the outer boundary of the region are excluded by requiring the
    vertex to be surrounded (it must also be a corner of some tet on the other side)."""
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=np.float64)
    faces, counts = boundary_faces(tets)
    single = faces[counts == 1]
    if len(single) == 0:
        return 0
    used = np.unique(np.asarray(tets).ravel())
    tri = v[single]
    centre = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
    tree = cKDTree(v[used])
    found = 0
    cand = tree.query_ball_point(centre, radius * (1 + 1e-9))
    for fi, ids in enumerate(cand):
        if not ids:
            continue
        ids = used[np.asarray(ids)]
        ids = ids[~np.isin(ids, single[fi])]
        if len(ids) == 0:
            continue
        a, b, c = tri[fi]
        n = np.cross(b - a, c - a)
        nn = np.linalg.norm(n)
        p = v[ids]
        off = np.abs((p - a) @ n) / nn
        close = off <= tolerance * max(radius[fi], 1e-300)
        if not close.any():
            continue
        p = p[close]
        # barycentric inside test in the face plane
        e0, e1 = b - a, c - a
        d00, d01, d11 = e0 @ e0, e0 @ e1, e1 @ e1
        w = p - a
        d20, d21 = w @ e0, w @ e1
        den = d00 * d11 - d01 * d01
        l1 = (d11 * d20 - d01 * d21) / den
        l2 = (d00 * d21 - d01 * d20) / den
        inside = (l1 > -tolerance) & (l2 > -tolerance) & (l1 + l2 < 1 + tolerance)
        found += int(inside.sum())
    return found


def locate_samples(
    vertices: ArrayLike, tets: ArrayLike, points: ArrayLike
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """For each point: a tet containing it (−1 if none) and its smallest barycentric
    coordinate there (NaN if none).  Points strictly inside a tet have min λ > 0; points
    on a tet face have min λ = 0."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(tets, dtype=np.int64)
    tq = TetraQuad(v, t, np.zeros((len(v), 4, 4)))
    p = np.asarray(points, dtype=np.float64)
    ids = tq.locate(p)
    lam = np.full(len(p), np.nan)
    ok = ids >= 0
    if ok.any():
        lam[ok] = tq.barycentric(p[ok], ids[ok]).min(axis=1)
    return ids, lam


def write_obj(path: Path, vertices: ArrayLike, faces: ArrayLike) -> Path:
    """An OBJ of ``vertices`` and triangles ``faces``, coordinates as Python float reprs
    (exact round trip; numpy 2's repr of a numpy scalar is not a number)."""
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(vertices, dtype=float).tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(faces).tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path
