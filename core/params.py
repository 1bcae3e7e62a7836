"""The parameters of a build, and their one set of defaults.

:class:`BuildParams` is composed of the parameter sets of the three stages —
:class:`SamplingParams` (core.sampling), :class:`BandParams` (core.tetrahedralize) and
:class:`FitParams` (core.fit) — and has no defaults of its own.  Each parameter has one
flat name, owned by one set; the command line, the Blender settings, the job file of the
build's child process and the TetraQuad's metadata speak those names.  This module only
needs numpy, so the Blender layer can read the defaults without importing the numerics.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from .errors import BuildError

#: Fewest samples (distinct points) a build accepts.
MIN_SAMPLES = 16
#: Most samples a build accepts (the memory budget usually binds first).
MAX_SAMPLES = 10_000_000


def _check_types(params: Any, integers: tuple[str, ...], numbers: tuple[str, ...]) -> None:
    """BuildError naming a parameter of the wrong type (a string or None from a job file
    or a script, a bool where a count belongs)."""
    for name in integers:
        value = getattr(params, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise BuildError(f"{name} must be an integer, got {value!r}")
    for name in numbers:
        value = getattr(params, name)
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise BuildError(f"{name} must be a number, got {value!r}")


@dataclass(frozen=True)
class SamplingParams:
    """How a build gets its samples.

    samples:           area-uniform surface samples drawn from a mesh (point clouds use
                       their own points).
    seed:              seed of that sampling (the same seed gives the same samples).
    normal_neighbours: k of the PCA normal estimate of point clouds without normals.
    """

    samples: int = 100_000
    seed: int = 0
    normal_neighbours: int = 16

    def validate(self) -> None:
        """Raise BuildError (one line) on a value out of range."""
        _check_types(self, ("samples", "seed", "normal_neighbours"), ())
        if not MIN_SAMPLES <= int(self.samples) <= MAX_SAMPLES:
            raise BuildError(f"samples must be between {MIN_SAMPLES} and {MAX_SAMPLES:,}, got {self.samples}")
        if not 0 <= int(self.seed) < 2**63:
            raise BuildError(f"seed must be between 0 and 2**63 - 1, got {self.seed}")
        if int(self.normal_neighbours) < 3:
            raise BuildError(f"normal_neighbours must be at least 3, got {self.normal_neighbours}")


@dataclass(frozen=True)
class BandParams:
    """The band of tetrahedra around the samples.

    resolution: tetrahedron edge length ÷ bounding-box diagonal.
    band:       keep tets whose centroid ball comes within band × resolution of a sample.
    close:      radius (÷ diagonal) of the largest hole in the samples the band still spans.
    max_tets:   tetrahedron budget: BuildError (naming it) rather than exceed it.
    max_memory: memory budget of the whole build in GiB (0: half of this machine's
                memory): BuildError (naming it), before allocating, rather than exceed it.
    """

    resolution: float = 0.017
    band: float = 0.7
    close: float = 0.05
    max_tets: int = 2_000_000
    max_memory: float = 0.0

    def validate(self) -> None:
        """Raise BuildError (one line) on a value out of range."""
        _check_types(self, ("max_tets",), ("resolution", "band", "close", "max_memory"))
        if not (np.isfinite(self.resolution) and 0.0 < self.resolution <= 0.5):
            raise BuildError(f"resolution must be in (0, 0.5] (edge length ÷ bounding-box diagonal), got {self.resolution}")
        if not (np.isfinite(self.band) and self.band > 0):
            raise BuildError(f"band must be positive, got {self.band}")
        if not (np.isfinite(self.close) and self.close >= 0):
            raise BuildError(f"close must be a finite number ≥ 0, got {self.close}")
        if int(self.max_tets) < 1:
            raise BuildError(f"max_tets must be positive, got {self.max_tets}")
        if not (np.isfinite(self.max_memory) and self.max_memory >= 0):
            raise BuildError(f"max_memory must be a size in GiB (0: half of this machine's memory), got {self.max_memory}")


@dataclass(frozen=True)
class FitParams:
    """Weights and switches of the quadric fit (all weights are dimensionless).

    method:             'local' (per-vertex fits) or 'global' (sparse fit of the blended field).
    value_weight:       weight of the rows C(p_s)/h = 0.
    gradient_weight:    weight of the rows ∇C(p_s) = n_s.
    gradient_fraction:  share of the samples that get gradient rows in the global fit (every
                        k-th sample, weighted up by k; fewer rows, faster products).
    smoothness_weight:  weight of the per-edge rows making neighbouring quadrics agree
                        (value, gradient, Hessian at the edge midpoint); global fit only.
    continuity_weight:  weight of the per-edge value and gradient rows alone (no
                        Hessian): neighbouring quadrics agree where they meet, so ∇C does
                        not jump across tet faces (a kink where the surface passes near a
                        vertex); global fit only.
    distance_weight:    weight of the rows C(v_i) = signed distance to the nearest tangent
                        planes, for vertices ≥ ``far_distance`` edge lengths from the data
                        (ramped quadratically below that); 0 turns them off.
    far_distance:       distance (in local edge lengths) from which a vertex counts as far.
    ridge:              weight pulling each quadric towards its tangent-plane prior; keeps
                        vertices with few samples determined.
    distance_neighbours: nearest samples averaged for the distance estimate.
    crease_angle:       angle (degrees) a tet's sample normals must span for the tet to
                        count as crossed by a sharp crease (core.tetrahedralize.crease_spread).
                        A crease of dihedral angle θ rounded over keeps its normals within
                        θ/2 of one face or the other: at 60° that is 30°, the angle below
                        which a surface reads as smooth (Blender's own Auto Smooth
                        default), so shallower creases are left to the fit.
    crease_levels:      times the tets a sharp crease crosses are bisected before the fit,
                        each time judged anew (0 = none): the cubic rounds a crease over
                        about one tet, so finer tets along it keep it sharper.
    crease_budget:      most vertices that refinement adds, as a share of the band's (the
                        sharpest creases first).
    refinement_steps:   rounds of adaptive refinement after the fit (0 = none).
    refine_fraction:    at most this share of the tets (the worst) is split per round.
    refine_threshold:   tets whose residual (rms |C|/h + rms normal error) is below this are
                        never split.
    max_iterations:     most conjugate-gradient iterations of the global fit (a cap the
                        fit should not reach).
    tolerance:          relative residual |r| / |Aᵀb| of the normal equations at which
                        conjugate gradients stop: at 3e-4 the field at the samples is
                        within 1e-5 of the diagonal of the converged one and the zero
                        set's Chamfer distance within 0.1 % of it (measured on the shared
                        meshes); the iterations after it change nothing one can see.
    noise_tolerance:    noise of the samples (÷ the tetrahedron edge h) up to which the
                        value rows count as exact.  With ρ = σ / (noise_tolerance · h), σ
                        the noise measured in the data, the gradient weight is multiplied
                        by 1 + ρ² (a value row's residual has variance ∝ 1 + ρ², so it
                        counts that much less against the normals) and the smoothness
                        weight gets ``noise_smoothing`` · ρ² added: noisy samples are
                        averaged, not interpolated.
    noise_smoothing:    smoothness weight per unit of ρ² (see ``noise_tolerance``).
    repair_rounds:      rounds of regularising the field where its zero set has pieces
                        no group of samples supports (core.support; global fit only;
                        0 = none).
    repair_weight:      weight of the smoothness rows the first round adds on the edges
                        around the tets such pieces cross (each later round that still
                        finds them adds them again, core.fit.REPAIR_GROWTH times heavier).
    """

    method: str = "global"
    value_weight: float = 1.0
    gradient_weight: float = 0.003
    gradient_fraction: float = 1.0
    smoothness_weight: float = 0.0
    continuity_weight: float = 3e-4
    distance_weight: float = 0.1
    far_distance: float = 1.5
    ridge: float = 1e-3
    distance_neighbours: int = 4
    crease_angle: float = 60.0
    crease_levels: int = 3
    crease_budget: float = 0.1
    refinement_steps: int = 0
    refine_fraction: float = 0.02
    refine_threshold: float = 0.3
    max_iterations: int = 400
    tolerance: float = 3e-4
    noise_tolerance: float = 0.012
    noise_smoothing: float = 0.001
    repair_rounds: int = 3
    repair_weight: float = 0.1

    def validate(self) -> None:
        if self.method not in ("local", "global"):
            raise BuildError(f"fit method must be 'local' or 'global', got {self.method!r}")
        for name in ("value_weight", "gradient_weight", "smoothness_weight", "continuity_weight", "distance_weight", "ridge",
                     "noise_smoothing", "repair_weight"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise BuildError(f"{name} must be a finite number ≥ 0, got {v!r}")
        if self.value_weight + self.gradient_weight <= 0:
            raise BuildError("value_weight and gradient_weight cannot both be 0")
        if not 0 < self.gradient_fraction <= 1:
            raise BuildError(f"gradient_fraction must be in (0, 1], got {self.gradient_fraction!r}")
        if not 0 < self.refine_fraction <= 1:
            raise BuildError(f"refine_fraction must be in (0, 1], got {self.refine_fraction!r}")
        if not (np.isfinite(self.noise_tolerance) and self.noise_tolerance > 0):
            raise BuildError(f"noise_tolerance must be a positive number, got {self.noise_tolerance!r}")
        if self.repair_rounds < 0:
            raise BuildError(f"repair_rounds must be ≥ 0, got {self.repair_rounds!r}")
        if self.refinement_steps < 0:
            raise BuildError(f"refinement_steps must be ≥ 0, got {self.refinement_steps!r}")
        _check_types(self, ("crease_levels",), ("crease_angle", "crease_budget"))
        if not (np.isfinite(self.crease_angle) and 0 < self.crease_angle <= 180):
            raise BuildError(f"crease_angle must be in (0, 180] degrees, got {self.crease_angle!r}")
        if self.crease_levels < 0:
            raise BuildError(f"crease_levels must be ≥ 0, got {self.crease_levels!r}")
        if not (np.isfinite(self.crease_budget) and self.crease_budget >= 0):
            raise BuildError(f"crease_budget must be a finite number ≥ 0, got {self.crease_budget!r}")


@dataclass(frozen=True)
class BuildParams:
    """Parameters of a build: ``sampling`` (samples, seed, normal_neighbours), ``tets``
    (the band: resolution, band, close, max_tets) and ``fit`` (method, weights,
    refinement, solver).  Each parameter has one name, owned by one of the three sets;
    :meth:`from_dict` and :meth:`as_dict` speak those flat names (the command line, the
    Blender settings, the job file and the TetraQuad's metadata use them)."""

    sampling: SamplingParams = field(default_factory=SamplingParams)
    tets: BandParams = field(default_factory=BandParams)
    fit: FitParams = field(default_factory=FitParams)

    def validate(self) -> None:
        """Raise BuildError (one line) on a parameter out of range."""
        self.sampling.validate()
        self.tets.validate()
        self.fit.validate()

    def budget(self):
        """The tetrahedron and memory budget of these parameters (core.budget.Budget)."""
        from .budget import Budget

        return Budget.of(int(self.tets.max_tets), float(self.tets.max_memory))

    def as_dict(self) -> dict[str, Any]:
        """Every parameter by its flat name."""
        return {**asdict(self.sampling), **asdict(self.tets), **asdict(self.fit)}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "BuildParams":
        """The defaults with ``values`` (flat names) replaced; unknown names raise
        BuildError naming them."""
        return cls().replace(**values)

    def replace(self, **values: Any) -> "BuildParams":
        """A copy with the parameters named (flat names) replaced."""
        unknown = sorted(set(values) - set(_OWNER))
        if unknown:
            raise BuildError(f"unknown build parameters: {', '.join(unknown)}")
        parts = {}
        for part in ("sampling", "tets", "fit"):
            mine = {k: v for k, v in values.items() if _OWNER[k] == part}
            parts[part] = replace(getattr(self, part), **mine) if mine else getattr(self, part)
        return BuildParams(**parts)


#: flat parameter name → the set that owns it
_OWNER = {f.name: part for part, cls in (("sampling", SamplingParams), ("tets", BandParams), ("fit", FitParams))
          for f in fields(cls)}
assert len(_OWNER) == sum(len(fields(c)) for c in (SamplingParams, BandParams, FitParams)), "a parameter name is owned twice"
