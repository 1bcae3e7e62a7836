"""The budgets of a build: how many tetrahedra and how much memory it may use, and the
estimates checked against them before anything large is allocated.

A build refuses (one-line BuildError naming the budget) when its estimate exceeds
``max_tets`` or the memory budget (``max_memory`` GiB; 0 = half of this machine's
memory, :func:`machine_memory`).  The estimates, all in the normalised frame of the
build (bounding-box diagonal 1, edge length h = resolution):

* band tetrahedra ≈ TETS_PER_AREA · A / h², A the surface area (the band is a shell of
  about constant thickness in h around the surface, so its tets grow as A / h²), plus
  the tets of the band's closure beyond that shell, ≈ (V_closure − V_shell) / (TET_VOLUME · h³)
  once the closure's voxel grid is known (``core.tetrahedralize``);
* memory ≈ BASE_BYTES + BYTES_PER_THREAD · threads + BYTES_PER_SAMPLE · S +
  BYTES_PER_TET · T + the voxel grid,
  coefficients measured on this pipeline (``bench/memory.py`` prints the estimate
  beside the measured peak of the command line's builds, so a change that makes the
  pipeline hungrier shows there).
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass

from .errors import BuildError

GIB = 1024**3
#: Band tetrahedra per unit of normalised area per h² (measured 31–38 on spheres and the
#: shared meshes at the default band).
TETS_PER_AREA = 36.0
#: Mean tetrahedron volume of the refined band ÷ h³ (a regular tet of edge h has 0.118).
TET_VOLUME = 0.08
#: Peak bytes of a build per surface sample (sampling, locating, the fit's sample rows),
#: per band tetrahedron (band meshing, the fit's normal equations and solve), per voxel
#: of the closure grid (distance transforms), and the fixed part.
BYTES_PER_SAMPLE = 4000.0
BYTES_PER_TET = 1500.0
BYTES_PER_VOXEL = 48.0
BASE_BYTES = 64.0 * 1024**2
#: Bytes per thread of the numerical core (core.threads.worker_count): the fit's assembly
#: forms a chunk of Gram products per thread (core.fit.GRAM_CHUNK_BYTES of them in double
#: precision, held with their sums in single) and holds two finished chunks per thread.
BYTES_PER_THREAD = 48.0 * 1024**2
#: Extra bytes per point of a cloud whose normals are estimated (k-NN, PCA, spanning tree).
BYTES_PER_NORMAL = 1500.0
#: Bytes per child tetrahedron while the band is refined (vertices, tets, edge keys).
BYTES_PER_CHILD = 400.0


def machine_memory() -> int:
    """Physical memory of this machine in bytes (the container's limit when lower)."""
    total = 0
    try:
        total = int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        if sys.platform == "win32":
            total = _windows_memory()
    limit = _cgroup_limit()
    if limit and (total == 0 or limit < total):
        total = limit
    return total if total > 0 else 8 * GIB


def _windows_memory() -> int:
    import ctypes

    class Status(ctypes.Structure):
        _fields_ = [("length", ctypes.c_ulong), ("load", ctypes.c_ulong), ("total", ctypes.c_ulonglong),
                    ("available", ctypes.c_ulonglong), ("page_total", ctypes.c_ulonglong),
                    ("page_available", ctypes.c_ulonglong), ("virtual_total", ctypes.c_ulonglong),
                    ("virtual_available", ctypes.c_ulonglong), ("extended", ctypes.c_ulonglong)]

    status = Status()
    status.length = ctypes.sizeof(Status)
    if ctypes.windll.kernel32.GlobalMemoryStatusEx(ctypes.byref(status)):  # type: ignore[attr-defined]
        return int(status.total)
    return 0


def _cgroup_limit() -> int:
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path) as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < (1 << 60):
            return int(text)
    return 0


def memory_budget(max_memory_gib: float) -> int:
    """The memory budget in bytes: ``max_memory_gib`` GiB, or half of the machine's
    memory when it is 0."""
    if max_memory_gib and max_memory_gib > 0:
        return int(max_memory_gib * GIB)
    return machine_memory() // 2


