"""The TetraQuad value: a tetrahedral mesh with one quadric per vertex (the TetraQuads thesis).

For a point p in tetrahedron T with barycentric coordinates λ_0..λ_3,

    C(p) = p̂ · Q(p) · p̂ᵀ,   Q(p) = Σ_i λ_i(p) Q_i,

a cubic inside each tetrahedron, continuous across shared faces.  The surface is C = 0,
with C < 0 inside.  Its exact gradient is

    ∇C(p) = Σ_i λ_i(p) · 2 Q_i[0:3, :] p̂  +  Σ_i (p̂ Q_i p̂ᵀ) ∇λ_i,

where the first sum alone is the thesis's "blended-quadric" normal.

Origin.  A TetraQuad stores its vertices and quadrics relative to an ``origin`` (a
translation, float64, zero by default): a point p of the TetraQuad's coordinates (the
input's, or the object space in Blender) has local coordinates x = p − origin, and the
arrays ``vertices`` and ``quadrics`` are in x.  A quadric's terms grow as the square of
the distance from where it is expressed, so an object 10¹¹ of its diagonals from the
origin keeps its field in float64 only in such a local frame.  The queries (``field``,
``gradient``, ``locate``, ``barycentric``, ``bounds``, ``positions``) take and return
points p; :meth:`TetraQuad.at_origin` views the same data with origin 0 (the local
frame), and :meth:`TetraQuad.rebased` expresses it relative to another origin.
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quadric as _q
from .errors import TetraQuadError

#: The 6 edges of a tetrahedron as pairs of local corner indices.
TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
#: Relative volume below which a tetrahedron counts as degenerate (× diagonal³).
ZERO_VOLUME_TOLERANCE = 1e-12
#: Largest coordinate magnitude accepted, of TetraQuads and of the inputs of a build: a
#: 1e12-sized object 1e12 from the origin with room to spare, while squares and cubes of
#: lengths (areas, volumes, quadric coefficients) stay far from float64's overflow.
MAX_COORDINATE = 1e15
#: Relative asymmetry |Q − Qᵀ| / max|Q| above which a quadric is rejected.
SYMMETRY_TOLERANCE = 1e-9


def tet_volumes(vertices: NDArray, tets: NDArray) -> NDArray[np.float64]:
    """Signed volumes det[v1−v0, v2−v0, v3−v0] / 6 (positive = consistently oriented), as
    the triple product e1 · (e2 × e3) (not numpy's batched LAPACK determinant)."""
    v = vertices[tets]
    e = v[:, 1:] - v[:, :1]
    return np.einsum("ni,ni->n", e[:, 0], np.cross(e[:, 1], e[:, 2])) / 6.0


def inverse_edges(vertices: ArrayLike, tets: ArrayLike) -> NDArray[np.float64]:
    """(M, 3, 3) the inverse of E = [v1 − v0, v2 − v0, v3 − v0] (columns) of each tet:
    its rows are ∇λ_1..3 (λ_1..3 = E⁻¹ (p − v0)).  By the adjugate, rows
    (e2 × e3, e3 × e1, e1 × e2) / det E (vectorised cross products, not numpy's batched
    LAPACK inverse); raises numpy.linalg.LinAlgError for a flat tet, as that does."""
    P = np.asarray(vertices, dtype=np.float64)[np.asarray(tets)]
    e1, e2, e3 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]
    rows = np.stack([np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)], axis=1)
    det = np.einsum("md,md->m", e1, rows[:, 0])
    if not np.all(det != 0.0):
        raise np.linalg.LinAlgError("Singular matrix")
    return rows / det[:, None, None]


