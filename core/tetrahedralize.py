"""The band tetrahedral mesh around a sampled surface, and conforming refinement of
tetrahedra.

The TetraQuad surface must cross tetrahedron *interiors*, so the input surface is never
given to the mesher.  :func:`band_tets` instead

1. normalises the samples to a box of unit diagonal (:class:`core.sampling.Normalization`);
2. covers an enclosing box with a *coarse* body-centred cubic (BCC) lattice of tets of
   mean edge H₀ = h·2^L (h = ``resolution``, H₀ ≈ 0.1–0.2 of the diagonal;
   :func:`lattice_tets`): congruent tets of mean-ratio quality 0.93, turned by a fixed
   generic rotation so that no lattice plane lines up with an input's axis-aligned
   faces.  It takes milliseconds and is deterministic;
3. refines it L times by regular 1→8 ("red") subdivision — every edge split at its
   midpoint, the inner octahedron cut along its shortest diagonal, which is conforming
   by construction and halves the mean edge — culling, before each subdivision, the
   tets that cannot hold band tets (distance from the centroid c_T to the samples minus
   the radius ρ_T of the tet's centroid ball too large);
4. keeps the *band*: tets whose centroid ball comes within r = ``band`` × h of a sample
   (so a tet holding a sample is always kept), plus the *closure* of the band — the
   morphological closing of {d < r} with a ball of radius R − r, computed on a voxel grid
   with Euclidean distance transforms (scipy.ndimage) — so holes in the input (the
   bunny's base) stay spanned by tets and the fit can close them.  A hole of radius a
   is spanned when a² < 2Rr − r²; R follows from ``close``, the largest hole radius
   (÷ diagonal) to span.  The closing also fills narrow crevices and thin interiors;
   those tets carry no samples.

Every step is deterministic: the same samples and parameters give the same band.

:func:`refine_creases` bisects the band's tets a sharp crease of the samples runs
through — judged by the spread of the samples' normals in each tet
(:func:`crease_spread`) — a few times, judging the children anew each time, within a
vertex budget; :func:`refine_marked` runs the bisection on the tets around the marked
ones only, and :func:`relocate` finds the samples' new tets among the children.

:func:`refine_tets` refines *marked* tets conformingly by longest-edge bisection
(Rivara): the set S of edges to split is closed under "a tet that has an edge in S has
its longest edge in S"; the edges of S that are the longest edge of every tet containing
them are split simultaneously (no tet holds two of them), and the closure is restored,
until S is empty.  Ties between equally long edges are broken by the edge's vertex
indices, so "longest" is one global order and neighbours agree.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import BuildError
from .params import BandParams
from .sampling import Normalization, Samples, _as_points, cell_keys, surface_tree
from .tetraquad import TET_EDGES, TetraQuad, orient_tets, tet_volumes

Progress = Callable[[str, float], None]
#: Coarsest mean edge length (× diagonal) of the lattice; finer levels come from red
#: refinement.
COARSE_EDGE = 0.15
#: Tets of the final band per occupied h-voxel per unit of band thickness in h, measured
#: on spheres and the bunny (±30 %); used to refuse over-budget requests before meshing.
TETS_PER_VOXEL = 7.0
#: The band's thickness is about 2·(band + ½·BALL_THICKNESS)·h: tets count when their
#: centroid ball (radius ≈ 0.6–0.8 h) reaches within band·h of a sample.
BALL_THICKNESS = 1.5
#: Share of the last subdivision's children that the final cull keeps (measured ~0.5).
SURVIVING_CHILDREN = 0.5
_SHIFT = np.int64(32)
_MASK = np.int64((1 << 32) - 1)


# ---------------------------------------------------------------------------------------
# edges


def edge_keys(tets: NDArray[np.int64]) -> NDArray[np.int64]:
    """(M, 6) keys lo·2³² + hi of the tets' edges (lo < hi: vertex indices)."""
    a = tets[:, TET_EDGES[:, 0]]
    b = tets[:, TET_EDGES[:, 1]]
    return (np.minimum(a, b) << _SHIFT) | np.maximum(a, b)


