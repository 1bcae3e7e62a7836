"""The vertex batches of the renderer's passes.

- :func:`face_batch`: the root pass's faces, 4 vertex invocations per tetrahedron
  (attribute ``corner_id`` = 4 m + c, m the position in the draw order, c the corner;
  indexed by the outward faces of core.topology.TET_FACES_OUTWARD), shared by every
  TetraQuad and grown by powers of two;
- :func:`cover_batch`: a cover of the full-screen passes (homogeneous object-space
  points, attribute ``pos``): an object's convex hull (core.hull.covering_hull), or a
  quad beyond the viewport's edges (:func:`screen_cover`) when the object crosses the
  near plane.

Built on first use (never at import or register time); :func:`clear_cache` forgets them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ..core.camera import inverse
from ..core.topology import TET_FACES_OUTWARD

#: A quad beyond the viewport's edges in NDC (x, y; z = 0): the cover of the screen
#: passes when the object crosses the near plane, unprojected per frame.
SCREEN_QUAD_NDC = ((-2.0, -2.0), (2.0, -2.0), (2.0, 2.0), (-2.0, 2.0))

_cache: dict[str, tuple] = {}


def face_batch(n_tets: int):
    """Indexed batch of at least ``n_tets`` tetrahedra for the root pass: attribute
    ``corner_id`` = 4 m + c, the faces TET_FACES_OUTWARD of each m (4 vertex invocations
    per tetrahedron; one non-instanced draw of ``12 n`` indices with ``draw_range``)."""
    batch, capacity = _cache.get("faces", (None, 0))
    if batch is None or capacity < n_tets:
        import gpu

        capacity = max(1024, 1 << int(np.ceil(np.log2(max(n_tets, 1)))))
        fmt = gpu.types.GPUVertFormat()
        fmt.attr_add(id="corner_id", comp_type="I32", len=1, fetch_mode="INT")
        vbo = gpu.types.GPUVertBuf(fmt, 4 * capacity)
        vbo.attr_fill("corner_id", np.arange(4 * capacity, dtype=np.int32))
        tris = 4 * np.arange(capacity, dtype=np.int32)[:, None, None] + np.array(TET_FACES_OUTWARD, dtype=np.int32)
        ibo = gpu.types.GPUIndexBuf(type="TRIS", seq=tris.reshape(-1, 3))
        batch = gpu.types.GPUBatch(type="TRIS", buf=vbo, elem=ibo)
        _cache["faces"] = (batch, capacity)
    return batch


def cover_batch(vertices: ArrayLike, triangles: ArrayLike | None = None):
    """GPUBatch of a cover of the screen passes (tetra_composite.glsl): attribute ``pos``
    = homogeneous object-space points (K, 4) (or (K, 3), w = 1), indexed ``triangles``
    (F, 3), or two triangles over four points in order when ``triangles`` is None."""
    import gpu

    v = np.asarray(vertices, dtype=np.float64)
    if v.shape[1] == 3:
        v = np.concatenate([v, np.ones((len(v), 1))], axis=1)
    fmt = gpu.types.GPUVertFormat()
    fmt.attr_add(id="pos", comp_type="F32", len=4, fetch_mode="FLOAT")
    vbo = gpu.types.GPUVertBuf(fmt, len(v))
    vbo.attr_fill("pos", v.astype(np.float32))
    tris = np.array([[0, 1, 2], [0, 2, 3]]) if triangles is None else np.asarray(triangles)
    ibo = gpu.types.GPUIndexBuf(type="TRIS", seq=tris.astype(np.int32))
    return gpu.types.GPUBatch(type="TRIS", buf=vbo, elem=ibo)


def screen_cover(mvp: ArrayLike):
    """The cover of a frame whose object crosses the near plane (the eye may be inside
    its hull): :data:`SCREEN_QUAD_NDC` unprojected to object space (homogeneous) through
    this frame's ``mvp``."""
    ndc = np.array([[x, y, 0.0, 1.0] for x, y in SCREEN_QUAD_NDC])
    return cover_batch(ndc @ inverse(np.asarray(mvp, dtype=np.float64)).T)


def clear_cache() -> None:
    """Forget the shared batches (they are rebuilt on the next draw)."""
    _cache.clear()
