"""``Object.tetraquad_surface``: how the sidebar's Convert to Mesh and Export make the
surface mesh of a TetraQuad (core.extract: marching level, then adaptive refinement;
optional crop to the fit's samples)."""

import bpy
from bpy.props import BoolProperty, IntProperty

from ..core.extract import DEFAULT_SUBDIVISIONS


class TETRAQUAD_PG_surface(bpy.types.PropertyGroup):
    mesh_subdivisions: IntProperty(
        name="Subdivisions",
        description="Marching-tetrahedra level of each tetrahedron for Convert to Mesh and Export; the triangles are then refined where the surface curves",
        default=DEFAULT_SUBDIVISIONS,
        min=1,
        max=6,
    )
    mesh_crop: BoolProperty(
        name="Crop",
        description="Convert to Mesh and Export drop the parts of the surface the fit's samples do not support: far from every sample or beyond their edge (open scans keep their holes)",
        default=False,
    )


CLASSES = (TETRAQUAD_PG_surface,)
