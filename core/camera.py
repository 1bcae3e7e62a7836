"""The one camera convention of the project (viewport, screenshots, batch, tests).

- Matrices are 4×4 float64 acting on column vectors: ``p_eye = view @ p̂_world``,
  ``clip = projection @ p_eye``; OpenGL conventions (the eye looks down −Z, clip space
  z ∈ [−w, w]).
- NDC = clip.xyz / clip.w; **window depth = 0.5 · ndc_z + 0.5** (0 at the near plane,
  1 at the far plane); 1.0 also means "no surface" in depth images.
- Images: row 0 is the **top** of the image (like a PNG); pixel (row, col) has its centre
  at ndc_x = (col + 0.5) / W · 2 − 1, ndc_y = 1 − (row + 0.5) / H · 2.
- ``CAMERA.npz`` files hold ``view_matrix`` and ``projection_matrix`` in this convention.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import FormatError


def inverse(m: ArrayLike) -> NDArray[np.float64]:
    """The inverse of one 4×4 matrix in float64, by 2×2 minors (the Laplace expansion
    along the top and bottom row pairs), without LAPACK: numpy's threaded LAPACK waits
    for the cores that a software rasteriser's threads hold during a draw callback.
    Raises numpy.linalg.LinAlgError for a singular matrix."""
    (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23), (a30, a31, a32, a33) = (
        [float(x) for x in row] for row in np.asarray(m, dtype=np.float64)
    )
    s0, s1, s2 = a00 * a11 - a10 * a01, a00 * a12 - a10 * a02, a00 * a13 - a10 * a03
    s3, s4, s5 = a01 * a12 - a11 * a02, a01 * a13 - a11 * a03, a02 * a13 - a12 * a03
    c5, c4, c3 = a22 * a33 - a32 * a23, a21 * a33 - a31 * a23, a21 * a32 - a31 * a22
    c2, c1, c0 = a20 * a33 - a30 * a23, a20 * a32 - a30 * a22, a20 * a31 - a30 * a21
    det = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
    if not np.isfinite(det) or det == 0.0:
        raise np.linalg.LinAlgError("Singular matrix")
    k = 1.0 / det
    return k * np.array([
        [a11 * c5 - a12 * c4 + a13 * c3, -a01 * c5 + a02 * c4 - a03 * c3,
         a31 * s5 - a32 * s4 + a33 * s3, -a21 * s5 + a22 * s4 - a23 * s3],
        [-a10 * c5 + a12 * c2 - a13 * c1, a00 * c5 - a02 * c2 + a03 * c1,
         -a30 * s5 + a32 * s2 - a33 * s1, a20 * s5 - a22 * s2 + a23 * s1],
        [a10 * c4 - a11 * c2 + a13 * c0, -a00 * c4 + a01 * c2 - a03 * c0,
         a30 * s4 - a31 * s2 + a33 * s0, -a20 * s4 + a21 * s2 - a23 * s0],
        [-a10 * c3 + a11 * c1 - a12 * c0, a00 * c3 - a01 * c1 + a02 * c0,
         -a30 * s3 + a31 * s1 - a32 * s0, a20 * s3 - a21 * s1 + a22 * s0],
    ])


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> NDArray[np.float64]:
    """World → eye matrix of a camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - eye
    f /= np.linalg.norm(f)
    u = np.asarray(up, dtype=np.float64)
    if abs(np.dot(f, u / np.linalg.norm(u))) > 0.999:
        u = np.array([0.0, 1.0, 0.0]) if abs(f[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    s = np.cross(f, u)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    V = np.eye(4)
    V[0, :3], V[1, :3], V[2, :3] = s, u, -f
    V[:3, 3] = -V[:3, :3] @ eye
    return V


def perspective(fov_y: float, aspect: float, near: float, far: float) -> NDArray[np.float64]:
    """OpenGL perspective projection (fov_y in radians, aspect = width / height)."""
    f = 1.0 / np.tan(fov_y / 2.0)
    P = np.zeros((4, 4))
    P[0, 0] = f / aspect
    P[1, 1] = f
    P[2, 2] = (far + near) / (near - far)
    P[2, 3] = 2.0 * far * near / (near - far)
    P[3, 2] = -1.0
    return P


def orthographic(half_height: float, aspect: float, near: float, far: float) -> NDArray[np.float64]:
    """OpenGL orthographic projection of the box |x| ≤ h·aspect, |y| ≤ h, z ∈ [−far, −near]."""
    P = np.eye(4)
    P[0, 0] = 1.0 / (half_height * aspect)
    P[1, 1] = 1.0 / half_height
    P[2, 2] = -2.0 / (far - near)
    P[2, 3] = -(far + near) / (far - near)
    return P


#: Default viewing direction of automatic framing (from the target towards the eye).
FRAME_DIRECTION = (0.55, -0.75, 0.38)


def frame_bounds(
    lower: ArrayLike,
    upper: ArrayLike,
    aspect: float = 1.0,
    fov_y: float = np.radians(40.0),
    direction: ArrayLike = FRAME_DIRECTION,
    margin: float = 1.1,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(view, projection) of a perspective camera that frames the box [lower, upper]."""
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    center = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-12)
    half = fov_y / 2.0 if aspect >= 1.0 else np.arctan(np.tan(fov_y / 2.0) * aspect)
    dist = margin * radius / np.sin(half)
    d = np.asarray(direction, dtype=np.float64)
    eye = center + dist * d / np.linalg.norm(d)
    near = max(dist - 1.5 * radius, dist * 1e-3)
    far = dist + 1.5 * radius
    return look_at(eye, center), perspective(fov_y, aspect, near, far)


def pixel_ndc(width: int, height: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(H, W) NDC x and y of pixel centres, row 0 at the top."""
    x = (np.arange(width) + 0.5) / width * 2.0 - 1.0
    y = 1.0 - (np.arange(height) + 0.5) / height * 2.0
    return np.meshgrid(x, y)


def unproject(ndc: ArrayLike, view: ArrayLike, projection: ArrayLike) -> NDArray[np.float64]:
    """World points (..., 3) of NDC points (..., 3)."""
    ndc = np.asarray(ndc, dtype=np.float64)
    inv = np.linalg.inv(np.asarray(projection, dtype=np.float64) @ np.asarray(view, dtype=np.float64))
    h = np.concatenate([ndc, np.ones(ndc.shape[:-1] + (1,))], axis=-1) @ inv.T
    return h[..., :3] / h[..., 3:4]


def pixel_rays(
    view: ArrayLike, projection: ArrayLike, width: int, height: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Rays through pixel centres: (near points, far points, unit directions), each (H, W, 3).

    The near point lies on the near plane (window depth 0), the far point on the far
    plane (window depth 1); works for perspective and orthographic projections.
    """
    x, y = pixel_ndc(width, height)
    p_near = unproject(np.stack([x, y, -np.ones_like(x)], axis=-1), view, projection)
    p_far = unproject(np.stack([x, y, np.ones_like(x)], axis=-1), view, projection)
    d = p_far - p_near
    return p_near, p_far, d / np.linalg.norm(d, axis=-1, keepdims=True)


def ray_direction_matrix(mvp: ArrayLike) -> NDArray[np.float64]:
    """3×3 R with R (x, y, 1) = the direction (into the scene, not normalised) of the ray
    through NDC (x, y), in the space ``mvp`` maps from.

    The ray is the line of the unprojections inv(mvp) (x, y, z, 1); its point at
    infinity (homogeneous w = 0) is affine in (x, y), so R holds exactly what a shader
    would otherwise get by subtracting the near- from the far-plane point, whose
    unprojection cancels in float32 (w = 1/far from terms of size 1/near).
    Orthographic views: every column but the last is zero.
    """
    inv = inverse(mvp)
    w_z = inv[3, 2]
    if abs(w_z) <= 1e-12 * max(np.abs(inv[3]).max(), 1e-300):  # orthographic: w does not depend on z
        R = np.zeros((3, 3))
        R[:, 2] = inv[:3, 2]
        return R
    cols = [inv[:, 0] - inv[:, 2] * inv[3, 0] / w_z, inv[:, 1] - inv[:, 2] * inv[3, 1] / w_z,
            inv[:, 3] - inv[:, 2] * inv[3, 3] / w_z]
    R = np.stack(cols, axis=1)[:3]
    near = inv @ [0.0, 0.0, -1.0, 1.0]
    far = inv @ [0.0, 0.0, 1.0, 1.0]
    if np.dot(R[:, 2], far[:3] / far[3] - near[:3] / near[3]) < 0:
        R = -R
    return R


def is_perspective(projection: ArrayLike) -> bool:
    """True for a perspective projection (clip w depends on the depth), False for an
    orthographic one."""
    return abs(float(np.asarray(projection, dtype=np.float64)[3, 3])) < 0.5


def object_eye(model_view: ArrayLike, perspective: bool) -> NDArray[np.float64]:
    """The eye in the space ``model_view`` maps from: (x, y, z, 1), or for orthographic
    views the ray direction (d, 0)."""
    inv_mv = inverse(model_view)
    return inv_mv[:, 3].copy() if perspective else np.append(inv_mv[:3, :3] @ [0.0, 0.0, -1.0], 0.0)


def eye_point(model_view: ArrayLike, perspective: bool) -> NDArray[np.float64]:
    """The eye as a homogeneous point of the space ``model_view`` maps from: (x, y, z, 1),
    or for orthographic views the point at infinity behind the viewer, (−d, 0) (d the
    ray direction)."""
    e = object_eye(model_view, perspective)
    return e if perspective else np.append(-e[:3], 0.0)


def window_depth(points: ArrayLike, view: ArrayLike, projection: ArrayLike) -> NDArray[np.float64]:
    """Window depth 0.5·ndc_z + 0.5 of world points (..., 3)."""
    p = np.asarray(points, dtype=np.float64)
    h = np.concatenate([p, np.ones(p.shape[:-1] + (1,))], axis=-1)
    clip = h @ (np.asarray(projection, dtype=np.float64) @ np.asarray(view, dtype=np.float64)).T
    return 0.5 * clip[..., 2] / clip[..., 3] + 0.5


def save_camera(path: str | os.PathLike, view: ArrayLike, projection: ArrayLike) -> None:
    np.savez(Path(path), view_matrix=np.asarray(view, dtype=np.float64), projection_matrix=np.asarray(projection, dtype=np.float64))


#: Largest magnitude of a camera matrix entry: beyond it the products of a frame's
#: matrices leave float32 (the GPU) and lose float64's precision.
MAX_CAMERA_ENTRY = 1e15


def load_camera(path: str | os.PathLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Read ``view_matrix`` and ``projection_matrix`` (4×4 each) from a CAMERA.npz; any
    fault (not an archive, missing or non-numeric matrices, NaN, entries beyond
    MAX_CAMERA_ENTRY, a singular camera) raises a one-line FormatError."""
    from .io import read_npz

    path = Path(path)
    data = read_npz(path, ("view_matrix", "projection_matrix"), what="camera .npz")
    matrices = []
    for name in ("view_matrix", "projection_matrix"):
        M = data[name]
        if M.shape != (4, 4):
            raise FormatError(f"{path.name}: {name} must be a 4x4 matrix, got shape {M.shape}")
        if not (np.issubdtype(M.dtype, np.floating) or np.issubdtype(M.dtype, np.integer)) or M.dtype == bool:
            raise FormatError(f"{path.name}: {name} must hold real numbers, got dtype {M.dtype}")
        M = M.astype(np.float64)
        if not np.isfinite(M).all():
            raise FormatError(f"{path.name}: {name} contains NaN or infinite values")
        top = float(np.abs(M).max())
        if top > MAX_CAMERA_ENTRY:
            raise FormatError(
                f"{path.name}: {name} has entries up to {top:.3g}; camera matrices need entries below {MAX_CAMERA_ENTRY:.0e}"
            )
        matrices.append(M)
    V, P = matrices
    with np.errstate(all="ignore"):
        PV = P @ V
        try:
            singular = not np.isfinite(inverse(PV)).all()
        except np.linalg.LinAlgError:
            singular = True
    if singular:
        raise FormatError(f"{path.name}: camera matrices are singular (projection @ view has no inverse)")
    return V, P
