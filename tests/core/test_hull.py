"""The screen cover of the full-screen passes (core/hull.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from tetraquads.core import hull


@pytest.mark.parametrize("shape", ["blob", "flat", "one_tet"])
def test_covering_hull_holds_every_point_with_its_margin(shape, rng):
    """The cover of the screen passes: a closed mesh wound outward whose every face
    plane has each point at least ``margin`` inside (so its projection holds theirs with
    room for rounding), and no farther out than the margin's cube allows."""
    if shape == "blob":
        pts = rng.normal(size=(2000, 3)) * [1.0, 2.0, 0.5]
    elif shape == "flat":  # coplanar points: no volume of their own
        pts = np.c_[rng.uniform(-1, 1, size=(50, 2)), np.zeros(50)]
    else:
        pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    margin = 1e-3
    v, f = hull.covering_hull(pts, margin)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    # signed distance of every point to every face plane (outward normals): <= -margin
    dist = np.einsum("fd,pd->pf", n, pts) - np.einsum("fd,fd->f", n, a)[None]
    assert dist.max() <= -margin * (1 - 1e-9)
    # closed and outward: the divergence theorem gives the hull's positive volume
    volume = np.einsum("fd,fd->f", a, np.cross(b, c)).sum() / 6.0
    expect = ConvexHull(v).volume
    assert volume == pytest.approx(expect, rel=1e-9)
    # every edge shared by exactly two faces, in opposite directions
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len({tuple(e) for e in edges}) == len(edges)
    assert {tuple(e) for e in edges} == {tuple(e[::-1]) for e in edges}
    # not looser than the margin: every hull vertex within margin·√3 of a point's cube
    nearest = np.abs(v[:, None, :] - pts[None]).max(axis=2).min(axis=1)
    assert nearest.max() <= margin * (1 + 1e-9)
