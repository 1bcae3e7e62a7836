"""``Object.tetraquad_display``: how the viewport ray caster draws a TetraQuad (drawing
issue: shading of the hit point, normal = exact ∇C or the seed's blended-quadric
normal Q(p)[0:3,:]·p̂, root finding = bisection then Newton on the chord cubic)."""


import bpy
from bpy.props import BoolProperty, EnumProperty, FloatVectorProperty, IntProperty

from ..shaders.settings import DisplaySettings
from ._redraw import tag_view3d_redraw

#: the one set of display defaults (shaders/settings.py)
_DEFAULT = DisplaySettings()


class TETRAQUAD_PG_display(bpy.types.PropertyGroup):
    color: FloatVectorProperty(
        name="Color",
        description="Surface colour of the TetraQuad zero set",
        subtype="COLOR_GAMMA",
        size=4,
        min=0.0,
        max=1.0,
        default=_DEFAULT.color,
        update=tag_view3d_redraw,
    )
    shading: EnumProperty(
        name="Shading",
        description="How the ray-cast surface is shaded",
        items=(
            ("PHONG", "Phong", "Phong shading with the surface normal"),
            ("NORMAL", "Normal", "Show the surface normal as colour"),
            ("FIELD", "Field", "Colour by the field along the ray (debugging)"),
        ),
        default=_DEFAULT.shading,
        update=tag_view3d_redraw,
    )
    normal_mode: EnumProperty(
        name="Normal",
        description="Which normal the shading uses",
        items=(
            ("GRADIENT", "Exact Gradient", "Exact gradient of the field C: exact inside each tet, but C is only continuous across tet faces, so the shading may show faint seams there"),
            ("BLENDED", "Blended Quadrics", "Gradient of the barycentrically blended quadric, as in the original method"),
        ),
        default=_DEFAULT.normal_mode,
        update=tag_view3d_redraw,
    )
    show_wireframe: BoolProperty(
        name="Wireframe",
        description="Draw the tetrahedra edges over the surface",
        default=_DEFAULT.show_wireframe,
        update=tag_view3d_redraw,
    )
    wire_color: FloatVectorProperty(
        name="Wire Color",
        description="Colour of the tetrahedra edges",
        subtype="COLOR_GAMMA",
        size=4,
        min=0.0,
        max=1.0,
        default=_DEFAULT.wire_color,
        update=tag_view3d_redraw,
    )
    newton_iterations: IntProperty(
        name="Newton Steps",
        description="Newton iterations refining the root of the chord cubic",
        default=_DEFAULT.newton_iterations,
        min=0,
        max=16,
        update=tag_view3d_redraw,
    )
    bisection_iterations: IntProperty(
        name="Bisection Steps",
        description="Bisection steps bracketing the first sign change along the ray",
        default=_DEFAULT.bisection_iterations,
        min=1,
        max=32,
        update=tag_view3d_redraw,
    )


CLASSES = (TETRAQUAD_PG_display,)
