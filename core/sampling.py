"""Surface samples for reconstruction.

* :func:`sample_surface` — area-uniform points on a triangle mesh with their unit face
  normals (seedable, deterministic).
* :func:`estimate_normals` — normals for bare point clouds: PCA over the k nearest
  neighbours (over one sheet where a neighbourhood reaches across a thin plate, shifted
  off creases), oriented consistently by propagation along a minimum spanning tree of
  the kNN graph of the points flattened onto their sheets (Hoppe et al. 1992) and
  flipped outward per connected component.
* :func:`winding_numbers` — the generalised winding number of an oriented point cloud
  (Barill et al. 2018), which tells inside from outside away from the samples.
* :class:`Normalization` — the similarity p' = s (p − c) that maps the input into a box
  of unit diagonal, so every tolerance of the pipeline is relative to the diagonal, and
  its inverse for vertices and quadrics, so results come back in the input's units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import spd
from .errors import BuildError
from .tetraquad import MAX_COORDINATE

#: Relative thickness (smallest principal extent ÷ bounding-box diagonal) below which an
#: input counts as flat: it encloses no volume, so it cannot become a watertight TetraQuad.
FLAT_TOLERANCE = 1e-6
#: Smallest bounding-box diagonal accepted (cubes of lengths stay normal float64 numbers).
MIN_SIZE = 1e-30


def check_coordinates(points: NDArray[np.float64], name: str = "coordinates") -> None:
    """Raise BuildError when a coordinate's magnitude exceeds MAX_COORDINATE."""
    if points.size:
        top = float(np.abs(points).max())
        if top > MAX_COORDINATE:
            raise BuildError(
                f"{name} reach {top:.3g}; coordinates up to {MAX_COORDINATE:.0e} in magnitude are supported (scale or move the input)"
            )


def bounding_diagonal(points: NDArray[np.float64]) -> float:
    """Length of the bounding-box diagonal, computed without overflow or underflow."""
    extent = points.max(axis=0) - points.min(axis=0)
    top = float(extent.max())
    if top == 0.0 or not np.isfinite(top):
        return top
    return top * float(np.sqrt(np.sum((extent / top) ** 2)))


class Samples(NamedTuple):
    """Oriented surface samples, validated once (:meth:`of`) and trusted by every later
    stage: points (S, 3) finite float64, normals (S, 3) of unit length (or None before
    they are estimated).  Unpacks as ``points, normals``."""

    points: NDArray[np.float64]
    normals: NDArray[np.float64] | None

    @classmethod
    def of(cls, points: ArrayLike, normals: ArrayLike | None = None) -> "Samples":
        """Checked samples: BuildError (one line) on an empty or non-(S, 3) array, NaN or
        infinite values, normals of another shape or of zero length; normals come back
        normalised."""
        p = _as_points(points, "surface samples")
        if normals is None:
            return cls(p, None)
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != p.shape:
            raise BuildError(
                f"{len(n) if n.ndim else 0} normals for {len(p)} samples: normals must have the shape of the points {p.shape}, got {n.shape}"
            )
        if not np.isfinite(n).all():
            raise BuildError("normals contain NaN or infinite values")
        length = np.linalg.norm(n, axis=1)
        if (length <= 0).any():
            raise BuildError(f"{int((length <= 0).sum())} normals are zero vectors")
        return cls(p, n / length[:, None])


# ---------------------------------------------------------------------------------------
# validation


def _as_points(points: ArrayLike, name: str = "points") -> NDArray[np.float64]:
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise BuildError(f"{name} must be a numeric (N, 3) array") from None
    if p.size == 0:
        raise BuildError(f"the input is empty: no {name}")
    if p.ndim != 2 or p.shape[1] != 3:
        raise BuildError(f"{name} must have shape (N, 3), got {p.shape}")
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        raise BuildError(
            f"{name} contain NaN or infinite coordinates ({int(bad.sum())} of {len(p)}, first at index {int(np.argmax(bad))})"
        )
    check_coordinates(p, name)
    return np.ascontiguousarray(p)


def _thickness(points: NDArray[np.float64]) -> tuple[float, float]:
    """(smallest principal extent, bounding-box diagonal) of a point set."""
    diag = bounding_diagonal(points)
    if diag == 0.0 or len(points) < 4:
        return 0.0, diag
    centred = (points - points.mean(axis=0)) / diag
    thick = _normalised_thickness(centred)
    return thick * diag, diag


