"""Which parts of a fitted zero set the samples support.

The zero set of a fit should have one connected piece per connected group of samples.
Elsewhere a least-squares field can change sign without any sample asking it to: beyond
a sharp convex edge, where the quadrics of the two faces extrapolate into empty space,
in the empty interior of a thin part, in a gap the band closes.  Those pieces are
*unsupported*:

* the samples are grouped into their connected parts (:func:`sample_groups`: the
  k-nearest-neighbour graph without the edges longer than ``LINK`` × the median k-th
  neighbour distance, so separate objects stay apart);
* each sample belongs to the zero-set component that crosses its tetrahedron (the
  marching-tetrahedra zero set at subdivision 2, :func:`core.extract.marching_zero_set`);
* the component that holds most of a group's samples is that group's surface; every
  other component is unsupported, and :func:`unsupported_tets` returns the tets it
  crosses, for the fit to constrain.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from numpy.typing import NDArray

from .tetraquad import TetraQuad

#: Sample-graph edges longer than this many median k-th-neighbour distances are cut.
LINK = 3.0
#: Neighbours of the sample graph.
GROUP_NEIGHBOURS = 8


def sample_groups(points: NDArray[np.float64], k: int = GROUP_NEIGHBOURS, link: float = LINK) -> NDArray[np.int64]:
    """(S,) label of each sample's connected group (k-NN graph, long edges cut)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = len(points)
    k = int(min(k, n - 1))
    if k < 1:
        return np.zeros(n, dtype=np.int64)
    d, nbr = cKDTree(points).query(points, k=k + 1, workers=-1)
    keep = d[:, 1:] <= link * float(np.median(d[:, -1]))
    rows = np.repeat(np.arange(n), k)[keep.ravel()]
    graph = coo_matrix((np.ones(len(rows)), (rows, nbr[:, 1:].ravel()[keep.ravel()])), shape=(n, n))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def unsupported_tets(tq: TetraQuad, sample_tets: NDArray[np.int64],
                     groups: NDArray[np.int64] | Callable[[], NDArray[np.int64]]
                     ) -> tuple[NDArray[np.bool_], int]:
    """(M,) True for the tets an unsupported zero-set component crosses (module doc),
    and the number of zero-set components.  ``sample_tets`` is the tet holding each
    sample, ``groups`` the samples' :func:`sample_groups` labels, or a function giving
    them (called only when the zero set has several components); a sample belongs to
    the component that crosses its tet (samples in tets the zero set does not cross
    vote for none)."""
    from .extract import marching_zero_set, zero_set_components

    mask = np.zeros(tq.n_tets, dtype=bool)
    _, faces, face_tet, _ = marching_zero_set(tq, 2, positions=False)
    if len(faces) == 0:
        return mask, 0
    label = zero_set_components(faces, int(faces.max()) + 1)
    comps, face_comp = np.unique(label[faces[:, 0]], return_inverse=True)
    if len(comps) == 1:
        return mask, 1
    # the component crossing each tet (the largest id where several do: any one of them)
    if callable(groups):
        groups = groups()
    comp_of_tet = np.full(tq.n_tets, -1, dtype=np.int64)
    comp_of_tet[face_tet] = face_comp
    owner = np.where(sample_tets >= 0, comp_of_tet[np.maximum(sample_tets, 0)], -1)
    voting = owner >= 0
    pairs, count = np.unique(np.stack([groups[voting], owner[voting]], 1), axis=0, return_counts=True)
    # per group, the component holding most of its samples is its surface
    pairs = pairs[np.lexsort((-count, pairs[:, 0]))]
    first = np.r_[True, pairs[1:, 0] != pairs[:-1, 0]]
    supported = np.zeros(len(comps), dtype=bool)
    supported[pairs[first, 1]] = True
    mask[face_tet[~supported[face_comp]]] = True
    return mask, int(len(comps))
