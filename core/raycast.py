"""CPU reference ray caster: the oracle the GPU renderer is tested against.

Per pixel, the ray runs from the near plane (ray parameter s = 0) to the far plane
(s = 1), r(s) = p_near + s (p_far − p_near).  For every tetrahedron T that the ray may
cross:

1. **Ray/tet clipping by the four face planes.**  The barycentric coordinates are affine
   along the ray, λ_i(s) = α_i + s β_i, and face i is the plane λ_i = 0, so the ray is
   inside T on  [s_enter, s_exit] = [max(0, max_{β_i>0} −α_i/β_i), min(1, min_{β_i<0} −α_i/β_i)].
2. **The chord.**  p_in = r(s_enter), p_out = r(s_exit) and Q_in = Σ λ_i(s_enter) Q_i,
   Q_out = Σ λ_i(s_exit) Q_i (the barycentric interpolation of the vertex quadrics).
   Along p(t) = t p_in + (1 − t) p_out the field is exactly the chord cubic
   F(t) = ``chord_cubic(p_in, p_out, Q_in, Q_out)``; t = 1 is the entry point.
3. **The root nearest the viewer** is the largest t ∈ [0, 1] at which F changes sign
   (core.quadric.nearest_root): the critical points of F (roots of the quadratic F′) split
   [0, 1] into at most three monotonic pieces; the first piece from t = 1 whose ends have
   different signs holds exactly one root, found by bisection and polished by Newton.
4. **Nearest hit over all tets**: the smallest s = t s_enter + (1 − t) s_exit.

Tangent (double) roots.  A root where F touches zero without changing sign is **not** a
hit, here as on the GPU (which marches sign changes).  Such a root separates no inside
from outside; rays meet it on a set of measure zero (grazing a silhouette, or a field
like C = z² that never goes negative).  Numerically, a critical point of F where
|F| ≤ ``TANGENT_TOLERANCE`` · Σ|F_k| is taken as tangent, so rounding cannot turn a
touching root into a pair of crossings; a triple root (which does change sign) is still
found.  Sign tests use "C > 0" against "C ≤ 0", so a value that is exactly 0 at a chord
end counts with the inside, and a crossing that lies exactly on a shared face is found
in exactly one of the two tets.

Candidate tets per pixel come from screen-space bounding boxes of the projected
tetrahedra, clipped against the near plane (so a camera inside the mesh works: its rays
start at the near plane); the exact test is the clipping above, so the boxes only need
to be conservative.  Pixels × candidate tets are processed in vectorised chunks.
Perspective and orthographic projections are handled alike (the near/far points come
from :func:`core.camera.pixel_rays`).

Frame.  The rays are cast in the TetraQuad's local frame turned to world axes (origin at
the world point of its origin, :func:`world_tetraquad`): the view matrix is moved there
in float64 (V · T(origin)), so an object 10¹² from the world's origin keeps the
precision it has at the origin; hit points are returned in world coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quadric as _q
from .quadric import TANGENT_TOLERANCE, critical_points, nearest_root  # noqa: F401  (the oracle's root rule)
from .camera import pixel_rays, window_depth
from .errors import TetraQuadError
from .normals import shading_normals
from .tetraquad import TET_EDGES, TetraQuad

#: Pixel × tetrahedron pairs processed per vectorised chunk (memory ~ 1 kB per pair).
CHUNK_PAIRS = 1 << 17
#: Margin (pixels) added to each projected bounding box; the exact test is the clipping.
BBOX_MARGIN = 1e-3


@dataclass
class RaycastResult:
    """Per-pixel result, images of shape (H, W) with row 0 at the top.

    ``hit`` bool; ``depth`` window depth (0.5·ndc_z + 0.5, 1.0 where no hit); ``points``
    world hit points (H, W, 3); ``normal_exact`` / ``normal_blended`` / ``normal_smooth``
    unit world-space normals (H, W, 3) along ∇C (pointing to C > 0, i.e. outwards), from
    the exact gradient, from the thesis's blended-quadric gradient 2 Q(p)[0:3, :] p̂ and
    from the smooth gradient (core.normals.SmoothGradient); ``tet`` index of the hit
    tetrahedron (−1 where none); ``t`` chord parameter of the hit in that tet (t = 1 at its
    entry point p_in).  Points, normals and ``t`` are NaN where there is no hit.
    """

    hit: NDArray[np.bool_]
    depth: NDArray[np.float64]
    points: NDArray[np.float64]
    normal_exact: NDArray[np.float64]
    normal_blended: NDArray[np.float64]
    tet: NDArray[np.int64]
    t: NDArray[np.float64] | None = None
    normal_smooth: NDArray[np.float64] | None = None

    def normal(self, mode: str) -> NDArray[np.float64]:
        """The normals of a core.normals mode ("smooth", "exact" or "blended")."""
        return {"smooth": self.normal_smooth, "exact": self.normal_exact, "blended": self.normal_blended}[mode]


# ---------------------------------------------------------------------------------------
# ray / tetrahedron clipping


def clip_ray_tets(
    lam_near: NDArray[np.float64], lam_far: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """[s_enter, s_exit] of rays in tets from the barycentric coordinates (P, 4) of the
    ray's near point (s = 0) and far point (s = 1).

    λ_i(s) = α_i + s β_i with α = λ(near), β = λ(far) − λ(near); the inside of face i is
    λ_i ≥ 0.  Empty intersections have s_enter ≥ s_exit.
    """
    alpha = lam_near
    beta = lam_far - lam_near
    with np.errstate(divide="ignore", invalid="ignore"):
        s_face = -alpha / beta
    enter = np.where(beta > 0.0, s_face, -np.inf).max(axis=1)
    exit_ = np.where(beta < 0.0, s_face, np.inf).min(axis=1)
    parallel_outside = ((beta == 0.0) & (alpha < 0.0)).any(axis=1)
    s_enter = np.maximum(enter, 0.0)
    s_exit = np.where(parallel_outside, -np.inf, np.minimum(exit_, 1.0))
    return s_enter, s_exit


# ---------------------------------------------------------------------------------------
# candidate tets per pixel: screen-space bounding boxes of the projected tetrahedra


def projected_bounds(
    clip: NDArray[np.float64], width: int, height: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Pixel ranges (col_lo, col_hi, row_lo, row_hi) (inclusive) of tets from the clip
    coordinates (M, 4, 4) of their vertices; col_lo > col_hi for tets that no ray sees.

    The part of a tet in front of the near plane (z + w ≥ 0) is the convex hull of its
    vertices in front and of the points where its edges cross the plane; the perspective
    division maps it to the convex hull of those points' projections.
    """
    d = clip[..., 2] + clip[..., 3]  # signed distance to the near plane (clip space)
    front = d >= 0.0
    a, b = TET_EDGES[:, 0], TET_EDGES[:, 1]
    da, db = d[:, a], d[:, b]
    crosses = (da > 0.0) & (db < 0.0) | (da < 0.0) & (db > 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(crosses, da / (da - db), 0.0)
    cut = clip[:, a] + u[..., None] * (clip[:, b] - clip[:, a])  # (M, 6, 4)
    pts = np.concatenate([clip, cut], axis=1)  # (M, 10, 4)
    valid = np.concatenate([front, crosses], axis=1)
    w = pts[..., 3]
    bad_w = (valid & (w <= 1e-300)).any(axis=1)  # not a projection we can bound: whole screen
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(valid, pts[..., 0] / w, np.nan)
        y = np.where(valid, pts[..., 1] / w, np.nan)
    any_valid = valid.any(axis=1)
    # beyond the far plane (z − w > 0 at every vertex): invisible
    beyond_far = (clip[..., 2] - clip[..., 3] > 0.0).all(axis=1)
    visible = any_valid & ~beyond_far
    xmin = np.where(visible, np.where(valid, x, np.inf).min(axis=1), np.inf)
    xmax = np.where(visible, np.where(valid, x, -np.inf).max(axis=1), -np.inf)
    ymin = np.where(visible, np.where(valid, y, np.inf).min(axis=1), np.inf)
    ymax = np.where(visible, np.where(valid, y, -np.inf).max(axis=1), -np.inf)
    full = visible & bad_w
    xmin[full], ymin[full], xmax[full], ymax[full] = -1.0, -1.0, 1.0, 1.0
    big = 4.0 * (width + height)
    col_lo = np.ceil(np.clip((xmin + 1.0) * 0.5 * width - 0.5 - BBOX_MARGIN, -1, big))
    col_hi = np.floor(np.clip((xmax + 1.0) * 0.5 * width - 0.5 + BBOX_MARGIN, -big, width))
    row_lo = np.ceil(np.clip((1.0 - ymax) * 0.5 * height - 0.5 - BBOX_MARGIN, -1, big))
    row_hi = np.floor(np.clip((1.0 - ymin) * 0.5 * height - 0.5 + BBOX_MARGIN, -big, height))
    col_lo = np.maximum(np.nan_to_num(col_lo, nan=big), 0).astype(np.int64)
    col_hi = np.minimum(np.nan_to_num(col_hi, nan=-big), width - 1).astype(np.int64)
    row_lo = np.maximum(np.nan_to_num(row_lo, nan=big), 0).astype(np.int64)
    row_hi = np.minimum(np.nan_to_num(row_hi, nan=-big), height - 1).astype(np.int64)
    return col_lo, col_hi, row_lo, row_hi


def _pair_chunks(col_lo, col_hi, row_lo, row_hi, width: int, chunk: int):
    """Yield (tet ids, pixel ids) chunks of every pixel in every tet's box."""
    nx = np.maximum(col_hi - col_lo + 1, 0)
    ny = np.maximum(row_hi - row_lo + 1, 0)
    count = nx * ny
    tets = np.flatnonzero(count > 0)
    if len(tets) == 0:
        return
    cum = np.cumsum(count[tets])
    start = 0
    while start < len(tets):
        base = cum[start - 1] if start else 0
        stop = int(np.searchsorted(cum, base + chunk, side="right"))
        stop = max(stop, start + 1)
        ids = tets[start:stop]
        c = count[ids]
        tid = np.repeat(ids, c)
        local = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
        rows = row_lo[tid] + local // nx[tid]
        cols = col_lo[tid] + local % nx[tid]
        yield tid, rows * width + cols
        start = stop


# ---------------------------------------------------------------------------------------
# the ray caster


def world_tetraquad(tq: TetraQuad, model_matrix: ArrayLike | None) -> TetraQuad:
    """The TetraQuad in world coordinates p = M p_obj, as a TetraQuad whose origin is the
    world point M ô of the object's origin o and whose arrays are turned by M's linear
    part L only: vertices L v, quadrics L⁻ᵀ Q L⁻¹ (tets re-oriented if M mirrors), so
    no term of them grows with the translation."""
    if model_matrix is None:
        return tq
    M = np.asarray(model_matrix, dtype=np.float64)
    if M.shape != (4, 4) or not np.isfinite(M).all():
        raise TetraQuadError(f"model matrix must be a finite 4x4 matrix, got shape {M.shape}")
    if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0]):
        raise TetraQuadError("model matrix must be affine (last row 0 0 0 1)")
    if abs(np.linalg.det(M[:3, :3])) < 1e-300:
        raise TetraQuadError("model matrix is singular")
    L = np.eye(4)
    L[:3, :3] = M[:3, :3]
    vw = tq.vertices @ L[:3, :3].T
    Qw = _q.transform(tq.quadrics, L)
    Qw = 0.5 * (Qw + np.swapaxes(Qw, 1, 2))
    origin = M[:3, :3] @ tq.origin + M[:3, 3]
    return TetraQuad.from_arrays(vw, tq.tets, Qw, orient=True, metadata=tq.metadata, origin=origin)


