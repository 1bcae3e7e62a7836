"""The GPU resources of one uploaded TetraQuad: its data textures and its cover.

:class:`GPUTetraQuad` uploads a :class:`shaders.prepare.PreparedTetraQuad` once —
RGBA32F textures ``positions`` (16 bytes per vertex), ``quadrics`` (48 bytes per
vertex; these two also hold the vertex's smooth-gradient node), ``tets`` (16 bytes per
drawn tet), ``bernstein`` (80 bytes per drawn tet), ``lambda_map`` (48 bytes per drawn
tet), ``tet_edges`` (24 bytes per drawn tet) and ``gradient_nodes`` (16 bytes per drawn
edge), laid out as shaders/layout.py says, and the
cover batch of the full-screen passes (a few hundred triangles) — and holds nothing that
depends on a view: the draw order, the culling of an eye and the near-plane list are
per view (shaders/views.py), so every viewport, linked duplicate and screenshot draws
from the same upload.  The wireframe's edge batch is built on first request.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..core.errors import TetraQuadError
from .batches import cover_batch
from .layout import texture_layout
from .prepare import PreparedTetraQuad, prepare


def data_texture(texels: NDArray[np.float32]):
    """An RGBA32F texture of (n, 4) texels, or R32F of (n,) values (shaders/layout.py);
    and its bytes."""
    import gpu

    texels = np.asarray(texels, dtype=np.float32)
    n = len(texels)
    w, h = texture_layout(n)
    limit = gpu.capabilities.max_texture_size_get()
    if h > limit:
        raise TetraQuadError(f"TetraQuad too large for the GPU ray caster: {n} texels need {h} texture rows (at most {limit})")
    data = np.zeros((h * w,) + texels.shape[1:], dtype=np.float32)
    data[:n] = texels
    buf = gpu.types.Buffer("FLOAT", data.size, data.ravel())
    fmt = "RGBA32F" if texels.ndim == 2 else "R32F"
    return gpu.types.GPUTexture((w, h), format=fmt, data=buf), data.nbytes


class GPUTetraQuad:
    """The textures and the cover of one TetraQuad (module doc).

    Attributes: ``prepared`` (the CPU side), ``n_tets`` (all), ``n_drawn`` (uploaded),
    ``n_vertices`` (uploaded), ``nbytes`` (GPU memory held), ``bytes_per_tet`` (over
    all tets), ``uploaded_ids``, ``frame`` and ``bounds`` (of the prepared data).
    """

    def __init__(self, prepared: PreparedTetraQuad) -> None:
        import gpu  # noqa: F401  (raises in background mode before ensure_gpu)

        self.prepared = prepared
        self.positions = self.quadrics = self.tets = self.bernstein = self.lambda_map = self.cover = None
        self.gradient_nodes = self.tet_edges = None
        self._edges = None
        self.nbytes = 0
        if prepared.n_drawn == 0:
            return
        self.positions, b0 = data_texture(prepared.positions)
        self.quadrics, b1 = data_texture(prepared.quadrics)
        self.tets, b2 = data_texture(prepared.tet_texels)
        self.bernstein, b3 = data_texture(prepared.bernstein)
        self.lambda_map, b4 = data_texture(prepared.lambda_map)
        self.gradient_nodes, b5 = data_texture(prepared.gradient_nodes)
        self.tet_edges, b6 = data_texture(prepared.tet_edges)
        cover_v, cover_f = prepared.cover
        self.cover = cover_batch(cover_v, cover_f)
        self.nbytes = b0 + b1 + b2 + b3 + b4 + b5 + b6 + 16 * len(cover_v) + 12 * len(cover_f)

    n_tets = property(lambda self: self.prepared.n_tets)
    n_drawn = property(lambda self: self.prepared.n_drawn if self.positions is not None else 0)
    n_vertices = property(lambda self: self.prepared.n_vertices)
    uploaded_ids = property(lambda self: self.prepared.uploaded_ids)
    frame = property(lambda self: self.prepared.frame)
    bounds = property(lambda self: self.prepared.bounds)
    cull_ok = property(lambda self: self.prepared.cull_ok)

    def culling_sound_from(self, near_corners: NDArray[np.float64] | None) -> bool:
        """Whether the back-facing culling is sound for rays starting on the near-plane
        polygon ``near_corners`` (K, 3), local frame (None: the near plane misses the
        box): shaders/culling.BackfaceCulling.sound_from."""
        culling = self.prepared.culling
        return culling is not None and culling.sound_from(near_corners)

    @property
    def bytes_per_tet(self) -> float:
        return self.nbytes / max(self.n_tets, 1)

    def edge_batch(self, shader):
        """LINES batch of the unique edges of the drawn tetrahedra (built once)."""
        if self._edges is None and self.n_drawn:
            from gpu_extras.batch import batch_for_shader

            verts, pairs = self.prepared.edges()
            self._edges = batch_for_shader(shader, "LINES", {"pos": verts}, indices=pairs)
            self.nbytes += int(verts.nbytes + pairs.nbytes)
        return self._edges

    def free(self) -> None:
        """Drop the GPU resources (Blender frees them with the Python objects)."""
        self.positions = self.quadrics = self.tets = self.bernstein = self.lambda_map = self.cover = None
        self.gradient_nodes = self.tet_edges = None
        self._edges = None
        self.nbytes = 0


def upload(tq, cull: bool = True) -> GPUTetraQuad:
    """Prepare and upload a TetraQuad; needs a GPU context (ensure_gpu in background).
    ``cull=False`` uploads every tet, also those that cannot hold the surface."""
    return GPUTetraQuad(prepare(tq, cull=cull))
