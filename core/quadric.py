"""Quadrics: the one packing of the 10 coefficients, evaluation, and the chord cubic.

A quadric is a symmetric 4×4 matrix ``Q``; with the homogeneous point
``p̂ = [x, y, z, 1]`` its value is ``p̂ Q p̂ᵀ``.  The packing used everywhere in this
project (storage, GPU textures, the ``.npz`` format) is

    (a, b, c, d, e, f, g, h, i, j)  ⇄  Q = [[a, d, e, g],
                                             [d, b, f, h],
                                             [e, f, c, i],
                                             [g, h, i, j]]

so that ``p̂Qp̂ᵀ = a x² + b y² + c z² + 2d xy + 2e xz + 2f yz + 2g x + 2h y + 2i z + j``.

Sign convention: C < 0 inside, C > 0 outside, |∇C| ≈ 1 near the surface.

Chord cubic (the TetraQuads thesis's, with its t² and t¹ coefficients corrected): along ``p(t) = t p_in + (1−t) p_out`` with
``Q(t) = t Q_in + (1−t) Q_out``, and with a = p̂_in, b = p̂_out, A = Q_in, B = Q_out,
d = a − b, D = A − B::

    F(t) = bBbᵀ + t (2 dBbᵀ + bDbᵀ) + t² (dBdᵀ + 2 dDbᵀ) + t³ dDdᵀ
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Names of the packed coefficients, in packing order.
COEFFICIENT_NAMES: tuple[str, ...] = ("a", "b", "c", "d", "e", "f", "g", "h", "i", "j")

#: (row, column) of each packed coefficient in the 4×4 matrix (upper triangle).
PACK_INDEX: tuple[tuple[int, int], ...] = (
    (0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3), (3, 3),
)
_ROWS = np.array([r for r, _ in PACK_INDEX])
_COLS = np.array([c for _, c in PACK_INDEX])


def pack(Q: ArrayLike) -> NDArray[np.float64]:
    """(..., 4, 4) symmetric matrices → (..., 10) coefficients (a..j)."""
    Q = np.asarray(Q, dtype=np.float64)
    return Q[..., _ROWS, _COLS]


def unpack(coefficients: ArrayLike) -> NDArray[np.float64]:
    """(..., 10) coefficients (a..j) → (..., 4, 4) symmetric matrices."""
    k = np.asarray(coefficients, dtype=np.float64)
    Q = np.zeros(k.shape[:-1] + (4, 4), dtype=np.float64)
    Q[..., _ROWS, _COLS] = k
    Q[..., _COLS, _ROWS] = k
    return Q


def homogeneous(points: ArrayLike) -> NDArray[np.float64]:
    """(..., 3) points → (..., 4) homogeneous points p̂ = [x, y, z, 1]."""
    p = np.asarray(points, dtype=np.float64)
    return np.concatenate([p, np.ones(p.shape[:-1] + (1,))], axis=-1)


def evaluate(Q: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Value p̂ Q p̂ᵀ of quadrics (..., 4, 4) at points (..., 3), broadcast."""
    ph = homogeneous(points)
    return np.einsum("...i,...ij,...j->...", ph, np.asarray(Q, dtype=np.float64), ph)


