"""Back-facing culling of the root pass: which tetrahedra the renderer may skip.

Where C only rises along every view ray through a tetrahedron (∇C·d > 0 over it,
:func:`facing_away`), its roots are exits, never first hits — provided every ray meets
C > 0 wherever it enters the domain before its first root
(core.topology.first_entries_positive) and, with the near plane in the object's box,
starts where that holds too (:class:`RayStarts`).  :class:`BackfaceCulling` holds these
tests for one uploaded TetraQuad; shaders/draw.py asks it, per view, whether to cull and
which tetrahedra.  Pure numpy: no ``gpu`` here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


class FacingAway:
    """:func:`facing_away` for one set of tets and a changing eye (run on every frame
    the eye moves).  With d_c = c − e, the cosines are b·d_c / |d_c| = (b·c − b·e) /
    |d_c|, and |d_c| is one per tet: rows (−b, b·c) are kept, so an eye costs one
    matrix-vector product with (e, 1) and a minimum over 10 long rows (not a minimum
    over a short last axis, which numpy reduces slowly)."""

    def __init__(self, centres: ArrayLike, radii: ArrayLike, hull: ArrayLike) -> None:
        self.centres = np.asarray(centres, dtype=np.float64)
        self.radii = np.asarray(radii, dtype=np.float64)
        h = np.ascontiguousarray(np.asarray(hull, dtype=np.float64).transpose(1, 0, 2))  # (K, M, 3)
        #: (K·M, 4) rows (−b, b·c), k-major
        self.rows = np.concatenate([-h, np.einsum("kmd,md->km", h, self.centres)[..., None]], axis=2).reshape(-1, 4)
        # reused for every eye: fresh large arrays cost page faults on each call
        self._work = np.empty(len(self.rows))

    def __call__(self, eye: ArrayLike) -> NDArray[np.bool_]:
        e = np.asarray(eye, dtype=np.float64)
        m = len(self.centres)
        if e[3] != 0.0:
            p = e[:3] / e[3]
            d = self.centres - p
            dist = np.sqrt(np.einsum("md,md->m", d, d))
            inside = ~(dist > 1.0001 * self.radii)
            sin_phi = np.clip(self.radii / np.where(inside, 1.0, dist), 0.0, 1.0)
            dot = np.matmul(self.rows, np.append(p, 1.0), out=self._work).reshape(-1, m)  # b·(c − p)
            cos_b = dot.min(axis=0) / np.where(dist > 0, dist, 1.0)
        else:
            u = -e[:3] / np.linalg.norm(e[:3])
            inside = np.zeros(m, dtype=bool)
            sin_phi = np.zeros(m)
            cos_b = np.matmul(self.rows, np.append(u, 0.0), out=self._work).reshape(-1, m).min(axis=0)  # b·u
        return ~inside & (cos_b > sin_phi + 1e-3)


class RayStarts:
    """Where the view rays may start inside the box of the drawn tets (the near plane
    crossing it: the eye inside or just in front of the object) with the back-facing
    culling still sound: every ray must then begin with C > 0 or outside the domain in
    a region from which rays enter it with C > 0 (core.topology.first_entries_positive).

    A voxel grid over the box [``lower``, ``upper``] (at most ``resolution`` voxels
    along its longest side).  Marked: the voxels a box of ``nonpositive`` (tets where C
    may be ≤ 0, Bernstein minimum ≤ 0, core.bernstein.bernstein_range) touches, closed and by a
    hair more.  Safe: the unmarked voxels joined through faces of unmarked voxels to
    the outside of the box.  A point of a safe voxel lies in no tet where C may be
    ≤ 0, so it is in a tet with C > 0 or outside the domain; and a path from it to
    outside the box meets no such tet, so no closed sheet with C < 0 (the inner
    boundary of a band) lies between it and the outside.  Outside the box of the drawn
    tets there is no point with C ≤ 0 and no such sheet when first_entries_positive
    holds (leaving the box, C could only change sign in a drawn tet): rays starting
    there are safe.  Conservative: a near plane through a positive pocket enclosed by
    the object is refused too.
    """

    def __init__(
        self, lower: ArrayLike, upper: ArrayLike, vertices: ArrayLike, nonpositive: ArrayLike, resolution: int = 64
    ) -> None:
        from scipy import ndimage

        self.lower = np.asarray(lower, dtype=np.float64)
        extent = np.asarray(upper, dtype=np.float64) - self.lower
        longest = max(float(extent.max()), 1e-300)
        self.shape = tuple(int(n) for n in np.maximum(np.ceil(resolution * extent / longest), 1))
        self.voxel = np.where(extent > 0, extent / np.array(self.shape), 1.0)
        v = np.asarray(vertices, dtype=np.float64)
        t = np.asarray(nonpositive)
        marked = np.zeros(self.shape, dtype=bool)
        if len(t):
            box_lo = v[t[:, 0]].copy()
            box_hi = box_lo.copy()
            for k in range(1, t.shape[1]):
                np.minimum(box_lo, v[t[:, k]], out=box_lo)
                np.maximum(box_hi, v[t[:, k]], out=box_hi)
            i_lo, i_hi = self._cells(box_lo, box_hi)
            inside = (i_lo <= i_hi).all(axis=1)
            # paint the boxes: +1/−1 at the corners of a difference array, then prefix sums
            n = np.array(self.shape) + 1
            diff = np.zeros(int(np.prod(n)), dtype=np.int64)
            for corner in range(8):
                bits = [(corner >> k) & 1 for k in range(3)]
                idx = np.where(bits, i_hi[inside] + 1, i_lo[inside])
                sign = -1 if sum(bits) % 2 else 1
                diff += sign * np.bincount(np.ravel_multi_index(idx.T, n), minlength=diff.size)
            count = diff.reshape(n).cumsum(0).cumsum(1).cumsum(2)[:-1, :-1, :-1]
            marked = count > 0
        free = np.pad(~marked, 1, constant_values=True)  # with a layer of outside around it
        label, _ = ndimage.label(free)  # faces only (the default structure)
        #: (nx, ny, nz) the safe voxels
        self.safe = (label == label[0, 0, 0])[1:-1, 1:-1, 1:-1]

    def _cells(self, lo: NDArray, hi: NDArray, pad: float = 1e-6) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Index ranges (clipped to the grid; empty where lo > hi) of the voxels the boxes
        [lo, hi] touch, widened by ``pad`` voxels."""
        top = np.array(self.shape) - 1
        i_lo = np.floor((lo - self.lower) / self.voxel - pad)
        i_hi = np.floor((hi - self.lower) / self.voxel + pad)
        empty = (i_hi < 0) | (i_lo > top)
        i_lo = np.clip(i_lo, 0, top).astype(np.int64)
        i_hi = np.where(empty, -1, np.clip(i_hi, 0, top)).astype(np.int64)
        return i_lo, i_hi

    def plane_is_safe(self, corners: ArrayLike) -> bool:
        """True when rays may start anywhere on the convex planar polygon ``corners``
        (K, 3) (the near-plane rectangle, object space): every voxel its plane meets
        within its bounding box is safe."""
        c = np.asarray(corners, dtype=np.float64)
        if not np.isfinite(c).all():
            return False
        i_lo, i_hi = self._cells(c.min(axis=0)[None], c.max(axis=0)[None])
        i_lo, i_hi = i_lo[0], i_hi[0]
        if (i_lo > i_hi).any():
            return True  # the polygon misses the box
        normal = np.cross(c[1] - c[0], c[2] - c[0])
        if not np.linalg.norm(normal) > 0:
            return False
        grids = np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(i_lo, i_hi)], indexing="ij")
        cells = np.stack([g.ravel() for g in grids], axis=1)
        centre = self.lower + (cells + 0.5) * self.voxel
        # a voxel meets the plane when its centre is within its half-width along the normal
        reach = 0.5 * np.abs(normal) @ self.voxel * (1.0 + 1e-6)
        near = np.abs((centre - c[0]) @ normal) <= reach
        return bool(self.safe[tuple(cells[near].T)].all())


