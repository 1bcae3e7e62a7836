"""The screen cover of the renderer's full-screen passes: a closed convex mesh around
the drawn vertices, so pixels outside an object's silhouette cost nothing."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: The eight corners of the cube [-1, 1]³ (the margin of :func:`covering_hull`).
_CUBE = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])


def covering_hull(points: ArrayLike, margin: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """A closed convex triangle mesh around ``points`` (N, 3), at least ``margin`` away
    from each of them: the convex hull of the Minkowski sum of the points with the cube
    of half-side ``margin`` (scipy's Qhull), faces wound counter-clockwise seen from
    outside.  Returns (vertices (K, 3), triangles (F, 3)).

    With the eye outside it, its front faces (and, as well, its back faces) tile its
    projection exactly once, and that projection holds the projection of every
    point, with room to spare for rounding: the ray caster's screen passes draw it
    (shaders/draw.py) instead of a screen rectangle.  Points that span no volume still
    get a closed cover (the cube gives it volume)."""
    from scipy.spatial import ConvexHull, QhullError

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        p = np.zeros((1, 3))
    margin = float(margin)
    if not margin > 0.0:
        raise ValueError(f"covering_hull needs a positive margin, got {margin}")
    try:
        p = p[ConvexHull(p).vertices]  # only the hull's corners matter
    except (QhullError, ValueError):
        p = np.unique(p, axis=0)  # flat (or fewer than 4 points): the cube gives volume
    grown = (p[:, None, :] + margin * _CUBE[None]).reshape(-1, 3)
    hull = ConvexHull(grown)
    used, tris = np.unique(hull.simplices, return_inverse=True)
    verts = grown[used]
    tris = tris.reshape(-1, 3)
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    inward = np.einsum("fd,fd->f", np.cross(b - a, c - a), hull.equations[:, :3]) < 0.0
    tris[inward] = tris[inward][:, ::-1]
    return verts, tris.astype(np.int64)