def format_count(n: float) -> str:
    """1.2M, 340k, 512 — and 3.0e+21 for counts beyond reason."""
    if not math.isfinite(n) or n >= 1e15:
        return f"{n:.1e}" if math.isfinite(n) else "infinitely many"
    if n >= 1e6:
        return f"{n / 1e6:.1f}M"
    if n >= 1e4:
        return f"{n / 1e3:.0f}k"
    return str(int(n))


def format_bytes(n: float) -> str:
    if not math.isfinite(n) or n >= 1024**6:
        return f"{n:.1e} bytes" if math.isfinite(n) else "unbounded memory"
    if n >= GIB:
        return f"{n / GIB:.1f} GiB"
    return f"{n / 1024**2:.0f} MiB"


def band_tets_from_area(area: float, resolution: float) -> float:
    """Band tetrahedra of a surface of normalised ``area`` at edge length ``resolution``
    (inf where h² underflows)."""
    h2 = float(resolution) * float(resolution)
    return TETS_PER_AREA * float(area) / h2 if h2 > 0.0 else math.inf


def shell_volume(area: float, resolution: float) -> float:
    """Volume of the band tetrahedra that :func:`band_tets_from_area` counts."""
    return TETS_PER_AREA * TET_VOLUME * float(resolution) * float(area)


def closure_tets(volume: float, resolution: float) -> float:
    """Tetrahedra filling a normalised ``volume`` at edge length ``resolution``."""
    h3 = float(resolution) * float(resolution) * float(resolution)
    return float(volume) / (TET_VOLUME * h3) if h3 > 0.0 else math.inf


def build_bytes(samples: float, tets: float, voxels: float = 0.0, estimated_normals: bool = False) -> float:
    """Peak bytes of a build with ``samples`` samples and ``tets`` band tetrahedra, on
    this machine's thread count."""
    from .threads import worker_count

    per_sample = BYTES_PER_SAMPLE + (BYTES_PER_NORMAL if estimated_normals else 0.0)
    return (BASE_BYTES + BYTES_PER_THREAD * worker_count() + per_sample * float(samples) + BYTES_PER_TET * float(tets)
            + BYTES_PER_VOXEL * float(voxels))


@dataclass(frozen=True)
class Budget:
    """What a build may use: ``max_tets`` tetrahedra and ``max_bytes`` of memory
    (``automatic_memory``: the bytes are half of the machine's, for the message)."""

    max_tets: int
    max_bytes: int
    automatic_memory: bool = True

    @classmethod
    def of(cls, max_tets: int, max_memory_gib: float = 0.0) -> "Budget":
        return cls(int(max_tets), memory_budget(max_memory_gib), not (max_memory_gib and max_memory_gib > 0))

    def check_tets(self, tets: float, what: str = "the band tetrahedralization") -> None:
        if not math.isfinite(tets):
            raise BuildError(
                f"{what} would need more tets than can be counted, more than the budget of {self.max_tets:,} "
                "(max tets); raise the resolution value"
            )
        if not (tets <= self.max_tets):
            raise BuildError(
                f"{what} would need about {format_count(tets)} tets, more than the budget of {self.max_tets:,} "
                "(max tets); raise the resolution value or the budget"
            )

    def check_memory(self, needed: float, what: str = "the build") -> None:
        if not (needed <= self.max_bytes):
            origin = "half of this machine's memory" if self.automatic_memory else "max memory"
            raise BuildError(
                f"{what} would need about {format_bytes(needed)} of memory, more than the memory budget of "
                f"{format_bytes(self.max_bytes)} ({origin}); lower the samples, raise the resolution value or the budget (max memory)"
            )

    def check(self, samples: float, tets: float, voxels: float = 0.0, estimated_normals: bool = False,
              what: str = "the band tetrahedralization") -> None:
        """Tets first (the budget users set most), then the memory of the whole build."""
        self.check_tets(tets, what)
        self.check_memory(build_bytes(samples, tets, voxels, estimated_normals))