def facing_away(
    centres: ArrayLike, radii: ArrayLike, hull: ArrayLike, eye: ArrayLike
) -> NDArray[np.bool_]:
    """(M,) True where ∇C·d > 0 over the whole tet for every ray direction d through it,
    so C only rises along the rays there and its roots are exits, never first hits.

    ∇C is a non-negative combination of the tet's ``hull`` vectors (core.bernstein.gradient_hull);
    the ray directions through the tet's bounding sphere (``centres``, ``radii``) lie in
    the cone around d_c = centre − eye of half-angle φ = asin(r / |d_c|) (``eye`` =
    (x, y, z, 1); for orthographic views (d, 0), the ray direction, φ = 0).  Every hull
    vector b with ∠(b, d_c) < 90° − φ has b·d > 0 for all those d, and so has every
    non-negative combination: culled when cos ∠(b, d_c) > sin φ + 10⁻³ for all of them.
    (:class:`FacingAway` tests many eyes.)
    """
    return FacingAway(centres, radii, hull)(eye)


class BackfaceCulling:
    """The back-facing culling of one set of drawn tets: ``sound`` when every ray from
    outside the box enters the domain with C > 0 before its first root
    (core.topology.first_entries_positive over all the tets), :class:`RayStarts` over
    the drawn tets' box for eyes near or inside it, and :class:`FacingAway` for the
    drawn tets (centres, radii, gradient hulls)."""

    def __init__(self, sound: bool, facing: FacingAway, starts: RayStarts | None) -> None:
        self.sound = bool(sound)
        self.facing = facing
        self.starts = starts

    def sound_from(self, near_corners: NDArray[np.float64] | None) -> bool:
        """Whether culling is sound for rays starting on the near-plane polygon
        ``near_corners`` (K, 3) (None: the near plane misses the box)."""
        if not self.sound:
            return False
        if near_corners is None:
            return True
        return self.starts is not None and self.starts.plane_is_safe(near_corners)
