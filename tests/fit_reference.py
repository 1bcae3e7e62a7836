"""The global fit's rows written out (the reference core.fit's assembly of the normal
equations is tested against)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from tetraquads.core import fit as F


def csr_rows(parts: list[tuple[NDArray, NDArray]], n_cols: int) -> sp.csr_matrix:
    """Stack row groups (data (R,k), columns (R,k)), k entries per row, into one CSR matrix."""
    total = sum(d.size for d, _ in parts)
    data = np.empty(total)
    cols = np.empty(total, dtype=np.int32)
    counts = []
    at = 0
    for d, c in parts:
        data[at : at + d.size] = d.reshape(-1)
        cols[at : at + d.size] = c.reshape(-1)
        at += d.size
        counts.append(np.full(len(d), d.shape[1], dtype=np.int64))
    indptr = np.concatenate([[0], np.cumsum(np.concatenate(counts))])
    return sp.csr_matrix((data, cols, indptr), shape=(len(indptr) - 1, n_cols))


def global_system(v: NDArray, t: NDArray, h: NDArray, s: F._Samples, dist: NDArray,
                   near: NDArray, params: F.FitParams):
    """Weighted rows A (R × 10N) and right-hand side b of the global fit (core.fit's
    module doc): their explicit definition.  The fit never forms A
    (core.fit._normal_equations assembles AᵀA and Aᵀb directly); the tests compare."""
    n = len(v)
    P = len(s.points)
    corners, value, grad = F._sample_rows(v, t, h, s)
    cols4 = (10 * corners[..., None] + np.arange(10)).reshape(P, 40)
    wv, wg = np.sqrt(params.value_weight), np.sqrt(params.gradient_weight)
    # gradient rows for every k-th sample only (``gradient_fraction``), weighted up by √k
    k = max(1, int(round(1.0 / params.gradient_fraction)))
    if k > 1:
        grad, gnormals, gcols, gcorners = grad[::k], s.normals[::k], cols4[::k], corners[::k]
        wg = wg * np.sqrt(k)
    else:
        gnormals, gcols, gcorners = s.normals, cols4, corners
    Pg = len(grad)
    parts = [((wv * value).reshape(P, 40), cols4),
             ((wg * grad).reshape(Pg * 3, 40), np.repeat(gcols, 3, axis=0))]
    rhs = [np.zeros(P), (wg * gnormals).ravel()]
    # smoothness rows per edge: value, gradient, Hessian of C_i − C_j at the midpoint
    if params.smoothness_weight + params.continuity_weight > 0:
        e, vg, hess = F._smoothness_rows(v, t, h, params)
        E = len(e)
        ecols = 10 * e[:, None, :, None] + np.arange(10)  # (E,1,2,10)
        parts.append((vg.reshape(E * 4, 20), np.broadcast_to(ecols, (E, 4, 2, 10)).reshape(E * 4, 20)))
        hcols = 10 * e[:, None, :] + np.arange(6)[None, :, None]  # (E,6,2): coefficient a..f
        parts.append((hess.reshape(E * 6, 2), hcols.reshape(E * 6, 2)))
        rhs.append(np.zeros(10 * E))
    # distance rows at vertices far from the data: C(v_i)/h_i = c_i[j] = d_i / h_i
    if params.distance_weight > 0:
        ramp = np.clip(near / (params.far_distance * h), 0.0, 1.0) ** 2
        wd = np.sqrt(params.distance_weight) * ramp
        parts.append((wd[:, None], (10 * np.arange(n) + 9)[:, None]))
        rhs.append(wd * dist / h)
    return csr_rows(parts, 10 * n), np.concatenate(rhs)
