"""The per-view state of the draw: what one view (a 3D viewport region, a screenshot)
keeps for each TetraQuad instance it draws, so views never rewrite each other's.

:class:`TetView` holds one instance's draw order (the ``order`` texture: upload ids
front to back along the view's direction bucket, then the tets facing away from its eye
moved behind the others), the list of tets that may cross its near plane, and the
uniform buffer of its latest draw (kept alive until the GPU has used it).  Each part is
recomputed and re-uploaded only when the view's direction bucket, eye or matrix
changes.  :class:`ViewState` holds the TetViews of one view: the k-th instance of the
same upload in a frame gets the k-th TetView (linked duplicates seen from one view have
different eyes in object space).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .gpu_data import GPUTetraQuad, data_texture


class TetView:
    """One view's state of one drawn instance of ``data`` (module doc)."""

    def __init__(self, data: GPUTetraQuad) -> None:
        self.data = data
        self._bucket: tuple[int, int, int] | None = None
        self._sorted = np.arange(data.n_drawn)
        self._eye_key = None
        self._near_key: bytes | None = None
        self.order = None  # R32F texture of upload ids, the draw order
        self.nbytes = 0
        self.uploads = 0  # how many times the order texture was uploaded
        self.n_front = data.n_drawn
        self.near_ids = np.zeros(0, dtype=np.int64)
        self.near_order = None
        self.ubo = None
        self._upload_order(self._sorted)

    @property
    def n_near(self) -> int:
        return int(len(self.near_ids))

    @property
    def tet_ids(self) -> NDArray[np.int64]:
        """Original index of each drawn tet, in the current draw order."""
        return self.data.uploaded_ids[self._order]

    def _upload_order(self, order: NDArray[np.int64]) -> None:
        self._order = order
        self.order, self.nbytes = data_texture(order.astype(np.float32))
        self.uploads += 1

    def sort(self, forward: NDArray[np.float64]) -> None:
        """Front to back along ``forward`` (object-space viewing direction), re-sorted
        only when it moves to another of the 26 direction buckets."""
        bucket = self.data.prepared.bucket(forward)
        if bucket == self._bucket:
            return
        self._bucket = bucket
        self._sorted = self.data.prepared.front_to_back(bucket)
        self._eye_key = None
        self._upload_order(self._sorted)
        self.n_front = self.data.n_drawn

    def cull(self, eye: NDArray[np.float64] | None) -> int:
        """Move the tets facing away from ``eye`` (object space (x, y, z, 1), or the ray
        direction (d, 0); shaders/culling.FacingAway) behind the others, keeping the
        front-to-back order, and return how many come first (``n_front``): the root
        pass draws only those.  ``None``: no culling."""
        key = None if eye is None else (self._bucket, tuple(np.round(np.asarray(eye, dtype=np.float64), 9)))
        if key == self._eye_key:
            return self.n_front
        if eye is None:
            order, n_front = self._sorted, self.data.n_drawn
        else:
            away = self.data.prepared.culling.facing(eye)[self._sorted]
            order = np.concatenate([self._sorted[~away], self._sorted[away]])
            n_front = int((~away).sum())
        self._upload_order(order)
        self._eye_key = key
        self.n_front = n_front
        return n_front

    def near(self, mvp: NDArray[np.float64]) -> int:
        """Upload, as ``near_order`` (R32F, upload ids), the drawn tets that may cross
        the near plane for the local-frame ``mvp`` (PreparedTetraQuad.near_tets); returns
        their number."""
        key = np.asarray(mvp, dtype=np.float64).tobytes()
        if key != self._near_key:
            self.near_ids = self.data.prepared.near_tets(mvp)
            self.near_order = data_texture(self.near_ids.astype(np.float32))[0] if len(self.near_ids) else None
            self._near_key = key
        return self.n_near


class ViewState:
    """The :class:`TetView` of every TetraQuad instance one view draws (module doc)."""

    def __init__(self) -> None:
        self._views: dict[tuple[int, int], TetView] = {}
        self._seen: dict[int, int] = {}

    def begin_frame(self) -> None:
        """Start counting instances anew (called by draw() once per frame)."""
        self._seen.clear()

    def of(self, data: GPUTetraQuad, instance: int | None = None) -> TetView:
        """The TetView of ``data``'s next instance in this frame (or of instance
        ``instance``); one is made for an upload not drawn before."""
        if instance is None:
            instance = self._seen.get(id(data), 0)
            self._seen[id(data)] = instance + 1
        key = (id(data), instance)
        view = self._views.get(key)
        if view is None or view.data is not data:
            view = self._views[key] = TetView(data)
        return view

    def forget(self, keep=None) -> None:
        """Drop the TetViews of uploads not in ``keep`` (all when None)."""
        ids = set() if keep is None else {id(d) for d in keep}
        for key in [k for k, v in self._views.items() if id(v.data) not in ids]:
            del self._views[key]

    def nbytes_of(self, data: GPUTetraQuad) -> int:
        """GPU bytes this view holds for ``data`` (its draw orders)."""
        return sum(v.nbytes for v in self._views.values() if v.data is data)

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in self._views.values())