def gradient(Q: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Gradient ∇(p̂ Q p̂ᵀ) = 2 Q[0:3, :] p̂ (the 3×4 rows, not the 3×3 block)."""
    ph = homogeneous(points)
    return 2.0 * np.einsum("...ij,...j->...i", np.asarray(Q, dtype=np.float64)[..., :3, :], ph)


def chord_cubic(
    p_in: ArrayLike, p_out: ArrayLike, Q_in: ArrayLike, Q_out: ArrayLike
) -> NDArray[np.float64]:
    """Coefficients (F0, F1, F2, F3) of F(t) = F0 + F1 t + F2 t² + F3 t³ (..., 4).

    F(t) = p̂(t) Q(t) p̂(t)ᵀ with p(t) = t p_in + (1−t) p_out, Q(t) = t Q_in + (1−t) Q_out,
    so F(0) = p̂_out Q_out p̂_outᵀ and F(1) = p̂_in Q_in p̂_inᵀ.
    """
    a = homogeneous(p_in)
    b = homogeneous(p_out)
    A = np.asarray(Q_in, dtype=np.float64)
    B = np.asarray(Q_out, dtype=np.float64)
    d = a - b
    D = A - B

    def form(x: NDArray, M: NDArray, y: NDArray) -> NDArray:
        return np.einsum("...i,...ij,...j->...", x, M, y)

    F0 = form(b, B, b)
    F1 = 2.0 * form(d, B, b) + form(b, D, b)
    F2 = form(d, B, d) + 2.0 * form(d, D, b)
    F3 = form(d, D, d)
    return np.stack(np.broadcast_arrays(F0, F1, F2, F3), axis=-1)


def eval_cubic(coefficients: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
    """Evaluate F(t) from chord_cubic coefficients (Horner)."""
    k = np.asarray(coefficients, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    return k[..., 0] + t * (k[..., 1] + t * (k[..., 2] + t * k[..., 3]))


#: |F(t_c)| ≤ this × Σ|F_k| at a critical point t_c of F counts as a tangent root.
TANGENT_TOLERANCE = 64 * np.finfo(np.float64).eps


def critical_points(coefficients: ArrayLike) -> NDArray[np.float64]:
    """Roots of F′(t) = F1 + 2 F2 t + 3 F3 t² inside (0, 1), shape (..., 2), descending,
    0.0 where there is none (a zero-length piece that never holds a sign change).

    Uses the cancellation-free quadratic formula q = −(b + sign(b)√Δ)/2, roots q/a, c/q,
    which also covers F3 → 0 (one root runs off to infinity and is dropped).
    """
    F = np.asarray(coefficients, dtype=np.float64)
    a, b, c = 3.0 * F[..., 3], 2.0 * F[..., 2], F[..., 1]
    disc = b * b - 4.0 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.sqrt(np.maximum(disc, 0.0))
        q = -0.5 * (b + np.where(b >= 0.0, sq, -sq))
        r = np.stack([q / a, c / q], axis=-1)  # a = 0: q/a = ±inf, c/q = −c/b
    r = np.where((disc[..., None] >= 0.0) & (r > 0.0) & (r < 1.0), r, 0.0)
    return -np.sort(-r, axis=-1)


def nearest_root(coefficients: ArrayLike, root_tolerance: float = 1e-12) -> NDArray[np.float64]:
    """Largest t ∈ [0, 1] where the chord cubic F changes sign (..., ), NaN where none.

    [0, 1] is split at the critical points of F into monotonic pieces; walking from t = 1
    (the viewer's side) the first piece whose ends differ in sign ("F > 0" against
    "F ≤ 0") brackets exactly one root: bisection to ``root_tolerance``, then two
    Newton steps kept inside the bracket.  Tangent roots (no sign change) are not roots:
    a critical point where |F| ≤ :data:`TANGENT_TOLERANCE` · Σ|F_k| is taken as tangent,
    so rounding cannot turn a touching root into a pair of crossings; a triple root
    (which does change sign) is still found.
    """
    F = np.asarray(coefficients, dtype=np.float64)
    shape = F.shape[:-1]
    F = F.reshape(-1, 4)
    crit = critical_points(F)
    # A critical point where F vanishes to rounding is a tangent (double) root: drop it so
    # its two monotonic pieces merge; their ends have equal signs unless another root (or
    # a triple root, which does change sign) lies between them.
    tangent = np.abs(eval_cubic(F[:, None, :], crit)) <= TANGENT_TOLERANCE * np.abs(F).sum(axis=1, keepdims=True)
    c_hi = np.where(tangent[:, 0], 1.0, crit[:, 0])
    c_lo = np.where(tangent[:, 1], c_hi, crit[:, 1])
    breaks = np.stack([np.ones(len(F)), c_hi, c_lo, np.zeros(len(F))], axis=1)
    positive = eval_cubic(F[:, None, :], breaks) > 0.0
    change = positive[:, :-1] != positive[:, 1:]
    has = change.any(axis=1)
    out = np.full(len(F), np.nan)
    if not has.any():
        return out.reshape(shape)
    idx = np.flatnonzero(has)
    k = np.argmax(change[idx], axis=1)
    Fk = F[idx]
    hi = breaks[idx, k]
    lo = breaks[idx, k + 1]
    hi_positive = positive[idx, k]
    steps = int(np.clip(np.ceil(np.log2(1.0 / max(root_tolerance, 1e-300))), 1, 64))
    for _ in range(steps):
        mid = 0.5 * (hi + lo)
        same = (eval_cubic(Fk, mid) > 0.0) == hi_positive
        hi = np.where(same, mid, hi)
        lo = np.where(same, lo, mid)
        if np.max(hi - lo) <= root_tolerance:
            break
    t = 0.5 * (hi + lo)
    for _ in range(2):  # Newton polish, safeguarded by the bracket
        f = eval_cubic(Fk, t)
        df = Fk[:, 1] + t * (2.0 * Fk[:, 2] + 3.0 * t * Fk[:, 3])
        with np.errstate(divide="ignore", invalid="ignore"):
            tn = t - f / df
        t = np.where(np.isfinite(tn) & (tn >= lo) & (tn <= hi), tn, t)
    out[idx] = t
    return out.reshape(shape)


# ---------------------------------------------------------------------------------------
# Analytic quadrics (C < 0 inside, |∇C| = 1 on the surface)


def sphere(center: ArrayLike = (0.0, 0.0, 0.0), radius: float = 1.0) -> NDArray[np.float64]:
    """Quadric of the sphere: C(p) = (|p − c|² − r²) / (2r), |∇C| = 1 on the surface."""
    return ellipsoid(center, (radius, radius, radius))


def ellipsoid(center: ArrayLike, radii: ArrayLike) -> NDArray[np.float64]:
    """Axis-aligned ellipsoid Σ ((x_k − c_k)/r_k)² − 1, scaled by min(r)/2.

    The scale makes |∇C| = 1 at the end of the shortest axis (C ≈ signed distance).
    """
    c = np.asarray(center, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)
    if np.any(r <= 0):
        raise ValueError("ellipsoid radii must be positive")
    w = 1.0 / r**2
    Q = np.zeros((4, 4))
    Q[[0, 1, 2], [0, 1, 2]] = w
    Q[:3, 3] = Q[3, :3] = -w * c
    Q[3, 3] = float(np.sum(w * c * c)) - 1.0
    return Q * (r.min() / 2.0)


def plane(normal: ArrayLike, offset: float) -> NDArray[np.float64]:
    """Plane n·p − offset (n normalised): a degenerate quadric, exact signed distance."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    Q = np.zeros((4, 4))
    Q[:3, 3] = Q[3, :3] = 0.5 * n
    Q[3, 3] = -float(offset)
    return Q


def transform(Q: ArrayLike, matrix: ArrayLike) -> NDArray[np.float64]:
    """Quadric in new coordinates p' = M p (M 4×4 affine): Q' = M⁻ᵀ Q M⁻¹."""
    Minv = np.linalg.inv(np.asarray(matrix, dtype=np.float64))
    # two broadcast products: numpy runs each as one matrix product over the stack
    # (a three-operand einsum loops in C over every quadric)
    return np.matmul(np.matmul(Minv.T, np.asarray(Q, dtype=np.float64)), Minv)


def translate(Q: ArrayLike, offset: ArrayLike) -> NDArray[np.float64]:
    """Quadrics (..., 4, 4) of the same field in coordinates moved by ``offset`` (3,):
    with p = p' + offset, C(p) = p̂ Q p̂ᵀ = p̂' Q' p̂'ᵀ for Q' = Tᵀ Q T, T = [[I, t], [0ᵀ, 1]].
    Written out, Q = [[A, b], [bᵀ, c]] becomes A' = A, b' = b + A t, c' = c + tᵀ(2 b + A t):
    no matrix inverse, and an offset of zero returns Q unchanged bit for bit."""
    Q = np.asarray(Q, dtype=np.float64)
    t = np.asarray(offset, dtype=np.float64).reshape(3)
    out = np.array(Q, dtype=np.float64, copy=True)
    if not t.any():
        return out
    At = Q[..., :3, :3] @ t  # (..., 3)
    b = Q[..., :3, 3]
    b_new = b + At
    out[..., :3, 3] = b_new
    out[..., 3, :3] = b_new
    out[..., 3, 3] = Q[..., 3, 3] + (2.0 * b + At) @ t
    return out
