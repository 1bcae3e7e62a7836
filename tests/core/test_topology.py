"""The boundary of a tet mesh and the sign of C on it (core/topology.py)."""

from __future__ import annotations

import numpy as np
import pytest

from tetraquads.core import topology as topo
from tetraquads.core import quadric as q
from tetraquads.core.tetraquad import TetraQuad, constant_tetraquad, tet_grid


@pytest.mark.parametrize("int64_keys", [True, False])
def test_faces_met_once_are_the_boundary(int64_keys, rng):
    from mesh_checks import boundary_faces

    v, t = tet_grid((0, 0, 0), (1, 1, 1), 3, jitter=0.1, seed=1)
    t = t[rng.permutation(len(t))]
    m, f = topo.faces_met_once(t, int64_keys=int64_keys)
    faces = np.sort(np.stack([np.delete(t[mm], ff) for mm, ff in zip(m, f)]), axis=1)
    uniq, counts = boundary_faces(t)
    np.testing.assert_array_equal(np.unique(faces, axis=0), uniq[counts == 1])
    assert len(faces) == (counts == 1).sum() == 6 * 2 * 3 * 3  # 2 triangles per cell face


def test_positive_on_boundary():
    tq = constant_tetraquad(q.sphere((0, 0, 0), 0.6), n=5, jitter=0.1)
    assert topo.positive_on_boundary(tq.vertices, tq.tets, tq.quadrics)
    neg = TetraQuad(tq.vertices, tq.tets, -tq.quadrics)  # C < 0 outside
    assert not topo.positive_on_boundary(neg.vertices, neg.tets, neg.quadrics)
    big = constant_tetraquad(q.sphere((0, 0, 0), 1.2), n=5, jitter=0.0)  # pokes out of the box
    assert not topo.positive_on_boundary(big.vertices, big.tets, big.quadrics)


def _selected(v, t, keep, Q):
    """The TetraQuad of the tets ``keep`` of a grid (vertices renumbered)."""
    t = t[keep]
    used, local = np.unique(t, return_inverse=True)
    return TetraQuad(v[used], local.reshape(t.shape), Q[used])


def _constant_field(n_vertices, value):
    """Per-vertex quadrics with only the constant term: C = Σ λ_i value_i."""
    Q = np.zeros((n_vertices, 4, 4))
    Q[:, 3, 3] = value
    return Q


def test_first_entries_positive_accepts_a_band_around_a_closed_surface():
    """A band of tets around a sphere: C > 0 on its outer boundary, C < 0 on its inner one
    (reached only after crossing the surface): accepted, although C is not positive on
    the whole boundary; negated (C < 0 outside) or cut open, refused."""
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 14, jitter=0.15, seed=3)
    r = np.linalg.norm(v[t].mean(axis=1), axis=1)
    band = (r > 0.4) & (r < 0.95)
    Q = np.broadcast_to(q.sphere((0.02, -0.01, 0.03), 0.7), (len(v), 4, 4)).copy()
    tq = _selected(v, t, band, Q)
    faces, sign = topo.boundary_face_signs(tq.vertices, tq.tets, tq.quadrics)
    assert (sign > 0).any() and (sign < 0).any() and not (sign == 0).any()
    assert not topo.positive_on_boundary(tq.vertices, tq.tets, tq.quadrics)
    assert topo.first_entries_positive(tq.vertices, tq.tets, tq.quadrics)
    assert not topo.first_entries_positive(tq.vertices, tq.tets, -tq.quadrics)
    cut = _selected(v, t, band & (v[t].mean(axis=1)[:, 2] > 0.1), Q)  # the surface leaves the band
    assert not topo.first_entries_positive(cut.vertices, cut.tets, cut.quadrics)
    # the whole grid: one positive component, like positive_on_boundary
    full = _selected(v, t, np.ones(len(t), bool), Q)
    assert topo.positive_on_boundary(full.vertices, full.tets, full.quadrics)
    assert topo.first_entries_positive(full.vertices, full.tets, full.quadrics)


def test_first_entries_positive_reads_the_nesting_of_the_boundary():
    """Piecewise-linear fields from per-vertex constants on a block with a cavity: the
    cavity's boundary may be negative (a ray reaches it only through C = 0) but a
    separate block with C < 0 on its boundary is met first by some rays: refused."""
    v, t = tet_grid((-1, -1, -1), (1, 1, 1), 8, jitter=0.0)
    c = v[t].mean(axis=1)
    cavity = (np.abs(c) < 0.5).all(axis=1)
    value = np.where((np.abs(v) < 0.51).all(axis=1), -1.0, 1.0)  # −1 on the cavity's wall
    block = _selected(v, t, ~cavity, _constant_field(len(v), value))
    faces, sign = topo.boundary_face_signs(block.vertices, block.tets, block.quadrics)
    assert set(sign.tolist()) == {-1, 1}
    assert topo.first_entries_positive(block.vertices, block.tets, block.quadrics)
    # all +1: the cavity's wall positive too, fine
    plus = _selected(v, t, ~cavity, _constant_field(len(v), np.ones(len(v))))
    assert topo.first_entries_positive(plus.vertices, plus.tets, plus.quadrics)
    # the wall negative, the outside negative too: refused
    minus = _selected(v, t, ~cavity, _constant_field(len(v), -np.ones(len(v))))
    assert not topo.first_entries_positive(minus.vertices, minus.tets, minus.quadrics)
    # a second, separate block beside the first with C = −1 on its boundary: refused
    v2, t2 = tet_grid((1.5, -1, -1), (2.5, 1, 1), 3, jitter=0.0)
    both = TetraQuad(
        np.concatenate([block.vertices, v2]), np.concatenate([block.tets, t2 + len(block.vertices)]),
        np.concatenate([block.quadrics, _constant_field(len(v2), -np.ones(len(v2)))]),
    )
    assert not topo.first_entries_positive(both.vertices, both.tets, both.quadrics)
    # ... and accepted with C = +1 there
    both.quadrics[len(block.vertices):, 3, 3] = 1.0
    assert topo.first_entries_positive(both.vertices, both.tets, both.quadrics)