def raycast(
    tq: TetraQuad,
    view: ArrayLike,
    projection: ArrayLike,
    width: int,
    height: int,
    model_matrix: ArrayLike | None = None,
    *,
    root_tolerance: float = 1e-12,
) -> RaycastResult:
    """Ray cast the zero set C = 0 of ``tq`` through every pixel centre (see module doc).

    ``view``, ``projection``: 4×4 column-vector matrices in the convention of
    :mod:`core.camera`; ``model_matrix``: object → world (affine), default identity.
    Returns a :class:`RaycastResult` of (height, width) images, row 0 at the top.
    """
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise TetraQuadError(f"image size must be positive, got {width}x{height}")
    P = np.asarray(projection, dtype=np.float64)
    tw = world_tetraquad(tq, model_matrix)
    # the view from the world TetraQuad's local frame (module doc: Frame)
    to_world = np.eye(4)
    to_world[:3, 3] = tw.origin
    V = np.asarray(view, dtype=np.float64) @ to_world
    tw = tw.at_origin()

    p_near, p_far, _ = pixel_rays(V, P, width, height)
    p_near = p_near.reshape(-1, 3)
    p_far = p_far.reshape(-1, 3)
    ray = p_far - p_near

    vh = _q.homogeneous(tw.vertices)
    clip = (vh @ (P @ V).T)[tw.tets]  # (M, 4, 4) clip coordinates of each tet's vertices
    bounds = projected_bounds(clip, width, height)
    packed = tw.packed_quadrics()

    n_pix = width * height
    best_s = np.full(n_pix, np.inf)
    best_t = np.full(n_pix, np.nan)
    best_tet = np.full(n_pix, -1, dtype=np.int64)

    for tid, pix in _pair_chunks(*bounds, width, CHUNK_PAIRS):
        # 1. clip each ray against its candidate tet's four face planes
        lam_near = tw.barycentric(p_near[pix], tid)
        lam_far = tw.barycentric(p_far[pix], tid)
        s_enter, s_exit = clip_ray_tets(lam_near, lam_far)
        keep = s_exit > s_enter
        if not keep.any():
            continue
        tid, pix, s_enter, s_exit = tid[keep], pix[keep], s_enter[keep], s_exit[keep]
        lam_near, beta = lam_near[keep], lam_far[keep] - lam_near[keep]
        # 2. the chord: entry/exit points and their interpolated quadrics
        p_in = p_near[pix] + s_enter[:, None] * ray[pix]
        p_out = p_near[pix] + s_exit[:, None] * ray[pix]
        coeffs = packed[tw.tets[tid]]  # (P, 4, 10)
        Q_in = _q.unpack(np.einsum("pk,pkc->pc", lam_near + s_enter[:, None] * beta, coeffs))
        Q_out = _q.unpack(np.einsum("pk,pkc->pc", lam_near + s_exit[:, None] * beta, coeffs))
        # 3. the root of the chord cubic nearest the viewer
        t = nearest_root(_q.chord_cubic(p_in, p_out, Q_in, Q_out), root_tolerance)
        found = np.isfinite(t)
        if not found.any():
            continue
        tid, pix, t = tid[found], pix[found], t[found]
        s = t * s_enter[found] + (1.0 - t) * s_exit[found]
        # 4. keep the nearest hit per pixel
        order = np.lexsort((s, pix))
        first = np.unique(pix[order], return_index=True)[1]
        sel = order[first]
        better = s[sel] < best_s[pix[sel]]
        sel = sel[better]
        best_s[pix[sel]] = s[sel]
        best_t[pix[sel]] = t[sel]
        best_tet[pix[sel]] = tid[sel]

    hit = best_tet >= 0
    points = np.full((n_pix, 3), np.nan)
    n_exact = np.full((n_pix, 3), np.nan)
    n_blend = np.full((n_pix, 3), np.nan)
    n_smooth = np.full((n_pix, 3), np.nan)
    depth = np.ones(n_pix)
    if hit.any():
        ph = p_near[hit] + best_s[hit, None] * ray[hit]
        points[hit] = ph + to_world[:3, 3]
        depth[hit] = window_depth(ph, V, P)
        n_exact[hit] = _unit(tw.gradient(ph, best_tet[hit], mode="exact"))
        n_blend[hit] = _unit(tw.gradient(ph, best_tet[hit], mode="blended"))
        n_smooth[hit] = shading_normals(tw, ph, best_tet[hit], "smooth")
    shape = (height, width)
    return RaycastResult(
        hit=hit.reshape(shape),
        depth=depth.reshape(shape),
        points=points.reshape(shape + (3,)),
        normal_exact=n_exact.reshape(shape + (3,)),
        normal_blended=n_blend.reshape(shape + (3,)),
        tet=best_tet.reshape(shape),
        t=best_t.reshape(shape),
        normal_smooth=n_smooth.reshape(shape + (3,)),
    )


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(n > 0.0, v / n, np.nan)