def _key_ends(keys: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    return keys >> _SHIFT, keys & _MASK


def _member(values: NDArray[np.int64], sorted_set: NDArray[np.int64]) -> NDArray[np.bool_]:
    """values ∈ sorted_set, by binary search (no sort of ``values``)."""
    if len(sorted_set) == 0:
        return np.zeros(values.shape, dtype=bool)
    idx = np.searchsorted(sorted_set, values)
    np.minimum(idx, len(sorted_set) - 1, out=idx)
    return sorted_set[idx] == values


def _longest_edges(vertices: NDArray[np.float64], keys: NDArray[np.int64]) -> NDArray[np.int64]:
    """Local index (0..5) of each tet's longest edge; ties → larger key (one global order)."""
    lo, hi = _key_ends(keys)
    d = vertices[hi] - vertices[lo]  # always hi − lo: equal edges give equal lengths
    length2 = np.einsum("mek,mek->me", d, d)
    top = length2 == length2.max(axis=1, keepdims=True)
    return np.argmax(np.where(top, keys, -1), axis=1)


def unique_edges(tets: ArrayLike) -> NDArray[np.int64]:
    """(E, 2) sorted vertex pairs of all distinct edges of the tets."""
    keys = np.unique(edge_keys(np.asarray(tets, dtype=np.int64)).ravel())
    lo, hi = _key_ends(keys)
    return np.stack([lo, hi], axis=1)


# ---------------------------------------------------------------------------------------
# refinement


def red_refine(
    vertices: NDArray[np.float64], tets: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """Regular 1→8 subdivision of every tet (conforming: each edge gets one midpoint).

    Four corner tets (v_i with the midpoints of its three edges) and four tets around the
    shortest diagonal of the inner octahedron.  Returns (vertices, tets, parent)."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(tets, dtype=np.int64)
    m = len(t)
    keys = edge_keys(t)
    uniq, inv = np.unique(keys.ravel(), return_inverse=True)
    lo, hi = _key_ends(uniq)
    mids = 0.5 * (v[lo] + v[hi])
    mid = (inv.reshape(m, 6) + len(v)).astype(np.int64)  # columns: 01 02 03 12 13 23
    v2 = np.concatenate([v, mids])
    m01, m02, m03, m12, m13, m23 = (mid[:, k] for k in range(6))
    t0, t1, t2, t3 = (t[:, k] for k in range(4))
    corners = [
        np.stack([t0, m01, m02, m03], 1),
        np.stack([m01, t1, m12, m13], 1),
        np.stack([m02, m12, t2, m23], 1),
        np.stack([m03, m13, m23, t3], 1),
    ]
    # inner octahedron: diagonals (m01,m23), (m02,m13), (m03,m12); equator cycles
    diag_len = np.stack(
        [
            np.linalg.norm(v2[m01] - v2[m23], axis=1),
            np.linalg.norm(v2[m02] - v2[m13], axis=1),
            np.linalg.norm(v2[m03] - v2[m12], axis=1),
        ],
        1,
    )
    choice = np.argmin(diag_len, axis=1)
    inner = np.empty((4, m, 4), dtype=np.int64)
    for c, (a, b, ring) in enumerate(_octahedron_tets(m01, m02, m03, m12, m13, m23)):
        sel = choice == c
        if not sel.any():
            continue
        for k in range(4):
            inner[k, sel] = np.stack([a[sel], b[sel], ring[k][sel], ring[(k + 1) % 4][sel]], 1)
    children = np.concatenate(corners + [inner[k] for k in range(4)])
    parent = np.tile(np.arange(m, dtype=np.int64), 8)
    # each child is the image of the same child of the reference tet under its parent's
    # affine map, so its orientation is the parent's times the reference child's (the
    # corner children's is the parent's: they are homotheties of it)
    flip = np.tile(tet_volumes(v, t) < 0, 8)
    flip[4 * m :] ^= _INNER_NEGATIVE[choice].T.ravel()
    children[flip, 2], children[flip, 3] = children[flip, 3].copy(), children[flip, 2].copy()
    return v2, children, parent


def _octahedron_tets(m01, m02, m03, m12, m13, m23):
    """The three ways of cutting the inner octahedron of :func:`red_refine` into four tets
    around a diagonal: (a, b, ring) per diagonal (a, b) — the tets (a, b, ring[k], ring[k+1])."""
    return [
        (m01, m23, [m02, m03, m13, m12]),
        (m02, m13, [m01, m03, m23, m12]),
        (m03, m12, [m01, m02, m23, m13]),
    ]


def _inner_negative() -> NDArray[np.bool_]:
    """(3, 4): whether inner tet k of each way of cutting the octahedron
    (:func:`_octahedron_tets`) is negatively oriented in a positively oriented tet."""
    ref = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    points = np.array([0.5 * (ref[i] + ref[j]) for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))])
    negative = np.zeros((3, 4), dtype=bool)
    for c, (a, b, ring) in enumerate(_octahedron_tets(*range(6))):
        tets = np.array([[a, b, ring[k], ring[(k + 1) % 4]] for k in range(4)])
        negative[c] = tet_volumes(points, tets) < 0
    return negative


_INNER_NEGATIVE = _inner_negative()


def refine_tets(
    vertices: ArrayLike, tets: ArrayLike, marked: ArrayLike, max_passes: int = 10_000
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """Conforming longest-edge bisection of the marked tets (each is split at least once).

    Old vertices keep their indices, new vertices (edge midpoints) are appended; every
    output tet is positively oriented and the mesh stays conforming (neighbours of split
    tets are split along the shared edges as needed).  Volumes are conserved exactly.

    Returns (vertices (N', 3), tets (M', 4) int64, parent (M',) int64: the input tet each
    output tet lies in).
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(tets, dtype=np.int64)
    mk = np.asarray(marked).reshape(-1)
    if mk.dtype != bool:
        idx = mk.astype(np.int64)
        mk = np.zeros(len(t), dtype=bool)
        mk[idx] = True
    if len(mk) != len(t):
        raise BuildError(f"marked must have one entry per tet: {len(mk)} for {len(t)} tets")
    t = orient_tets(v, t)
    parent = np.arange(len(t), dtype=np.int64)
    if not mk.any():
        return v.copy(), t, parent
    keys = edge_keys(t)
    longest = _longest_edges(v, keys)
    S = np.unique(keys[np.arange(len(t)), longest][mk])
    chunks = [v]
    n_vertices = len(v)
    vcat = v
    for _ in range(max_passes):
        if len(S) == 0:
            break
        # closure: a tet with an edge in S has its longest edge in S; only tets with two
        # corners among the ends of S's edges can hold one
        while True:
            ends = np.zeros(n_vertices, dtype=bool)
            for end in _key_ends(S):
                ends[end] = True
            candidates = np.flatnonzero(np.count_nonzero(ends[t], axis=1) >= 2)
            in_s = _member(keys[candidates], S)
            holds = in_s.any(axis=1)
            touched, in_s = candidates[holds], in_s[holds]
            new = np.setdiff1d(keys[touched, longest[touched]], S, assume_unique=False)
            if len(new) == 0:
                break
            S = np.union1d(S, new)
        # edges of S that are not the longest edge of some tet holding them must wait
        not_longest = in_s.copy()
        not_longest[np.arange(len(touched)), longest[touched]] = False
        blocked = np.unique(keys[touched][not_longest])
        sel = np.setdiff1d(S, blocked, assume_unique=True)
        tet_long_key = keys[touched, longest[touched]]
        splits = _member(tet_long_key, sel)
        split = np.zeros(len(t), dtype=bool)
        split[touched[splits]] = True
        lo, hi = _key_ends(sel)
        mids = 0.5 * (vcat[lo] + vcat[hi])
        mid_id = np.searchsorted(sel, tet_long_key[splits]) + n_vertices
        chunks.append(mids)
        n_vertices += len(sel)
        vcat = np.concatenate(chunks) if len(chunks) > 1 else v
        chunks = [vcat]
        ts = t[split]
        ls = longest[split]
        a_local = TET_EDGES[ls, 0]
        b_local = TET_EDGES[ls, 1]
        r = np.arange(len(ts))
        c1 = ts.copy()
        c1[r, b_local] = mid_id  # keeps corner a, midpoint replaces b
        c2 = ts.copy()
        c2[r, a_local] = mid_id
        keep = ~split
        t = np.concatenate([t[keep], c1, c2])
        parent = np.concatenate([parent[keep], parent[split], parent[split]])
        keys = np.concatenate([keys[keep], edge_keys(c1), edge_keys(c2)])
        longest = np.concatenate([longest[keep], _longest_edges(vcat, keys[len(t) - 2 * len(ts):])])
        S = np.setdiff1d(S, sel, assume_unique=True)
    else:
        raise BuildError(f"tet refinement did not finish in {max_passes} passes")
    return vcat, t, parent


#: Fewest samples a tet must hold for :func:`crease_spread` to judge their normals.
CREASE_MIN_SAMPLES = 3
#: Tets around the marked ones (vertex rings) that :func:`refine_marked` first refines
#: in; it grows the region until the closure of the bisection stays inside it.
REGION_RINGS = 3


def crease_spread(tet_of_sample: NDArray[np.int64], normals: NDArray[np.float64], n_tets: int) -> NDArray[np.float64]:
    """Per tet, the middle eigenvalue λ₂ of the mean normal tensor M_T = mean(n nᵀ) of
    its samples: the angle θ a crease through the tet turns its normals by, as
    λ₂ = sin²(θ/2) when both sides are equally represented (M_T's eigenvalues are then
    cos²(θ/2), sin²(θ/2) and 0, whatever the crease's direction).  M_T does not see a
    normal's sign, so a sample whose normal was oriented the wrong way changes nothing,
    and beyond 90° θ reads as 180° − θ: the two sides of a thin part (opposite normals)
    are not a crease.  A smooth patch across a tet of edge h and curvature κ gives
    λ₂ ≈ (κh)²/12 and normals scattered by σ radians about one direction σ²/2, both far
    below a sharp crease's.  0 for tets with fewer than CREASE_MIN_SAMPLES samples;
    ``tet_of_sample`` is −1 for samples in no tet."""
    inside = tet_of_sample >= 0
    ids, n = tet_of_sample[inside], normals[inside]
    count = np.bincount(ids, minlength=n_tets)
    judged = np.flatnonzero(count >= CREASE_MIN_SAMPLES)
    M = np.empty((len(judged), 3, 3))
    for a in range(3):
        for b in range(a, 3):
            M[:, a, b] = M[:, b, a] = np.bincount(ids, weights=n[:, a] * n[:, b], minlength=n_tets)[judged]
    M /= count[judged, None, None]
    spread = np.zeros(n_tets)
    spread[judged] = np.linalg.eigvalsh(M)[:, 1]
    return spread


def refine_marked(
    vertices: NDArray[np.float64], tets: NDArray[np.int64], marked: NDArray[np.bool_]
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """:func:`refine_tets` of the marked tets, run on the tets within a few vertex rings
    of them only: the rest is kept as it is when no edge it shares with that region was
    split (the bisection's closure stayed inside), else the region grows.  The same
    contract as :func:`refine_tets` (tets of the region come last), in time that grows
    with the marked tets, not the mesh."""
    t = tets

    def touching(region: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """The tets sharing a vertex with the tets of ``region``."""
        corners = np.zeros(len(vertices), dtype=bool)
        corners[t[region].ravel()] = True
        return corners[t].any(axis=1)

    rings = REGION_RINGS
    while True:
        region = marked
        for _ in range(rings):
            region = touching(region)
        if region.all():
            return refine_tets(vertices, t, marked)
        inner = np.flatnonzero(region)
        v, sub, parent = refine_tets(vertices, t[inner], marked[inner])
        rest = np.flatnonzero(~region)
        beside = np.flatnonzero(touching(region) & ~region)
        shared = np.intersect1d(edge_keys(t[inner]).ravel(), edge_keys(t[beside]).ravel())
        if _member(shared, np.unique(edge_keys(sub))).all():
            return v, np.concatenate([t[rest], sub]), np.concatenate([rest, inner[parent]])
        rings *= 2


def relocate(vertices: NDArray[np.float64], tets: NDArray[np.int64], parent: NDArray[np.int64],
             tet_of_sample: NDArray[np.int64], points: NDArray[np.float64]) -> NDArray[np.int64]:
    """Each sample's tet after a refinement whose output tet j lies in input tet
    ``parent[j]``: kept tets are looked up, the samples of split ones located among the
    children only (−1 stays −1)."""
    children = np.bincount(parent)
    only_child = np.full(len(children), -1, dtype=np.int64)
    single = children[parent] == 1
    only_child[parent[single]] = np.flatnonzero(single)
    out = np.full(len(tet_of_sample), -1, dtype=np.int64)
    inside = np.flatnonzero(tet_of_sample >= 0)
    out[inside] = only_child[tet_of_sample[inside]]
    split = inside[children[tet_of_sample[inside]] > 1]
    if len(split):
        candidates = np.flatnonzero(~single)
        used, corners = np.unique(tets[candidates], return_inverse=True)
        found = TetraQuad(vertices[used], corners.reshape(-1, 4), np.zeros((len(used), 4, 4))).locate(points[split])
        out[split] = np.where(found >= 0, candidates[np.maximum(found, 0)], -1)
    return out


def refine_creases(
    vertices: NDArray[np.float64], tets: NDArray[np.int64], points: NDArray[np.float64],
    normals: NDArray[np.float64], tet_of_sample: NDArray[np.int64], angle: float, levels: int,
    max_vertices: int | None = None, max_tets: int | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64], list[int]]:
    """Bisect the tets a crease sharper than ``angle`` degrees runs through
    (:func:`crease_spread` above sin²(angle/2)), ``levels`` times, each time judging the
    children anew, so the refinement follows the crease and stops where a tet's samples
    lie on one side of it.  A cubic field rounds a crease over about one tet; each level
    narrows that band.  Within ``max_vertices`` (the sharpest tets first when a level
    would exceed it, then no more levels) and ``max_tets``.

    Returns (vertices, tets (positively oriented, conforming), each sample's tet, the
    tets bisected per level).
    """
    counts: list[int] = []
    v, t, ids = vertices, tets, tet_of_sample
    threshold = math.sin(math.radians(angle) / 2.0) ** 2
    for _ in range(int(levels)):
        spread = crease_spread(ids, normals, len(t))
        marked = spread > threshold
        if not marked.any():
            break
        v2, t2, parent = refine_marked(v, t, marked)
        full = max_vertices is not None and len(v2) > max_vertices
        if full:
            # the vertices a level adds grow with the tets it bisects: the sharpest share
            # that fits
            share = max(max_vertices - len(v), 0) / (len(v2) - len(v))
            keep = np.argsort(-spread, kind="stable")[: int(share * np.count_nonzero(marked))]
            if len(keep) == 0:
                break
            marked = np.zeros(len(t), dtype=bool)
            marked[keep] = True
            v2, t2, parent = refine_marked(v, t, marked)
            if len(v2) > max_vertices:
                break
        if max_tets is not None and len(t2) > max_tets:
            break
        counts.append(int(np.count_nonzero(marked)))
        ids = relocate(v2, t2, parent, ids, points)
        v, t = v2, t2
        if full:
            break
    return v, t, ids, counts


# ---------------------------------------------------------------------------------------
# the band


#: The coarse lattice's orientation: a fixed rotation (about a generic axis, by a generic
#: angle) so that no lattice plane, edge or vertex lines up with the axis-aligned planes,
#: creases and symmetry planes that modelled inputs are made of (a sample plane through
#: lattice vertices would put zeros of the fitted field exactly on vertices).
LATTICE_AXIS = np.array([1.0, math.sqrt(2.0), math.sqrt(3.0)]) / math.sqrt(6.0)
LATTICE_ANGLE = 0.7236
#: The lattice's offset from the box's centre, in cells (generic for the same reason).
LATTICE_SHIFT = np.array([0.2137, 0.3571, 0.4619])
#: Mean edge of the BCC lattice of cell edge 1: 3 axis edges and 3 centre-to-centre edges
#: of length 1 and 8 corner-to-centre edges of length √3/2 per cell.
BCC_MEAN_EDGE = (6.0 + 8.0 * math.sqrt(3.0) / 2.0) / 14.0


def _rotation(axis: NDArray[np.float64], angle: float) -> NDArray[np.float64]:
    """Rotation matrix about a unit axis (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def bcc_tets(cells: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """The body-centred cubic tetrahedralization of a block of n₀×n₁×n₂ unit cells
    (corners at integer points, centres at half-integer points), positively oriented.

    Each interior face between two cells (centres c_in, c_out one apart along axis a)
    with its four edges P–Q gives the four tets (c_in, c_out, P, Q): all congruent, with
    two edges of length 1 and four of √3/2 (mean-ratio quality 0.93), twelve per cell.
    Regular 1→8 refinement cutting the inner octahedron along its shortest diagonal
    (:func:`red_refine`) splits each into eight of the same shape, so every level of the
    band keeps this quality.  The tets cover at least the box between the outermost
    cells' centres."""
    n = np.asarray(cells, dtype=np.int64).reshape(3)
    if (n < 2).any():
        raise BuildError(f"a lattice block needs at least 2 cells along each axis, got {n.tolist()}")
    corners = np.stack(np.meshgrid(*[np.arange(m + 1) for m in n], indexing="ij"), -1).reshape(-1, 3)
    centres = np.stack(np.meshgrid(*[np.arange(m) for m in n], indexing="ij"), -1).reshape(-1, 3)
    vertices = np.vstack([corners.astype(np.float64), centres + 0.5])
    n_corners = len(corners)

    def corner_id(i):
        return (i[0] * (n[1] + 1) + i[1]) * (n[2] + 1) + i[2]

    def centre_id(i):
        return n_corners + (i[0] * n[1] + i[1]) * n[2] + i[2]

    tets = []
    for a in range(3):
        b, c = [x for x in range(3) if x != a]
        cell_in = centres[centres[:, a] < n[a] - 1].T
        cell_out = cell_in.copy()
        cell_out[a] += 1
        c_in, c_out = centre_id(cell_in), centre_id(cell_out)
        ring = []
        for db, dc in ((0, 0), (1, 0), (1, 1), (0, 1)):
            q = cell_out.copy()
            q[b] += db
            q[c] += dc
            ring.append(corner_id(q))
        for k in range(4):
            tets.append(np.stack([c_in, c_out, ring[k], ring[(k + 1) % 4]], 1))
    t = np.concatenate(tets)
    return vertices, orient_tets(vertices, t)


def lattice_tets(lower: ArrayLike, upper: ArrayLike, edge_length: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Tets covering the box [lower, upper] whose mean edge length is ``edge_length``:
    :func:`bcc_tets` of cell edge s = edge_length / BCC_MEAN_EDGE, turned by the fixed
    rotation (LATTICE_AXIS, LATTICE_ANGLE) and shifted by LATTICE_SHIFT cells about the
    box's centre, with at least one cell to spare beyond the box on every side.
    Deterministic: the same box gives the same tets."""
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    s = float(edge_length) / BCC_MEAN_EDGE
    rotation = _rotation(LATTICE_AXIS, LATTICE_ANGLE)
    centre = 0.5 * (lower + upper)
    # the box's corners in the lattice's frame (rows are points: x = centre + u Rᵀ)
    box = np.array([[(upper if (i >> k) & 1 else lower)[k] for k in range(3)] for i in range(8)])
    u = (box - centre) @ rotation / s
    first = np.floor(u.min(axis=0) - LATTICE_SHIFT) - 2.0  # spare cells of centres beyond the box
    cells = (np.ceil(u.max(axis=0) - LATTICE_SHIFT) + 2.0 - first).astype(np.int64)
    v, t = bcc_tets(cells)
    return centre + ((v + first + LATTICE_SHIFT) * s) @ rotation.T, t


def mean_edge_length(vertices: NDArray[np.float64], tets: NDArray[np.int64]) -> float:
    """Mean length of the distinct edges of a tet mesh."""
    e = unique_edges(tets)
    return float(np.linalg.norm(vertices[e[:, 1]] - vertices[e[:, 0]], axis=1).mean())


def _tet_spheres(v: NDArray[np.float64], t: NDArray[np.int64]):
    """Centroids and the radius of the centroid-centred ball holding each tet (corner
    by corner, on (T, 3) arrays: the sums and roots of the (T, 4, 3) mean and norm in
    their order, at a third of their time)."""
    p = [v[t[:, k]] for k in range(4)]
    c = (((p[0] + p[1]) + p[2]) + p[3]) / 4.0
    r2 = np.zeros(len(t))
    for corner in p:
        d = corner - c
        np.maximum(r2, d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2], out=r2)
    return c, np.sqrt(r2)


def occupied_voxels(points: NDArray[np.float64], size: float) -> int:
    """Number of distinct cubes of edge ``size`` that hold at least one point."""
    return int(len(np.unique(cell_keys(np.floor(points / size).astype(np.int64)))))


def estimate_band_tets(points: ArrayLike, params: BandParams, area: float | None = None) -> float:
    """A-priori size of :func:`band_tets`' result (before any meshing), see :func:`_estimate`."""
    p = _as_points(points)
    return _estimate(Normalization.from_points(p).forward(p), params, area)


def _estimate(q: NDArray[np.float64], params: BandParams, area: float | None = None) -> float:
    """:func:`estimate_band_tets` of samples ``q`` in the unit-diagonal frame: the larger
    of the number of occupied voxels of edge h × the band thickness in h (dense samples)
    and the surface's normalised area ÷ h² (core.budget; samples sparser than h leave
    voxels empty that the band and its closure still fill).  ``area`` defaults to the
    samples' own estimate (core.sampling.sample_areas)."""
    from .budget import band_tets_from_area
    from .sampling import sample_areas

    h = float(params.resolution)
    if area is None:
        area = len(q) * sample_areas(q)
    estimate = band_tets_from_area(area, h)
    if h >= 1e-6:  # voxel keys stay well inside int64
        estimate = max(estimate, TETS_PER_VOXEL * (2.0 * params.band + BALL_THICKNESS) * occupied_voxels(q, h))
    return float(estimate)


class _VoxelField:
    """Distances to the samples on a voxel grid, and the closure of the band.

    d = Euclidean distance transform (scipy.ndimage) from the voxels holding samples; a
    lower bound of the true distance at x is d(voxel of x) − √3·voxel (``slack``).  The closure is
    the morphological closing of the band {d < r} with a ball of radius R − r:
    kept = complement of the (R − r)-dilation of {d ≥ R} (a second transform)."""

    def __init__(self, q: NDArray[np.float64], r: float, R: float, voxel: float) -> None:
        from scipy import ndimage

        pad = R + 3 * voxel
        self.lower = q.min(axis=0) - pad
        self.voxel = voxel
        #: |true distance − grid distance| ≤ slack: the transform measures between voxel
        #: centres, and each end — the point, the sample — lies within half a voxel
        #: diagonal, √3/2 · voxel, of its voxel's centre
        self.slack = math.sqrt(3.0) * voxel
        dims = np.ceil((q.max(axis=0) + pad - self.lower) / voxel).astype(np.int64) + 1
        self.dims = dims
        occ = np.zeros(tuple(dims), dtype=bool)
        idx = np.floor((q - self.lower) / voxel).astype(np.int64)
        occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
        d = ndimage.distance_transform_edt(~occ, sampling=voxel)
        self.to_samples = d.astype(np.float32)
        self.closes = R > 1.05 * r + 1e-12
        if self.closes:
            far = d >= R
            del d
            dd = ndimage.distance_transform_edt(~far, sampling=voxel)
            self.keep = dd > (R - r)
            # a lower bound of the distance from each voxel to the kept region (for culling
            # coarse tets), from the two transforms, both 1-Lipschitz: a kept voxel y has
            # dd(y) > R − r and, not being far, d(y) < R, so |x − y| > (R − r) − dd(x)
            # and |x − y| > d(x) − R
            self.to_keep = np.maximum((R - r) - dd, self.to_samples - R).astype(np.float32)
            del dd

    def _index(self, x: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        idx = np.floor((x - self.lower) / self.voxel).astype(np.int64)
        inside = ((idx >= 0) & (idx < self.dims)).all(axis=1)
        return np.clip(idx, 0, self.dims - 1), inside

    def contains(self, x: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether x lies in the closure of the band (False off the grid)."""
        if not self.closes:
            return np.zeros(len(x), dtype=bool)
        idx, inside = self._index(x)
        return inside & self.keep[idx[:, 0], idx[:, 1], idx[:, 2]]

    def sample_distance_lower_bound(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """A lower bound of the distance from x to the nearest sample (clamping x onto the
        grid box never increases its distance to points inside it)."""
        idx, _ = self._index(x)
        return self.to_samples[idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.float64) - self.slack

    def closure_distance_lower_bound(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """A lower bound of the distance from x to the closure region (inf without one)."""
        if not self.closes:
            return np.full(len(x), np.inf)
        idx, _ = self._index(x)
        return self.to_keep[idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.float64) - self.slack


class _NearestSamples:
    """Distance from query points to the nearest sample, cut off at a bound.

    Exact k-d tree queries are slow away from a densely sampled surface (many nearly
    equidistant candidates), so a decimated copy (one sample per voxel of edge δ/√3,
    every sample within δ of its representative) answers first: d ∈ [d̃ − δ, d̃].  Only
    points whose answer depends on the difference are queried exactly."""

    def __init__(self, q: NDArray[np.float64], delta: float) -> None:
        self.q = q
        self.delta = float(delta)
        _, first = np.unique(cell_keys(np.floor(q / (self.delta / math.sqrt(3.0))).astype(np.int64)), return_index=True)
        self.representatives = first
        self.exact = surface_tree(q)
        self.coarse = surface_tree(q[first])

    def within(self, x: NDArray[np.float64], radius: NDArray[np.float64] | float) -> NDArray[np.bool_]:
        """Whether a sample lies within ``radius`` (per point or scalar) of each point."""
        x = np.asarray(x, dtype=np.float64)
        rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(x),))
        if len(x) == 0:
            return np.zeros(0, dtype=bool)
        bound = float(rad.max()) + self.delta
        d_coarse, _ = self.coarse.query(x, distance_upper_bound=bound * (1 + 1e-9) + 1e-12, workers=-1)
        yes = d_coarse < rad
        maybe = ~yes & (d_coarse - self.delta < rad)
        if maybe.any():
            ids = np.flatnonzero(maybe)
            d, _ = self.exact.query(x[ids], distance_upper_bound=float(rad[ids].max()) * (1 + 1e-9) + 1e-12, workers=-1)
            yes[ids] = d < rad[ids]
        return yes

    def nearest(self, x: NDArray[np.float64], exact: bool = True) -> NDArray[np.int64]:
        """Index of the nearest sample (for points known to be near the samples); with
        ``exact=False`` a sample within δ of being the nearest (decimated tree)."""
        x = np.asarray(x, dtype=np.float64)
        if exact:
            return np.asarray(self.exact.query(x, workers=-1)[1], dtype=np.int64)
        return self.representatives[np.asarray(self.coarse.query(x, workers=-1)[1], dtype=np.int64)]


#: Most voxels along an axis of the closure grid (its memory is counted in the budget).
MAX_GRID_CELLS = 256
#: Voxels along an axis of the coarse grid that bounds a large closure from below.
COARSE_GRID_CELLS = 64


def _grid_voxel(q: NDArray[np.float64], R: float, h: float) -> float:
    """Voxel edge of the closure grid: h/2, coarser where the grid (box + 2·(R + 3 voxels)
    of padding) would exceed MAX_GRID_CELLS along an axis."""
    extent = float((q.max(axis=0) - q.min(axis=0)).max()) + 2.0 * R
    return max(h / 2.0, (R + 1.0) / 256.0, extent / (MAX_GRID_CELLS - 8))


def _grid_voxels(q: NDArray[np.float64], R: float, voxel: float) -> float:
    pad = R + 3 * voxel
    dims = np.ceil((q.max(axis=0) - q.min(axis=0) + 2 * pad) / voxel) + 1
    return float(np.prod(dims))


def band_tets(
    samples: Samples, params: BandParams, progress: Progress | None = None, info: dict | None = None,
    area: float | None = None, budget=None,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Tets of a band around the samples (any units) whose interiors the surface
    crosses: :func:`unit_band_tets` of the samples normalised to a unit diagonal
    (:class:`core.sampling.Normalization`), returned in the samples' coordinates."""
    if len(samples.points) < 4:
        raise BuildError(f"need at least 4 samples to build a band, got {len(samples.points)}")
    norm = Normalization.from_points(samples.points)
    v, t = unit_band_tets(norm.forward(samples.points), params, progress, info, area, budget)
    return norm.inverse(v), t  # a similarity keeps the orientation


def unit_band_tets(
    q: NDArray[np.float64], params: BandParams, progress: Progress | None = None, info: dict | None = None,
    area: float | None = None, budget=None,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Tets of a band around samples ``q`` (S ≥ 4, 3) given in the unit-diagonal frame
    (validated, :class:`core.sampling.Samples`), whose interiors the surface crosses.

    Keeps tets whose bounding ball comes within ``params.band`` × ``params.resolution``
    of a sample, and spans holes up to ``params.close`` (module doc).  BuildError
    (naming the budget and the estimate) when the band would hold more than
    ``params.max_tets`` tets, or the build more memory than ``params.max_memory`` —
    checked against the estimates before each large allocation (``budget``, a
    core.budget.Budget, overrides the memory part).  ``area`` is the surface's area ÷
    diagonal² when known (a mesh's), else estimated from the samples.
    progress(stage, fraction) is called per stage.  ``info``, if given, is filled with
    timings and counts.

    Returns (vertices (N,3) float64 in the frame of ``q``, tets (M,4) int64,
    positively oriented, conforming, only vertices that tets use).
    """
    params.validate()
    t_start = time.perf_counter()
    h, band, max_tets = float(params.resolution), float(params.band), int(params.max_tets)
    from .budget import BYTES_PER_CHILD, Budget, build_bytes, closure_tets, shell_volume
    from .sampling import sample_areas

    report = progress or (lambda stage, fraction=0.0: None)
    r = band * h
    if budget is None:
        budget = Budget.of(max_tets, float(params.max_memory))
    samples = len(q)
    if area is None:
        area = samples * sample_areas(q)

    estimate = _estimate(q, params, area)
    budget.check(samples, estimate)

    # closure radius: a hole of radius a stays spanned when a² < 2Rr − r²
    a = float(params.close)
    R = max(1.05 * r, 1.1 * (a * a + r * r) / (2.0 * r))
    voxel = _grid_voxel(q, R, h)
    voxels = _grid_voxels(q, R, voxel)
    budget.check(samples, estimate, voxels)
    report("band: distance field", 0.0)
    if voxels > 8 * COARSE_GRID_CELLS**3:
        # a closure that fills a volume (fine resolutions widen it) can need far more tets
        # than the shell: a lower bound of it from a coarse grid refuses those in a
        # fraction of the fine grid's time
        coarse_voxel = max(voxel, float((q.max(axis=0) - q.min(axis=0)).max() + 2.0 * R) / (COARSE_GRID_CELLS - 8))
        coarse = _VoxelField(q, r, R, coarse_voxel)
        if coarse.closes:
            from scipy import ndimage

            inner = float(np.count_nonzero(ndimage.binary_erosion(coarse.keep))) * coarse_voxel**3
            lower = estimate + closure_tets(max(inner - shell_volume(area, h), 0.0), h)
            budget.check(samples, lower, voxels, what="the band and its closure")
        del coarse

    # coarse lattice over the box, its mean edge h·2^L
    levels = max(0, int(round(math.log2(COARSE_EDGE / h))))
    coarse = h * 2.0**levels
    field = _VoxelField(q, r, R, voxel)
    if field.closes:
        # tets fill the closure beyond the band's own shell (the volume of the tets the
        # area estimate counts) too
        extra = float(np.count_nonzero(field.keep)) * voxel**3 - shell_volume(area, h)
        estimate += closure_tets(max(extra, 0.0), h)
        budget.check(samples, estimate, voxels, what="the band and its closure")
    nearest = _NearestSamples(q, h)
    report("band: lattice", 0.1)
    t0 = time.perf_counter()
    v, t = lattice_tets(q.min(axis=0) - (r + h), q.max(axis=0) + (r + h), coarse)
    t_lattice = time.perf_counter() - t0

    t_refine = time.perf_counter()
    for level in range(levels + 1):
        c, rho = _tet_spheres(v, t)
        last = level == levels
        if not last:
            # keep tets that may hold band tets: a child's ball sticks out of the parent
            # tet by at most its radius (≤ ρ/2 + slack); the voxel field decides where
            # it is clear, k-d tree queries where it is not
            reach = r + 0.6 * rho
            lb = field.sample_distance_lower_bound(c) - rho
            near = lb < reach
            ub = lb + 2.0 * field.slack
            unsure = near & (ub >= reach)
            near[unsure] = nearest.within(c[unsure], (reach + rho)[unsure])
            keep = near | (field.closure_distance_lower_bound(c) < rho + h)
            t = t[keep]
            if level == levels - 1:
                # about half of the last subdivision's children survive the final cull
                predicted = SURVIVING_CHILDREN * 8 * len(t)
                budget.check(samples, predicted, voxels)
            budget.check_memory(build_bytes(samples, 0, voxels) + BYTES_PER_CHILD * 8 * len(t), "refining the band")
            v, t, _ = red_refine(v, t)

            report("band: refining", 0.2 + 0.7 * (level + 1) / (levels + 1))
        else:
            # the tet's bounding ball comes within r of a sample: decided on the voxel
            # field where it is clear, by k-d tree queries where it is not
            d_grid = field.sample_distance_lower_bound(c) + field.slack  # ≈ distance
            sure_in = d_grid + field.slack - rho < r
            maybe = ~sure_in & (d_grid - field.slack - rho < r)
            in_band = sure_in.copy()
            in_band[maybe] = nearest.within(c[maybe], (r + rho)[maybe])
            keep = in_band.copy()
            keep |= field.contains(c)
            t = t[keep]
    budget.check_tets(len(t))
    if len(t) == 0:
        raise BuildError("the band is empty: no tets near the samples")
    used, inverse = np.unique(t, return_inverse=True)
    v = v[used]
    t = inverse.reshape(-1, 4).astype(np.int64)
    report("band: done", 1.0)
    if info is not None:
        info.update(
            seconds_lattice=t_lattice,
            seconds_refine=time.perf_counter() - t_refine,
            seconds=time.perf_counter() - t_start,
            levels=levels,
            coarse_edge=coarse,
            mean_edge=mean_edge_length(v, t),
            estimate=estimate,
            memory_estimate=build_bytes(samples, estimate, voxels),
            grid_voxels=voxels,
            tets=int(len(t)),
            vertices=int(len(v)),
            closure_radius=R,
        )
    return v, t
