"""``Object.tetraquad_build``: parameters of the reconstruction (core.build): band
resolution, surface samples, local or global least squares with value, gradient and
smoothness weights, adaptive refinement steps, the tetrahedron and the memory budgets."""


import bpy
from bpy.props import EnumProperty, FloatProperty, IntProperty

from ..core.params import BuildParams

#: The core's defaults are the one source of the build defaults (batch.py uses them too).
_CORE = BuildParams().as_dict()

METHOD_ITEMS = (
    ("LOCAL", "Local", "Fast per-vertex least-squares fits over each vertex's star"),
    ("GLOBAL", "Global", "One sparse least-squares fit of the blended field to all samples"),
)

#: the build parameters, their defaults, and (for ints/floats) their ranges; shared by
#: the object settings and the add-on preferences so the two cannot drift apart.
BUILD_FIELDS = {
    "resolution": dict(
        kind="FLOAT", name="Resolution", default=_CORE["resolution"], min=0.002, max=0.5, precision=3,
        description="Tetrahedron edge length relative to the bounding-box diagonal",
    ),
    "samples": dict(
        kind="INT", name="Samples", default=_CORE["samples"], min=1_000, max=10_000_000,
        description="Number of surface samples the fit uses",
    ),
    "method": dict(
        kind="ENUM", name="Method", default=_CORE["method"].upper(), items=METHOD_ITEMS,
        description="Least-squares fit of the quadrics",
    ),
    "seed": dict(
        kind="INT", name="Seed", default=_CORE["seed"], min=0, max=2**31 - 1,
        description="Random seed of the surface sampling",
    ),
    "value_weight": dict(
        kind="FLOAT", name="Value Weight", default=_CORE["value_weight"], min=0.0, max=1000.0,
        description="Weight of the C = 0 rows at the samples",
    ),
    "gradient_weight": dict(
        kind="FLOAT", name="Gradient Weight", default=_CORE["gradient_weight"], min=0.0, max=1000.0,
        description="Weight of the gradient = normal rows at the samples",
    ),
    "smoothness_weight": dict(
        kind="FLOAT", name="Smoothness Weight", default=_CORE["smoothness_weight"], min=0.0, max=1000.0,
        description="Weight of the smoothness rows between neighbouring quadrics",
    ),
    "refinement_steps": dict(
        kind="INT", name="Refinement Steps", default=_CORE["refinement_steps"], min=0, max=10,
        description="Adaptive refinement passes that split tetrahedra where the residual stays high",
    ),
    "max_tets": dict(
        kind="INT", name="Max Tets", default=_CORE["max_tets"], min=1_000, max=100_000_000,
        description="Tetrahedron budget: the build stops with an error rather than exceed it",
    ),
    "max_memory": dict(
        kind="FLOAT", name="Max Memory (GiB)", default=_CORE["max_memory"], min=0.0, max=1_000_000.0, precision=1,
        description="Memory budget of the build in GiB, checked before anything large is allocated "
        "(0: half of this machine's memory)",
    ),
}


def make_property(field: str):
    """The bpy property for one entry of BUILD_FIELDS."""
    spec = dict(BUILD_FIELDS[field])
    kind = spec.pop("kind")
    if kind == "FLOAT":
        return FloatProperty(**spec)
    if kind == "INT":
        return IntProperty(**spec)
    return EnumProperty(**spec)


class TETRAQUAD_PG_build(bpy.types.PropertyGroup):
    __annotations__ = {field: make_property(field) for field in BUILD_FIELDS}

    def as_dict(self) -> dict:
        """The parameters as plain Python values (keys of BUILD_FIELDS)."""
        return {field: getattr(self, field) for field in BUILD_FIELDS}

CLASSES = (TETRAQUAD_PG_build,)
