"""core.support: zero-set pieces that no group of samples supports."""

from __future__ import annotations

import numpy as np

from tetraquads.core import quadric as Qm
from tetraquads.core.support import sample_groups, unsupported_tets
from tetraquads.core.tetraquad import TetraQuad, tet_grid


def _two_spheres():
    """A field whose zero set is two spheres (centres ±0.5 on x, radius 0.25): each
    vertex carries the quadric of the sphere on its side."""
    v, t = tet_grid([-1, -0.5, -0.5], [1, 0.5, 0.5], (16, 8, 8))
    left, right = Qm.sphere((-0.5, 0, 0), 0.25), Qm.sphere((0.5, 0, 0), 0.25)
    Q = np.where((v[:, 0] < 0)[:, None, None], left, right)
    return TetraQuad(v, t, Q)


def _on_sphere(centre, n, seed):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return np.asarray(centre) + 0.25 * d / np.linalg.norm(d, axis=1, keepdims=True)


def test_sample_groups_are_the_connected_parts():
    a, b = _on_sphere((-0.5, 0, 0), 2000, 1), _on_sphere((0.5, 0, 0), 2000, 2)
    g = sample_groups(np.vstack([a, b]))
    assert len(np.unique(g[:2000])) == 1 and len(np.unique(g[2000:])) == 1
    assert g[0] != g[-1]


def test_the_piece_without_samples_is_unsupported():
    tq = _two_spheres()
    a, b = _on_sphere((-0.5, 0, 0), 2000, 1), _on_sphere((0.5, 0, 0), 2000, 2)
    centroids = tq.vertices[tq.tets].mean(axis=1)
    # both spheres sampled: both supported
    both = np.vstack([a, b])
    mask, comps = unsupported_tets(tq, tq.locate(both), sample_groups(both))
    assert comps == 2 and not mask.any()
    # only the left one sampled: the right sphere's tets are flagged, no others
    mask, comps = unsupported_tets(tq, tq.locate(a), sample_groups(a))
    assert comps == 2 and mask.any()
    assert (centroids[mask, 0] > 0).all()
    hit = np.abs(np.linalg.norm(centroids[mask] - [0.5, 0, 0], axis=1) - 0.25) < 0.2
    assert hit.all()
    # one group of samples spread over both spheres (joined by a line of samples): the
    # sphere holding most of them is its surface, the other one is not
    line = np.stack([np.linspace(-0.25, 0.25, 200), np.zeros(200), np.zeros(200)], 1)
    joined = np.vstack([a, b[:300], line])
    groups = sample_groups(joined)
    assert len(np.unique(groups)) == 1
    mask, _ = unsupported_tets(tq, tq.locate(joined), groups)
    assert mask.any() and (centroids[mask, 0] > 0).all()


def test_the_groups_are_computed_only_for_a_zero_set_in_pieces():
    """Given as a function, the sample groups are asked for only where the zero set has
    several components, and then give the same tets as the labels themselves."""
    tq = _two_spheres()
    a = _on_sphere((-0.5, 0, 0), 2000, 1)
    calls = []

    def groups():
        calls.append(1)
        return sample_groups(a)

    mask, comps = unsupported_tets(tq, tq.locate(a), groups)
    assert comps == 2 and calls == [1]
    np.testing.assert_array_equal(mask, unsupported_tets(tq, tq.locate(a), sample_groups(a))[0])
    # one sphere everywhere: a single component, the groups never asked for
    calls.clear()
    single = TetraQuad(tq.vertices, tq.tets, np.broadcast_to(Qm.sphere((-0.5, 0, 0), 0.25), tq.quadrics.shape).copy())
    mask, comps = unsupported_tets(single, single.locate(a), groups)
    assert comps == 1 and calls == [] and not mask.any()
