"""Back-facing culling of the root pass (shaders/culling.py): facing-away tets and where
view rays may start with the culling sound."""

from __future__ import annotations

import numpy as np
import pytest

from tetraquads.core import bernstein as bz
from tetraquads.core import topology as topo
from tetraquads.core import quadric as q
from tetraquads.core.tetraquad import TetraQuad, constant_tetraquad, tet_grid
from tetraquads.shaders import culling


@pytest.mark.parametrize("eye", [(0.3, -3.0, 1.2, 1.0), (0.0, 0.6, -0.8, 0.0), (0.62, 0.05, 0.0, 1.0)])
def test_facing_away_means_c_rises_along_every_ray(rng, eye):
    tq = constant_tetraquad(q.sphere((0.05, 0, 0), 0.6), n=8, jitter=0.2)
    ids = np.flatnonzero(bz.may_contain_surface(tq.vertices, tq.tets, tq.quadrics))
    P = tq.vertices[tq.tets[ids]]
    centres = P.mean(axis=1)
    radii = np.linalg.norm(P - centres[:, None], axis=2).max(axis=1)
    hull = bz.gradient_hull(tq.vertices, tq.tets[ids], tq.quadrics)
    away = culling.facing_away(centres, radii, hull, np.asarray(eye))
    assert 0.2 < away.mean() < 0.8  # about the far half of the band
    lam = rng.dirichlet((1, 1, 1, 1), size=(len(ids), 20))
    p = np.einsum("msk,mkd->msd", lam, P)
    e = np.asarray(eye)
    d = p - e[:3] if e[3] else np.broadcast_to(e[:3], p.shape)
    g = tq.gradient(p.reshape(-1, 3), np.repeat(ids, 20), mode="exact").reshape(p.shape)
    slope = np.einsum("msd,msd->ms", g, d)
    assert (slope[away] > 0).all()
    if np.linalg.norm(e[:3]) > 2.0 or e[3] == 0.0:
        assert (slope[~away] < 0).any(axis=1).mean() > 0.5  # the kept ones mostly face the eye somewhere
    else:  # an eye in the band: the tets around it are kept, farther ones still culled
        around = np.linalg.norm(centres - e[:3], axis=1) <= radii
        assert around.any() and not away[around].any() and away.mean() > 0.1


def _square(centre, half, normal_axis=1):
    """A small square (4, 3) around ``centre``, normal to axis ``normal_axis``."""
    a, b = [k for k in range(3) if k != normal_axis]
    out = np.tile(np.asarray(centre, dtype=np.float64), (4, 1))
    for row, (sa, sb) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
        out[row, a] += sa * half
        out[row, b] += sb * half
    return out


def _ray_starts(tq):
    low, _ = bz.bernstein_range(tq.vertices, tq.tets, tq.quadrics)
    return culling.RayStarts(*tq.bounds(), tq.vertices, tq.tets[low <= 0.0])


def test_ray_starts_outside_a_ball_only():
    tq = constant_tetraquad(q.sphere((0.0, 0.0, 0.0), 0.6), n=8, jitter=0.15)
    starts = _ray_starts(tq)
    assert starts.plane_is_safe(_square((0.0, -0.97, 0.0), 0.01))  # in the box, outside the ball
    assert starts.plane_is_safe(_square((0.0, -1.5, 0.0), 0.3))  # outside the box
    assert not starts.plane_is_safe(_square((0.0, 0.0, 0.0), 0.01))  # in the ball
    assert not starts.plane_is_safe(_square((0.0, -0.6, 0.0), 0.01))  # on the sphere
    assert starts.plane_is_safe(_square((0.0, -0.97, 0.0), 0.6))  # wide, but its plane misses the ball
    assert not starts.plane_is_safe(_square((0.0, -0.9, 0.0), 0.5, normal_axis=0))  # reaching into it
    assert not starts.plane_is_safe(np.full((4, 3), np.nan))
    # a tilted plane: voxels it meets, not its whole bounding box
    tilted = np.array([[-0.95, -0.95, -0.2], [-0.2, -0.95, -0.95], [-0.2, -0.8, -0.95], [-0.95, -0.8, -0.2]])
    assert starts.plane_is_safe(tilted)


def test_ray_starts_refuse_the_hole_of_a_band():
    """A band around a sphere with a hollow inside (no tets there, C < 0 on the band's
    inner wall): a ray starting in the hollow meets C < 0 first, although no tet is
    there; outside the sphere, inside the band, it is safe."""
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 10, jitter=0.15, seed=5)
    r = np.linalg.norm(v[t].mean(axis=1), axis=1)
    t = t[(r > 0.35) & (r < 0.95)]
    used, local = np.unique(t, return_inverse=True)
    band = TetraQuad(v[used], local.reshape(t.shape), np.broadcast_to(q.sphere((0.0, 0, 0.0), 0.66), (len(used), 4, 4)).copy())
    assert topo.first_entries_positive(band.vertices, band.tets, band.quadrics)
    starts = _ray_starts(band)
    assert not starts.plane_is_safe(_square((0.02, 0.03, 0.0), 0.01))  # in the hollow
    assert not starts.plane_is_safe(_square((0.0, -0.5, 0.0), 0.01))  # in the band, inside the sphere
    assert starts.plane_is_safe(_square((0.0, -0.9, 0.0), 0.01))  # in the band, outside the sphere
    assert starts.plane_is_safe(_square((0.95, -0.95, 0.95), 0.01))  # a corner of the box, outside the band
    # with C > 0 everywhere (no tet where C may be <= 0) every start is safe, the
    # hollow too
    plus = TetraQuad(band.vertices, band.tets, np.broadcast_to(q.sphere((0.0, 0, 0.0), 0.1), (len(used), 4, 4)).copy())
    low, _ = bz.bernstein_range(plus.vertices, plus.tets, plus.quadrics)
    assert (low > 0).all()
    assert _ray_starts(plus).plane_is_safe(_square((0.02, 0.03, 0.0), 0.01))


def test_ray_starts_paint_every_touched_voxel(rng):
    """The painted boxes against a direct per-voxel check (random boxes, some past the
    grid): a voxel is marked exactly when a box touches it."""
    lo, hi = np.zeros(3), np.array([1.0, 0.5, 0.25])
    pts = rng.uniform(-0.1, 1.1, size=(40, 4, 3)) * hi
    pts = np.minimum(pts, pts[:, :1] + 0.1)  # small boxes
    v = pts.reshape(-1, 3)
    t = np.arange(len(v)).reshape(-1, 4)
    starts = culling.RayStarts(lo, hi, v, t, resolution=16)
    assert starts.shape == (16, 8, 4)
    box_lo, box_hi = pts.min(axis=1), pts.max(axis=1)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in starts.shape], indexing="ij"), axis=-1).reshape(-1, 3)
    cell_lo = lo + idx * starts.voxel
    cell_hi = cell_lo + starts.voxel
    touched = ((box_lo[None] <= cell_hi[:, None]) & (box_hi[None] >= cell_lo[:, None])).all(axis=2).any(axis=1)
    touched = touched.reshape(starts.shape)
    assert touched.any() and not touched.all()
    assert not (starts.safe & touched).any()  # every touched voxel is refused
    # untouched voxels next to the outside are safe (the box's own faces)
    free_face = ~touched[0]
    assert starts.safe[0][free_face].all()