def orient_tets(vertices: ArrayLike, tets: ArrayLike) -> NDArray[np.int64]:
    """Return a copy of ``tets`` with negatively oriented tetrahedra flipped (swap 2, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.array(tets, dtype=np.int64, copy=True)
    neg = tet_volumes(v, t) < 0
    t[neg, 2], t[neg, 3] = t[neg, 3].copy(), t[neg, 2].copy()
    return t


@dataclass(eq=False)
class TetraQuad:
    """Vertices (N,3) float64, tets (M,4) int64, quadrics (N,4,4) float64 symmetric,
    all relative to ``origin`` (3,) float64 (module doc; zero by default).

    Construction validates; every fault raises :class:`TetraQuadError` with a one-line
    message.  ``metadata`` is a JSON-serialisable dict (build parameters, residual...).
    """

    vertices: NDArray[np.float64]
    tets: NDArray[np.int64]
    quadrics: NDArray[np.float64]
    metadata: dict[str, Any] = dc_field(default_factory=dict)
    origin: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        self.vertices = _as_float_array(self.vertices, "vertices")
        self.quadrics = _as_float_array(self.quadrics, "quadrics")
        self.tets = _as_index_array(self.tets)
        self.origin = np.zeros(3) if self.origin is None else _as_float_array(self.origin, "origin")
        self.metadata = dict(self.metadata or {})
        self.validate()
        self._cache: dict[str, Any] = {}

    # -- construction ---------------------------------------------------------------
    @classmethod
    def from_arrays(
        cls,
        vertices: ArrayLike,
        tets: ArrayLike,
        quadrics: ArrayLike,
        *,
        orient: bool = True,
        metadata: dict[str, Any] | None = None,
        origin: ArrayLike | None = None,
    ) -> "TetraQuad":
        """Build from raw arrays (relative to ``origin``); quadrics may be (N,4,4) or
        packed (N,10).

        With ``orient`` inverted tetrahedra are flipped instead of rejected.
        """
        q = np.asarray(quadrics)
        if q.ndim == 2 and q.shape[1] == 10 and np.issubdtype(q.dtype, np.number):
            q = _q.unpack(q)
        t = np.asarray(tets)
        if orient:
            v = _as_float_array(vertices, "vertices")
            t = _as_index_array(t)
            _check_indices(t, len(v))
            t = orient_tets(v, t)
        return cls(np.asarray(vertices), t, q, metadata or {}, origin)

    # -- validation -----------------------------------------------------------------
    def validate(self) -> None:
        """Raise TetraQuadError naming the first fault found."""
        v, t, q, o = self.vertices, self.tets, self.quadrics, self.origin
        if o.shape != (3,):
            raise TetraQuadError(f"origin must have shape (3,), got {o.shape}")
        if not np.isfinite(o).all():
            raise TetraQuadError("origin contains NaN or infinite values")
        if v.ndim != 2 or v.shape[1] != 3:
            raise TetraQuadError(f"vertices must have shape (N, 3), got {v.shape}")
        if t.ndim != 2 or t.shape[1] != 4:
            raise TetraQuadError(f"tets must have shape (M, 4), got {t.shape}")
        if q.ndim != 3 or q.shape[1:] != (4, 4):
            raise TetraQuadError(f"quadrics must have shape (N, 4, 4), got {q.shape}")
        if len(v) == 0 or len(t) == 0:
            raise TetraQuadError(
                f"empty TetraQuad: {len(v)} vertices and {len(t)} tets (need at least one tet)"
            )
        if len(q) != len(v):
            raise TetraQuadError(
                f"quadrics must have one entry per vertex: {len(q)} quadrics for {len(v)} vertices"
            )
        bad = ~np.isfinite(v).all(axis=1)
        if bad.any():
            raise TetraQuadError(
                f"vertices contain NaN or infinite values ({int(bad.sum())} vertices, first at index {int(np.argmax(bad))})"
            )
        top = float(np.abs(v).max() + np.abs(o).max())
        if top > MAX_COORDINATE:
            raise TetraQuadError(
                f"vertices reach {top:.3g}; coordinates up to {MAX_COORDINATE:.0e} in magnitude are supported"
            )
        bad = ~np.isfinite(q).all(axis=(1, 2))
        if bad.any():
            raise TetraQuadError(
                f"quadrics contain NaN or infinite values ({int(bad.sum())} quadrics, first at index {int(np.argmax(bad))})"
            )
        _check_indices(t, len(v))
        scale = np.abs(q).max(axis=(1, 2))
        asym = np.abs(q - np.swapaxes(q, 1, 2)).max(axis=(1, 2))
        bad = asym > SYMMETRY_TOLERANCE * np.maximum(scale, 1e-300)
        if bad.any():
            i = int(np.argmax(bad))
            raise TetraQuadError(
                f"quadrics must be symmetric: quadric {i} differs from its transpose by {asym[i]:.3g} ({int(bad.sum())} quadrics)"
            )
        vol = tet_volumes(v, t)
        diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
        tol = ZERO_VOLUME_TOLERANCE * max(diag, 1e-300) ** 3
        zero = np.abs(vol) <= tol
        if zero.any():
            raise TetraQuadError(
                f"{int(zero.sum())} tets have zero volume (first: tet {int(np.argmax(zero))}, vertices {t[int(np.argmax(zero))].tolist()})"
            )
        inv = vol < 0
        if inv.any():
            raise TetraQuadError(
                f"{int(inv.sum())} tets are inverted (negative volume; first: tet {int(np.argmax(inv))}): each tet must list its corners in positive orientation"
            )

    # -- basic properties -----------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return int(len(self.vertices))

    @property
    def n_tets(self) -> int:
        return int(len(self.tets))

    def packed_quadrics(self) -> NDArray[np.float64]:
        """(N, 10) coefficients in the project's packing (see core.quadric)."""
        return _q.pack(self.quadrics)

    @property
    def has_origin(self) -> bool:
        """Whether the origin is not zero (the arrays are relative to a point elsewhere)."""
        return bool(self.origin.any())

    def positions(self) -> NDArray[np.float64]:
        """(N, 3) the vertices in the TetraQuad's coordinates, origin + vertices (each
        rounded once to float64 there)."""
        return self.vertices + self.origin if self.has_origin else self.vertices.copy()

    def bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Axis-aligned bounding box (min, max) of the vertices, in the TetraQuad's
        coordinates (origin included)."""
        return self.vertices.min(axis=0) + self.origin, self.vertices.max(axis=0) + self.origin

    def diagonal(self) -> float:
        """Length of the bounding box's diagonal (the same in every frame)."""
        return float(np.linalg.norm(self.vertices.max(axis=0) - self.vertices.min(axis=0)))

    def volumes(self) -> NDArray[np.float64]:
        return tet_volumes(self.vertices, self.tets)

    def copy(self) -> "TetraQuad":
        return TetraQuad(self.vertices.copy(), self.tets.copy(), self.quadrics.copy(), dict(self.metadata),
                         self.origin.copy())

    def to_local(self, points: ArrayLike) -> NDArray[np.float64]:
        """Points of the TetraQuad's coordinates in its local frame, p − origin (exact
        for a point within a factor two of the origin, Sterbenz)."""
        p = np.asarray(points, dtype=np.float64)
        return p - self.origin if self.has_origin else p

    def at_origin(self) -> "TetraQuad":
        """The same arrays seen from the origin (origin 0, the local frame): no copy, no
        validation, and the caches (barycentric maps, the locate tree) shared, since they
        are made in the local frame."""
        if not self.has_origin:
            return self
        view = object.__new__(TetraQuad)
        view.vertices, view.tets, view.quadrics, view.metadata = self.vertices, self.tets, self.quadrics, self.metadata
        view.origin = np.zeros(3)
        view._cache = self._cache
        return view

    def rebased(self, origin: ArrayLike) -> "TetraQuad":
        """The same TetraQuad relative to ``origin`` (3,): vertices moved by the change d
        = old − new origin, quadrics by core.quadric.translate(Q, −d) (the field at every
        point is kept; exactly when d is zero).  Relative to 0 it is the TetraQuad in its
        coordinates' own form, which loses precision as (distance ÷ size)² far away."""
        new = np.asarray(origin, dtype=np.float64).reshape(3)
        d = self.origin - new
        if not d.any():
            return self
        q = _q.translate(self.quadrics, -d)
        return TetraQuad(self.vertices + d, self.tets, 0.5 * (q + np.swapaxes(q, 1, 2)), dict(self.metadata), new)

    # -- barycentric coordinates ----------------------------------------------------
    def _inverse_edges(self) -> NDArray[np.float64]:
        """(M,3,3) inverse of [v1−v0, v2−v0, v3−v0] (columns), cached."""
        if "inv" not in self._cache:
            self._cache["inv"] = inverse_edges(self.vertices, self.tets)
        return self._cache["inv"]

    def barycentric_gradients(self) -> NDArray[np.float64]:
        """(M,4,3) constant gradients ∇λ_i of each tetrahedron's barycentric coordinates."""
        inv = self._inverse_edges()
        g = np.empty((self.n_tets, 4, 3))
        g[:, 1:] = inv
        g[:, 0] = -inv.sum(axis=1)
        return g

    def barycentric(self, points: ArrayLike, tet_ids: ArrayLike) -> NDArray[np.float64]:
        """(P,4) barycentric coordinates of points (P,3) in tets tet_ids (P,)."""
        return self._barycentric(self.to_local(points), tet_ids)

    def _barycentric(self, p: NDArray[np.float64], tet_ids: ArrayLike) -> NDArray[np.float64]:
        """barycentric() of local points."""
        p = np.asarray(p, dtype=np.float64)
        ids = np.asarray(tet_ids, dtype=np.int64)
        v0 = self.vertices[self.tets[ids, 0]]
        l123 = np.einsum("pij,pj->pi", self._inverse_edges()[ids], p - v0)
        return np.concatenate([1.0 - l123.sum(axis=1, keepdims=True), l123], axis=1)

    def locate(self, points: ArrayLike, tolerance: float = 1e-9) -> NDArray[np.int64]:
        """Index of a tetrahedron containing each point (P,), −1 where none does.

        Candidates are the tetrahedra with the nearest centroids (scipy KD-tree); a point
        is inside when every barycentric coordinate is ≥ −tolerance.
        """
        return self._locate(self.to_local(np.asarray(points, dtype=np.float64).reshape(-1, 3)), tolerance)

    def _locate(self, p: NDArray[np.float64], tolerance: float = 1e-9) -> NDArray[np.int64]:
        """locate() of local points (P, 3)."""
        from scipy.spatial import cKDTree

        if "kdtree" not in self._cache:
            centroids = self.vertices[self.tets].mean(axis=1)
            self._cache["kdtree"] = cKDTree(centroids)
            self._cache["radius"] = float(
                np.linalg.norm(self.vertices[self.tets] - centroids[:, None], axis=2).max()
            )
        tree = self._cache["kdtree"]
        result = np.full(len(p), -1, dtype=np.int64)
        todo = np.arange(len(p))
        for k in (1, 8, 32, 128):  # most points lie in the tet of the nearest centroid
            if len(todo) == 0:
                break
            k = min(k, self.n_tets)
            _, cand = tree.query(p[todo], k=k, workers=-1)
            cand = cand.reshape(len(todo), k)
            found = np.full(len(todo), -1, dtype=np.int64)
            for j in range(k):
                open_ = found < 0
                if not open_.any():
                    break
                ids = cand[open_, j]
                lam = self._barycentric(p[todo][open_], ids)
                inside = (lam >= -tolerance).all(axis=1)
                sub = np.flatnonzero(open_)[inside]
                found[sub] = ids[inside]
            result[todo] = found
            todo = todo[found < 0]
            if k == self.n_tets:
                break
        if len(todo):
            # Points outside the bounding box are in no tet: skip the slow search for them.
            lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
            margin = tolerance * float(np.linalg.norm(hi - lo))
            todo = todo[((p[todo] >= lo - margin) & (p[todo] <= hi + margin)).all(axis=1)]
        if len(todo):
            # Rare (very uneven tets): every tet whose bounding sphere holds the point.
            for idx in todo:
                d, cand = tree.query(p[idx], k=self.n_tets, distance_upper_bound=self._cache["radius"])
                cand = cand[np.isfinite(d)]
                if len(cand) == 0:
                    continue
                lam = self._barycentric(np.repeat(p[idx : idx + 1], len(cand), 0), cand)
                inside = np.flatnonzero((lam >= -tolerance).all(axis=1))
                if len(inside):
                    result[idx] = cand[inside[0]]
        return result

    # -- the field --------------------------------------------------------------------
    def _resolve(self, points: ArrayLike, tet_ids: ArrayLike | None):
        """(local points, tet ids, whether each is in a tet) of query points."""
        p = self.to_local(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        ids = self._locate(p) if tet_ids is None else np.asarray(tet_ids, dtype=np.int64).reshape(-1)
        ok = ids >= 0
        return p, ids, ok

    def field(self, points: ArrayLike, tet_ids: ArrayLike | None = None) -> NDArray[np.float64]:
        """C(p) at points (P,3); NaN for points outside the mesh (when located)."""
        p, ids, ok = self._resolve(points, tet_ids)
        out = np.full(len(p), np.nan)
        if ok.any():
            lam = self._barycentric(p[ok], ids[ok])
            Qp = np.einsum("pk,pkij->pij", lam, self.quadrics[self.tets[ids[ok]]])
            out[ok] = _q.evaluate(Qp, p[ok])
        return out

    def gradient(
        self, points: ArrayLike, tet_ids: ArrayLike | None = None, mode: str = "exact"
    ) -> NDArray[np.float64]:
        """∇C at points (P,3).  mode='exact' (true gradient) or 'blended' (the thesis's
        Σ λ_i ∇(p̂Q_ip̂ᵀ), i.e. 2 Q(p)[0:3,:] p̂).  NaN rows outside the mesh."""
        if mode not in ("exact", "blended"):
            raise ValueError("mode must be 'exact' or 'blended'")
        p, ids, ok = self._resolve(points, tet_ids)
        out = np.full((len(p), 3), np.nan)
        if ok.any():
            pk, ik = p[ok], ids[ok]
            lam = self._barycentric(pk, ik)
            Qv = self.quadrics[self.tets[ik]]  # (P,4,4,4)
            Qp = np.einsum("pk,pkij->pij", lam, Qv)
            g = _q.gradient(Qp, pk)
            if mode == "exact":
                vals = _q.evaluate(Qv, pk[:, None, :])  # (P,4)  p̂ Q_i p̂ᵀ
                g = g + np.einsum("pk,pkd->pd", vals, self.barycentric_gradients()[ik])
            out[ok] = g
        return out


# ---------------------------------------------------------------------------------------
# helpers


def _as_float_array(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise TetraQuadError(f"{name} must be a real numeric array, got dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float64)


def _as_index_array(x: ArrayLike) -> NDArray[np.int64]:
    a = np.asarray(x)
    if a.dtype == object or a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        if a.size and np.issubdtype(a.dtype, np.floating) and np.isfinite(a).all() and (a == np.round(a)).all():
            return np.ascontiguousarray(a, dtype=np.int64)
        raise TetraQuadError(f"tets must be an integer array, got dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.int64)


def _check_indices(t: NDArray[np.int64], n: int) -> None:
    if t.size == 0:
        return
    lo, hi = int(t.min()), int(t.max())
    if lo < 0 or hi >= n:
        bad = int(np.argmax(((t < 0) | (t >= n)).any(axis=1)))
        raise TetraQuadError(
            f"tet vertex indices out of range: tet {bad} is {t[bad].tolist()}, valid indices are 0..{n - 1}"
        )


# ---------------------------------------------------------------------------------------
# procedural tet meshes (tests, demo, benchmarks)

#: Kuhn (Freudenthal) subdivision of the unit cube into 6 positively oriented tets,
#: corners indexed by bits (x, y, z) → x + 2y + 4z.  It is conforming across cubes.
_KUHN = np.array(
    [[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7]],
    dtype=np.int64,
)


def tet_grid(
    lower: ArrayLike,
    upper: ArrayLike,
    n: int | tuple[int, int, int],
    jitter: float = 0.0,
    seed: int | None = 0,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """A conforming tetrahedral grid of the box [lower, upper]: n³ cubes × 6 Kuhn tets.

    ``jitter`` moves interior vertices by up to that fraction of a cell (uniform random,
    below 0.25 keeps every tet positively oriented).  Returns (vertices, tets) with all
    tets positively oriented.
    """
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    nx, ny, nz = (n, n, n) if np.isscalar(n) else tuple(int(k) for k in n)
    xs, ys, zs = (np.linspace(lo[k], hi[k], m + 1) for k, m in enumerate((nx, ny, nz)))
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    verts = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
    vid = np.arange(len(verts)).reshape(nx + 1, ny + 1, nz + 1)
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    i, j, k = i.ravel(), j.ravel(), k.ravel()
    corners = np.stack(
        [vid[i + (b & 1), j + ((b >> 1) & 1), k + ((b >> 2) & 1)] for b in range(8)], axis=1
    )
    tets = corners[:, _KUHN].reshape(-1, 4)
    if jitter:
        cell = (hi - lo) / np.array([nx, ny, nz])
        rng = np.random.default_rng(seed)
        gi, gj, gk = np.meshgrid(
            np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1), indexing="ij"
        )
        interior = (
            (gi > 0) & (gi < nx) & (gj > 0) & (gj < ny) & (gk > 0) & (gk < nz)
        ).ravel()
        verts[interior] += rng.uniform(-jitter, jitter, (int(interior.sum()), 3)) * cell
    return verts, orient_tets(verts, tets)


def constant_tetraquad(
    Q: ArrayLike,
    lower: ArrayLike = (-1.0, -1.0, -1.0),
    upper: ArrayLike = (1.0, 1.0, 1.0),
    n: int = 6,
    jitter: float = 0.0,
    seed: int | None = 0,
) -> TetraQuad:
    """A tet grid carrying the same quadric Q at every vertex: its surface is exactly Q=0."""
    v, t = tet_grid(lower, upper, n, jitter, seed)
    q = np.broadcast_to(np.asarray(Q, dtype=np.float64), (len(v), 4, 4)).copy()
    return TetraQuad(v, t, q)