def _normalised_thickness(centred: NDArray[np.float64]) -> float:
    # the smallest singular direction of the centred points is the plane normal
    _, _, vt = np.linalg.svd(centred[:: max(1, len(centred) // 20000)], full_matrices=False)
    proj = centred @ vt[-1]
    return float(proj.max() - proj.min())


def check_not_flat(points: ArrayLike, what: str = "the input") -> None:
    """Raise BuildError when all points lie (nearly) in one plane or on one line."""
    p = _as_points(points)
    thick, diag = _thickness(p)
    if diag == 0.0:
        raise BuildError(f"{what} has zero size: all {len(p)} points coincide")
    if thick <= FLAT_TOLERANCE * diag:
        raise BuildError(
            f"{what} is flat (all points lie in one plane, thickness {thick:.3g} for a diagonal of {diag:.3g}), so it encloses no volume"
        )


# ---------------------------------------------------------------------------------------
# sampling


def face_areas_normals(
    vertices: NDArray[np.float64], faces: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Areas |(b − a) × (c − a)| / 2 and unit normals of triangles (zero normal if degenerate)."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    normals = np.zeros_like(cross)
    ok = norm > 0
    normals[ok] = cross[ok] / norm[ok, None]
    return 0.5 * norm, normals


def sample_surface(
    vertices: ArrayLike,
    faces: ArrayLike,
    count: int = 100_000,
    seed: int | None = 0,
    allow_flat: bool = False,
) -> Samples:
    """Area-uniform random points on a triangle mesh and their unit face normals.

    Faces are drawn with probability area / total area; within a face the point is
    a + u (b − a) + v (c − a) with (u, v) uniform on the unit triangle (reflected
    when u + v > 1).  The normal is the face's (b − a) × (c − a), normalised.  The same
    ``seed`` gives the same samples.

    Raises BuildError (one line) for: no vertices, no faces, NaN/inf coordinates,
    face indices out of range, zero total area, a single triangle, or — unless
    ``allow_flat`` — a flat mesh (all vertices in one plane: it encloses no volume).

    Returns :class:`Samples` (points (count, 3), unit normals (count, 3), float64).
    """
    v = _as_points(vertices, "vertices")
    if faces is None:
        raise BuildError("the mesh has no faces (a point cloud needs estimate_normals instead)")
    f = np.asarray(faces)
    if f.size == 0:
        raise BuildError("the mesh has no faces")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise BuildError(f"faces must be an integer (F, 3) array of triangles, got shape {f.shape} and dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise BuildError(f"face indices out of range: valid vertex indices are 0..{len(v) - 1}")
    count = int(count)
    if count < 1:
        raise BuildError(f"the sample count must be at least 1, got {count}")
    used = v[np.unique(f)]
    diag = bounding_diagonal(used)
    if diag < MIN_SIZE:
        raise BuildError(f"the mesh has zero size (bounding-box diagonal {diag:.3g})" if diag > 0 else "the mesh has zero size: all its vertices coincide")
    # areas and normals of the mesh scaled to unit diagonal: relative tests, no
    # underflow or overflow of the squares at any scale
    areas, normals = face_areas_normals((v - used.min(axis=0)) / diag, f)
    total = float(areas.sum())
    if not np.isfinite(total) or total <= 1e-12:
        raise BuildError(f"the mesh has zero surface area ({len(f)} degenerate faces)")
    if int((areas > 0).sum()) == 1 and not allow_flat:
        raise BuildError("the mesh is a single triangle, so it encloses no volume")
    if not allow_flat:
        check_not_flat(used, "the mesh")

    rng = np.random.default_rng(seed)
    cdf = np.cumsum(areas)
    face = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    face = np.minimum(face, len(f) - 1)
    uv = rng.random((count, 2))
    flip = uv.sum(axis=1) > 1.0
    uv[flip] = 1.0 - uv[flip]
    tri = v[f[face]]
    points = tri[:, 0] + uv[:, :1] * (tri[:, 1] - tri[:, 0]) + uv[:, 1:] * (tri[:, 2] - tri[:, 0])
    return Samples(points, normals[face])


# ---------------------------------------------------------------------------------------
# scans: outliers and noise

#: Neighbours joined in the orientation graph of :func:`estimate_normals`.
GRAPH_NEIGHBOURS = 12
#: The normals' neighbourhood radius is at least this many noise levels.
NOISE_RADII = 8.0
#: Most neighbours of the PCA normals of a noisy scan.
MAX_NORMAL_NEIGHBOURS = 128
#: Neighbourhoods of more than this many points are computed at every (k / it)-th point
#: only and shared with the points nearest to it.
PCA_NEIGHBOURS_PER_POINT = 32
#: Neighbourhoods (of the nearest PCA centres) a point chooses its normal from.
SHIFTED_CANDIDATES = 8
#: A point keeps the nearest of them unless its surface variation is more than this many
#: times the least: noise alone moves a variation over k ≥ 16 points by its sampling
#: error (relative standard deviation √(2/k) ≤ 0.35), while a neighbourhood reaching over
#: a crease or across a plate adds the other side's offset² to λ₀, several times the noise's.
SHIFT_VARIATION = 2.0
#: A neighbourhood holds two sheets (the two sides of a plate thinner than its radius)
#: when its offsets along the PCA normal split into two groups whose means are this many
#: pooled standard deviations apart (Ashman's D of the 2-means split): the halves of one
#: Gaussian give about 2.7, of a uniform spread (a clean curved patch) about 3.5.
SHEET_SEPARATION = 4.0
#: ... and both groups hold at least this many points (the few points of the other sheet
#: that a neighbourhood just reaching it holds are far off its own sheet: they matter most).
SHEET_POINTS = 3
#: The centre's own sheet is fitted alone when it holds this many points (a quadric
#: height field has six coefficients).
OWN_SHEET_POINTS = 7


def _pca(nb: NDArray[np.float64], weight: NDArray[np.float64] | None = None) -> tuple[NDArray, NDArray, NDArray]:
    """(weighted mean (n, 3), eigenvalues (n, 3) ascending and eigenvectors (n, 3, 3),
    as columns, of the weighted scatter) of the neighbourhoods ``nb`` (n, k, 3); the first
    column is the PCA normal."""
    if weight is None:
        mean = nb.mean(axis=1)
        local = nb - mean[:, None]
        return (mean, *np.linalg.eigh(np.einsum("nki,nkj->nij", local, local)))
    mean = _weighted_mean(nb, weight)
    local = nb - mean[:, None]
    return (mean, *np.linalg.eigh(np.einsum("nk,nki,nkj->nij", weight, local, local)))


def _weighted_mean(nb: NDArray[np.float64], weight: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.einsum("nk,nki->ni", weight, nb) / weight.sum(axis=1)[:, None]


def _sheet_split(offsets: NDArray[np.float64]) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """(split (n,), boundary (n,)) of neighbourhoods by their offsets (n, k) along the PCA
    normal: the 2-means split (Otsu's, maximal between-group variance
    k₁k₂/k² (μ₁ − μ₂)², over the sorted offsets) counts as two sheets when its groups
    are SHEET_SEPARATION pooled standard deviations apart and each holds SHEET_POINTS
    points; boundary = (μ₁ + μ₂) / 2."""
    n, k = offsets.shape
    if k < SHEET_POINTS + OWN_SHEET_POINTS:
        return np.zeros(n, dtype=bool), np.zeros(n)
    w = np.sort(offsets, axis=1)
    c, c2 = np.cumsum(w, axis=1), np.cumsum(w * w, axis=1)
    left = np.arange(1, k)
    m1 = c[:, :-1] / left
    m2 = (c[:, -1:] - c[:, :-1]) / (k - left)
    j = np.argmax(left * (k - left) * (m1 - m2) ** 2, axis=1)
    rows = np.arange(n)
    k1, mu1, mu2 = left[j], m1[rows, j], m2[rows, j]
    within = (c2[:, -1] - k1 * mu1**2 - (k - k1) * mu2**2) / k
    separation = (mu2 - mu1) / np.sqrt(np.maximum(within, 1e-300))
    split = (separation > SHEET_SEPARATION) & (np.minimum(k1, k - k1) >= SHEET_POINTS)
    return split, 0.5 * (mu1 + mu2)


def _own_sheet(nb: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """PCA of neighbourhoods ``nb`` (n, k, 3) whose first point is their centre, over the
    centre's own sheet where they hold two (:func:`_sheet_split`): (mean (n, 3),
    eigenvalues (n, 3) and eigenvectors (n, 3, 3) of the own sheet (:func:`_pca`), its
    mask (n, k), the other sheet's offset from the own one along the normal (n,), 0
    where there is one sheet)."""
    mean, values, vecs = _pca(nb)
    offsets = np.einsum("nki,ni->nk", nb - mean[:, None], vecs[:, :, 0])
    split, boundary = _sheet_split(offsets)
    own = np.ones(offsets.shape, dtype=bool)
    other = np.zeros(len(nb))
    if split.any():
        side = offsets[split] > boundary[split, None]
        mine = side == side[:, :1]
        keep = mine.sum(axis=1) >= OWN_SHEET_POINTS  # else the centre is a stray: no split
        split[split] = keep
        mine = mine[keep]
        own[split] = mine
        m_own, l_own, v_own = _pca(nb[split], mine.astype(np.float64))
        m_other = _weighted_mean(nb[split], (~mine).astype(np.float64))
        mean[split], values[split], vecs[split] = m_own, l_own, v_own
        other[split] = np.einsum("ni,ni->n", m_other - m_own, v_own[:, :, 0])
    return mean, values, vecs, own, other


#: A point is an outlier when its k-th neighbour is this many times farther than the
#: median k-th-neighbour distance of its own neighbours (a local density test, so an
#: unevenly sampled scan keeps its sparse parts).
OUTLIER_RATIO = 4.0
#: Neighbours of the outlier density test.
OUTLIER_NEIGHBOURS = 8
#: A point is an outlier when its k-th neighbour is this many times farther than the
#: scan's median k-th-neighbour distance: the scan is 64× sparser there than it is
#: typically, which no sampled surface is (stray points vouching for each other are
#: dense among themselves only in the local test).
SPARSE_RATIO = 8.0
#: A point is an outlier when it is this many RMS distances of its neighbours from
#: their plane.
PLANE_SIGMAS = 4.0


def outliers(points: ArrayLike, k: int = OUTLIER_NEIGHBOURS, ratio: float = OUTLIER_RATIO,
             plane_neighbours: int = 16, plane_sigmas: float = PLANE_SIGMAS,
             sparse_ratio: float = SPARSE_RATIO) -> NDArray[np.bool_]:
    """(S,) True for the points of a scan that lie off every surface, by three tests.

    0. Sparsity: r_k(p), the distance to the k-th nearest neighbour, exceeds
       ``sparse_ratio`` × the median r_k of the whole scan.  Stray points scattered
       through the volume have stray points as their neighbours, so a group of them
       passes the local test below; against the scan's typical spacing they stand out
       (their r_k is that of a volume density, tens of times the surface's).
    1. Density: r_k(p) exceeds ``ratio`` ×
       the median of r_k over p's own k neighbours (a local density ratio in the spirit
       of the local outlier factor of Breunig et al. 2000): isolated points far from the
       surface have neighbours on it whose r_k is small, while the points of a sparsely
       sampled region have neighbours as sparse as themselves.  Run twice, the second
       time on the points the first kept, so pairs of outliers do not vouch for each other.
    2. Plane: p is farther from the least-squares plane of its other ``plane_neighbours``
       neighbours than ``plane_sigmas`` × their RMS distance to it (at least the scan's
       :func:`noise_level`): a point hovering near the surface, outside its noise.  At a
       crease or a tip that RMS distance is large, so features are kept.
    """
    from scipy.spatial import cKDTree

    p = _as_points(points)
    bad = np.zeros(len(p), dtype=bool)
    if len(p) > k + 1:
        rk = cKDTree(p).query(p, k=k + 1, workers=-1)[0][:, -1]
        bad = rk > sparse_ratio * float(np.median(rk))
    for _ in range(2):
        idx = np.flatnonzero(~bad)
        if len(idx) <= k + 1:
            return bad
        q = p[idx]
        d, nbr = cKDTree(q).query(q, k=k + 1, workers=-1)
        rk = d[:, -1]
        local = np.median(rk[nbr[:, 1:]], axis=1)
        bad[idx[rk > ratio * np.maximum(local, 1e-300)]] = True
    idx = np.flatnonzero(~bad)
    m = int(min(plane_neighbours, len(idx) - 1))
    if m < 4:
        return bad
    q = p[idx]
    _, nbr = cKDTree(q).query(q, k=m + 1, workers=-1)
    height, spread = _plane_fit(q, nbr[:, 1:])
    floor = np.median(spread)
    bad[idx[height > plane_sigmas * np.maximum(spread, floor)]] = True
    return bad


def _plane_fit(points: NDArray[np.float64], nbr: NDArray[np.int64]) -> tuple[NDArray, NDArray]:
    """Per point: (its distance to the least-squares plane of its neighbours ``nbr``, the
    neighbours' RMS distance to that plane)."""
    out_h = np.empty(len(points))
    out_s = np.empty(len(points))
    for lo in range(0, len(points), 50_000):
        sl = slice(lo, lo + 50_000)
        nb = points[nbr[sl]]
        c = nb.mean(axis=1)
        local = nb - c[:, None]
        w, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local) / nbr.shape[1])
        out_s[sl] = np.sqrt(np.maximum(w[:, 0], 0.0))
        out_h[sl] = np.abs(np.einsum("nd,nd->n", points[sl] - c, vecs[:, :, 0]))
    return out_h, out_s


#: Probe points of the noise estimate (its median is within a few per cent of the
#: median over all points).
NOISE_PROBES = 4000


def normal_neighbours(points: ArrayLike, k: int = 16, probes: int = NOISE_PROBES, seed: int = 0) -> tuple[int, float]:
    """(neighbours for the PCA normals, the scan's noise level): at least ``k``, and
    enough that their radius is NOISE_RADII × the noise (the area of a disc of that
    radius at the scan's density), at most MAX_NORMAL_NEIGHBOURS.  The noise is
    :func:`noise_level` over that many neighbours (a small neighbourhood fits part of
    the noise into its quadric and underestimates it), iterated once."""
    from scipy.spatial import cKDTree

    p = _as_points(points)
    tree = cKDTree(p)
    probe = _probes(p, probes, seed)
    k = int(max(3, min(k, len(p) - 1)))
    r_k = float(np.median(tree.query(probe, k=k + 1, workers=-1)[0][:, -1]))
    kk, sigma = k, _noise(p, tree, probe, k)
    for _ in range(2):
        kk = int(np.clip(np.ceil(k * (NOISE_RADII * sigma / max(r_k, 1e-300)) ** 2), k, MAX_NORMAL_NEIGHBOURS))
        kk = min(kk, len(p) - 1)
        sigma = _noise(p, tree, probe, kk)
    return kk, sigma


def noise_level(points: ArrayLike, k: int = 16, probes: int = NOISE_PROBES, seed: int = 0) -> float:
    """Noise of a scan (its units): the median over ``probes`` points of the RMS residual
    of their k nearest neighbours about the neighbours' least-squares quadric height
    field w = a s² + b st + c t² + d s + e t + f over their PCA plane (s, t, w the PCA
    frame), scaled by √(k / (k − 6)) for the six fitted coefficients.  The quadric takes
    up the surface's curvature, which a plane leaves in its residual (about r_k²κ/4), so
    a clean sampling of a smooth surface gives almost nothing, however sparse.  Where
    the neighbourhood reaches across a thin plate (its offsets fall into two groups,
    :func:`_sheet_split`), only the probe's own side is fitted: the other side's
    distance is no noise."""
    from scipy.spatial import cKDTree

    p = _as_points(points)
    return _noise(p, cKDTree(p), _probes(p, probes, seed), k)


def _probes(p: NDArray[np.float64], probes: int, seed: int) -> NDArray[np.float64]:
    rng = np.random.default_rng(seed)
    return p[rng.choice(len(p), size=min(probes, len(p)), replace=False)]


def _noise(p: NDArray[np.float64], tree, probe: NDArray[np.float64], k: int) -> float:
    """:func:`noise_level` with the k-d tree of ``p`` and the probe points given."""
    k = int(max(10, min(k, len(p))))
    if len(p) < k:
        return 0.0
    _, nbr = tree.query(probe, k=k, workers=-1)  # the probe itself first
    nb = p[nbr]
    # over the probe's own sheet where the neighbourhood spans two (a thin plate): the
    # other sheet's offset is no noise
    mean, _, vecs, own, _ = _own_sheet(nb)
    weight = own.astype(np.float64)
    frame = np.einsum("nki,nij->nkj", nb - mean[:, None], vecs)  # columns: w (normal), then t, s
    w, t, s = frame[..., 0], frame[..., 1], frame[..., 2]
    count = weight.sum(axis=1)
    scale = np.maximum(np.sqrt(np.sum(weight * (s * s + t * t), axis=1) / count), 1e-300)[:, None]
    s, t = s / scale, t / scale
    A = np.stack([s * s, s * t, t * t, s, t, np.ones_like(s)], axis=-1)  # (n, k, 6)
    normal = np.einsum("nk,nki,nkj->nij", weight, A, A) + 1e-12 * np.eye(6)
    coef = spd.solve(normal, np.einsum("nk,nki,nk->ni", weight, A, w))
    residual = w - np.einsum("nki,ni->nk", A, coef)
    return float(np.median(np.sqrt(np.sum(weight * residual**2, axis=1) / (count - 6))))


# ---------------------------------------------------------------------------------------
# normals of point clouds


def estimate_normals(points: ArrayLike, k: int = 16, graph_neighbours: int = GRAPH_NEIGHBOURS) -> NDArray[np.float64]:
    """Unit normals of a point cloud, consistently oriented and pointing outward.

    1. PCA: the normal at p is the eigenvector of the smallest eigenvalue of the
       covariance of its k nearest neighbours (scipy cKDTree); a noisy scan needs a k
       whose neighbourhood is wide against the noise (:func:`normal_neighbours`), wide
       enough to reach the other side of a thin plate: where the offsets along the
       normal fall into two groups (:func:`_sheet_split`) the PCA is redone over the
       centre's own group.  A point takes the neighbourhood of the nearest of
       SHIFTED_CANDIDATES centres that holds it on its own sheet, or a flatter one
       (SHIFT_VARIATION) where the nearest straddles a crease or the plate.
    2. Consistent orientation: propagate signs along a minimum spanning tree of the
       symmetric graph of the ``graph_neighbours`` nearest neighbours of the points
       moved onto their sheet's PCA plane (no noise across it, so the sides of a plate
       a few noise levels thick are not neighbours) with weights
       1 − |n_i · n_j| (Hoppe 1992), so the sign travels across nearly parallel
       neighbours first.  The product of the edge signs along each tree path is
       computed by pointer jumping (vectorised).
    3. Outward: per connected component, by the divergence theorem — for outward
       normals of a closed surface Σ a_i n_i · (p_i − c) ≈ ∫ n · (p − c) dA = 3·volume
       > 0 for any centre c — the component is flipped when the sum over its points
       is negative (robust to stray points, which add little to it).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
    from scipy.spatial import cKDTree

    p = _as_points(points)
    n = len(p)
    if n < 3:
        raise BuildError(f"need at least 3 points to estimate normals, got {n}")
    k = int(max(3, min(k, n)))
    tree = cKDTree(p)
    # a wide neighbourhood (a noisy scan's) is shared by nearby points: PCA at every
    # stride-th point, each point taking the normal of its nearest such centre (about
    # √stride spacings away, against a neighbourhood radius of √k spacings)
    stride = max(1, k // PCA_NEIGHBOURS_PER_POINT)
    centres = np.arange(0, n, stride)
    _, nbr = tree.query(p[centres], k=k, workers=-1)  # each centre first
    nbr = nbr.reshape(len(centres), k)
    normals = np.empty((len(centres), 3))
    means = np.empty((len(centres), 3))
    other = np.empty(len(centres))
    variation = np.empty(len(centres))
    for lo in range(0, len(centres), 8192):  # in chunks: k × 3 coordinates per point
        chunk = slice(lo, lo + 8192)
        means[chunk], values, vecs, _, other[chunk] = _own_sheet(p[nbr[chunk]])
        normals[chunk] = vecs[:, :, 0]  # eigenvalues ascending
        variation[chunk] = values[:, 0] / np.maximum(values.sum(axis=1), 1e-300)
    g = int(max(2, min(graph_neighbours, k)))
    # each point takes the flattest (least surface variation λ₀ / (λ₀ + λ₁ + λ₂), Pauly
    # et al. 2002) of its nearest centres' neighbourhoods, all of which hold it, among
    # those whose own sheet it is on (offset w = (p − m) · n on the own side of the
    # midpoint to the other sheet): a point whose own neighbourhood straddles a crease
    # or both sides of a plate takes one shifted onto one side (after the shifted
    # neighbourhoods of robust normal estimation); with none on its side, the nearest
    c = int(min(SHIFTED_CANDIDATES, len(centres)))
    cand = cKDTree(p[centres]).query(p, k=c, workers=-1)[1].reshape(n, c)
    w = np.empty(cand.shape)
    for j in range(c):  # column by column: no (n, c, 3) temporaries
        w[:, j] = np.einsum("ni,ni->n", p - means[cand[:, j]], normals[cand[:, j]])
    beyond = w * other[cand] > 0.5 * other[cand] ** 2  # never where there is one sheet
    score = np.where(beyond, np.inf, variation[cand])
    # the nearest within SHIFT_VARIATION × the least variation: smooth parts keep their own
    near = score <= score.min(axis=1, keepdims=True) * SHIFT_VARIATION
    pick = np.argmax(near, axis=1)
    rows = np.arange(n)
    normals, w = normals[cand[rows, pick]], w[rows, pick]
    # the orientation graph joins the points moved along their normal onto the mean plane
    # of their sheet, p̃ = p − w n: the noise along the normal is gone from p̃, so the
    # two sides of a plate thinner than a few noise levels stay apart in it and the
    # sign does not hop between them
    flat = p - w[:, None] * normals
    nbr = cKDTree(flat).query(flat, k=g, workers=-1)[1].reshape(n, g)

    # MST over the kNN graph, weight 1 − |cos| (+ tiny term so weights are > 0)
    rows = np.repeat(np.arange(n), g - 1)
    cols = nbr[:, 1:g].ravel()
    cosang = np.abs(np.einsum("ij,ij->i", normals[rows], normals[cols]))
    w = 1.0 - cosang + 1e-9
    graph = coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    graph = graph.maximum(graph.T)
    mst = minimum_spanning_tree(graph)
    ncomp, labels = connected_components(mst, directed=False)
    # one breadth-first pass over the forest: a virtual root joined to the first point
    # of every component
    _, first = np.unique(labels, return_index=True)
    mst = mst.tocoo()
    forest = coo_matrix(
        (
            np.concatenate([mst.data, np.ones(ncomp)]),
            (np.concatenate([mst.row, np.full(ncomp, n)]), np.concatenate([mst.col, first])),
        ),
        shape=(n + 1, n + 1),
    ).tocsr()
    _, pred = breadth_first_order(forest, n, directed=False, return_predecessors=True)
    parent = pred[:n].astype(np.int64)
    parent[first] = first
    # relative sign of each node to its tree parent, then products to the root
    sign = np.where(np.einsum("ij,ij->i", normals, normals[parent]) < 0, -1.0, 1.0)
    ptr = parent.copy()
    while True:
        moving = ptr != ptr[ptr]
        if not moving.any():
            break
        sign = sign * np.where(moving, sign[ptr], 1.0)
        ptr = np.where(moving, ptr[ptr], ptr)
    # sign now holds the product along the path to the root (the root's own is 1)
    normals *= sign[:, None]

    # outward per component: the sign of Σ n_i · (p_i − c), c the component's centroid
    count = np.bincount(labels, minlength=ncomp).astype(np.float64)
    centre = np.stack([np.bincount(labels, weights=p[:, a], minlength=ncomp) for a in range(3)], axis=1) / count[:, None]
    vote = np.bincount(labels, weights=np.einsum("ij,ij->i", normals, p - centre[labels]), minlength=ncomp)
    normals[vote[labels] < 0] *= -1.0
    return normals


def cell_keys(cells: NDArray[np.int64]) -> NDArray[np.int64]:
    """One int64 per row of integer cell coordinates (N,3), in the rows' lexicographic
    order (a 1-D unique of them is many times faster than a row unique): the cell's
    number in the cells' box, or its rank among the rows where the box has too many
    cells to number in int64."""
    cells = cells - cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) >= 2.0**62:
        return np.unique(cells, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)
    return (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]


#: Samples of a cloud its winding number sums exactly over, near each query point: a
#: random subset, whose sum has converged at the distances it is asked about (beyond
#: about a tet edge of the band).
WINDING_SAMPLES = 6000
#: Cells along the cloud's bounding-box diagonal that group the samples for the winding
#: number's far field.
WINDING_CELLS = 16
#: A cell counts as far from a query point beyond this many times its radius: its
#: samples' terms are then summed as one dipole at their centroid (the error of that is
#: of second order in radius ÷ distance, below 1/BETA² of the cell's own term).
WINDING_FAR = 3.0


def winding_numbers(points: ArrayLike, normals: ArrayLike, query: ArrayLike,
                    samples: int = WINDING_SAMPLES, seed: int = 0) -> NDArray[np.float64]:
    """Generalised winding number of an oriented point cloud at the ``query`` points
    (Barill et al. 2018, "Fast winding numbers for soups and clouds"):
    w(q) = Σ_i a_i n_i · (p_i − q) / (4π |p_i − q|³), the solid angle the cloud's
    surface elements a_i n_i subtend at q, a_i = the cloud's area per sample
    (:func:`sample_areas`).  About 1 inside a closed surface with outward normals and 0
    outside — decided by the whole cloud, so a few wrong normals near q do not flip it —
    and in between near the holes of an open one.  Meant for points a few sample
    spacings or more from the cloud (next to a sample its term dominates).

    Evaluated as Barill et al. do, to first order: the samples are grouped into cubic
    cells (WINDING_CELLS along the diagonal); a cell farther from q than WINDING_FAR
    times its radius contributes its dipole D_c = Σ a_i n_i at its centroid p̄_c,
    D_c·(p̄_c − q)/(4π|p̄_c − q|³); a nearer one the exact terms of its samples in a
    random subset of at most ``samples`` points, each carrying its cell's area ÷ its
    cell's share of the subset (a near cell without a subset sample: its dipole)."""
    p = _as_points(points)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(query, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(q))
    if len(q) == 0 or len(p) < 3:
        return out
    area = sample_areas(p)
    lo = p.min(axis=0)
    size = max(float(np.linalg.norm(p.max(axis=0) - lo)) / WINDING_CELLS, 1e-300)
    _, cell = np.unique(cell_keys(np.floor((p - lo) / size).astype(np.int64)), return_inverse=True)
    cell = cell.reshape(-1)
    count = np.bincount(cell).astype(np.float64)
    centre = np.stack([np.bincount(cell, p[:, k]) for k in range(3)], axis=1) / count[:, None]
    dipole = area * np.stack([np.bincount(cell, n[:, k]) for k in range(3)], axis=1)
    radius = np.zeros(len(count))
    np.maximum.at(radius, cell, np.linalg.norm(p - centre[cell], axis=1))
    # the near field's subset, sorted by cell
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(len(p), size=min(int(samples), len(p)), replace=False))
    pick = pick[np.argsort(cell[pick], kind="stable")]
    sub_cell = cell[pick]
    sub_count = np.bincount(sub_cell, minlength=len(count))
    start = np.concatenate([[0], np.cumsum(sub_count)[:-1]])
    weight = np.where(sub_count > 0, area * count / np.maximum(sub_count, 1), 0.0)
    sub_p, sub_an = p[pick], n[pick] * weight[sub_cell, None]
    for lo_q in range(0, len(q), 256):  # (256, cells, 3) temporaries
        qq = q[lo_q : lo_q + 256]
        d = centre[None] - qq[:, None]
        r2 = np.maximum(np.einsum("qcd,qcd->qc", d, d), 1e-300)
        term = np.einsum("qcd,cd->qc", d, dipole) / r2**1.5
        near = r2 < (WINDING_FAR * radius[None]) ** 2
        near &= sub_count[None] > 0  # a near cell without subset samples keeps its dipole
        term[near] = 0.0
        w = term.sum(axis=1)
        qi, ci = np.nonzero(near)
        if len(qi):
            reps = sub_count[ci]
            pair = np.repeat(np.arange(len(qi)), reps)
            member = np.arange(int(reps.sum())) - np.repeat(np.cumsum(reps) - reps, reps) + np.repeat(start[ci], reps)
            dm = sub_p[member] - qq[qi[pair]]
            rm = np.maximum(np.einsum("md,md->m", dm, dm), 1e-300) ** 1.5
            w += np.bincount(qi[pair], np.einsum("md,md->m", dm, sub_an[member]) / rm, minlength=len(qq))
        out[lo_q : lo_q + 256] = w
    return out / (4.0 * np.pi)


# ---------------------------------------------------------------------------------------
# sample density


#: Samples per leaf of :func:`surface_tree`.
SURFACE_TREE_LEAF = 32


def surface_tree(points: NDArray[np.float64]):
    """A k-d tree (scipy cKDTree) of surface samples for queries from off the surface
    (the band's vertices and tet centres): sliding-midpoint splits rather than balanced
    ones, uncompacted nodes and SURFACE_TREE_LEAF samples per leaf.  Its answers are
    the exact nearest samples, as from scipy's default tree, but from the band's
    vertices it answers in about half the time (a query's cost there is its descent
    among many nearly equidistant samples, which the midpoint splits, following the
    surface's extent rather than the samples' count, keep short) and it builds in half
    the time."""
    from scipy.spatial import cKDTree

    return cKDTree(points, leafsize=SURFACE_TREE_LEAF, balanced_tree=False, compact_nodes=False)


def sample_spacing(points: ArrayLike, tree=None) -> float:
    """Median distance from a sample to its nearest other sample, over every
    (S // 20,000)-th one (0 for fewer than two); ``tree``: a cKDTree of the points, when
    the caller has one."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 2:
        return 0.0
    tree = cKDTree(p) if tree is None else tree
    probe = p[:: max(1, len(p) // 20_000)]
    return float(np.median(tree.query(probe, k=2, workers=-1)[0][:, 1]))


def sample_areas(points: ArrayLike, k: int = 16, probes: int = 4000, seed: int = 0) -> float:
    """Surface area per sample of a (roughly) uniform sampling: the mean of π r_k² / k
    over ``probes`` random samples, r_k the distance to the k-th nearest neighbour."""
    from scipy.spatial import cKDTree

    p = _as_points(points)
    k = int(max(2, min(k, len(p) - 1)))
    rng = np.random.default_rng(seed)
    probe = p[rng.choice(len(p), size=min(probes, len(p)), replace=False)]
    d, _ = cKDTree(p).query(probe, k=k + 1)
    return float(np.mean(np.pi * d[:, -1] ** 2 / k))


# ---------------------------------------------------------------------------------------
# normalisation


@dataclass(frozen=True)
class Normalization:
    """The similarity p' = s (p − c): centre c of the bounding box, scale s = 1 / diagonal.

    Quadrics: with T = [[s I, −s c], [0ᵀ, 1]] the homogeneous map p̂' = T p̂.  A field
    C'(p') = p̂' Q' p̂'ᵀ that is a signed distance in normalised units (|∇'C'| = 1) is a
    signed distance in input units after dividing by s, so

        C(p) = C'(s (p − c)) / s   ⇔   Q = Tᵀ Q' T / s,

    which keeps |∇C| = |∇'C'| = 1 and puts C in the input's units (:meth:`inverse_quadrics`).
    """

    center: tuple[float, float, float]
    scale: float

    @classmethod
    def from_points(cls, points: ArrayLike) -> "Normalization":
        """Centre of the bounding box and s = 1 / its diagonal (BuildError if zero size)."""
        p = _as_points(points)
        lo, hi = p.min(axis=0), p.max(axis=0)
        diag = bounding_diagonal(p)
        if not np.isfinite(diag) or diag <= 0.0:
            raise BuildError(f"the input has zero size: all {len(p)} points coincide")
        if diag < MIN_SIZE:
            raise BuildError(f"the input is too small: bounding-box diagonal {diag:.3g}, at least {MIN_SIZE:.0e} is supported (scale it up)")
        c = 0.5 * (lo + hi)
        return cls(center=(float(c[0]), float(c[1]), float(c[2])), scale=1.0 / diag)

    @property
    def c(self) -> NDArray[np.float64]:
        return np.asarray(self.center, dtype=np.float64)

    def matrix(self) -> NDArray[np.float64]:
        """The 4×4 T with p̂' = T p̂."""
        T = np.eye(4)
        T[:3, :3] *= self.scale
        T[:3, 3] = -self.scale * self.c
        return T

    def forward(self, points: ArrayLike) -> NDArray[np.float64]:
        """p' = s (p − c)."""
        return (np.asarray(points, dtype=np.float64) - self.c) * self.scale

    def inverse(self, points: ArrayLike) -> NDArray[np.float64]:
        """p = p' / s + c."""
        return np.asarray(points, dtype=np.float64) / self.scale + self.c

    def local(self, points: ArrayLike) -> NDArray[np.float64]:
        """x = p' / s: normalised points in input units relative to the centre, p = x + c."""
        return np.asarray(points, dtype=np.float64) / self.scale

    def local_quadrics(self, quadrics: ArrayLike) -> NDArray[np.float64]:
        """Q_x = Sᵀ Q' S / s with S = diag(s, s, s, 1) (normalised-unit field → field in
        input units over x = p − c, :meth:`local`), (..., 4, 4): the scale of
        :meth:`inverse_quadrics` without its translation, so no term grows with |c|."""
        S = np.array([self.scale, self.scale, self.scale, 1.0])
        return np.asarray(quadrics, dtype=np.float64) * (S[:, None] * S[None, :]) / self.scale

    def forward_quadrics(self, quadrics: ArrayLike) -> NDArray[np.float64]:
        """Q' = s T⁻ᵀ Q T⁻¹ (input-unit field → normalised-unit field), (..., 4, 4)."""
        Tinv = np.linalg.inv(self.matrix())
        return self.scale * np.einsum("ki,...kl,lj->...ij", Tinv, np.asarray(quadrics, dtype=np.float64), Tinv)

    def inverse_quadrics(self, quadrics: ArrayLike) -> NDArray[np.float64]:
        """Q = Tᵀ Q' T / s (normalised-unit field → field in input units), (..., 4, 4)."""
        T = self.matrix()
        return np.einsum("ki,...kl,lj->...ij", T, np.asarray(quadrics, dtype=np.float64), T) / self.scale
