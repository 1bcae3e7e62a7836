"""``Object.tetraquad_display``: how the viewport ray caster draws a TetraQuad: shading
of the hit point, normal = the smooth gradient (continuous across tet faces), the exact
∇C or the thesis's blended-quadric normal 2·Q(p)[0:3,:]·p̂ (core/normals.py), root
finding = bisection then Newton on the chord cubic.  Names and defaults are those of
shaders.settings.DisplaySettings."""


import bpy
from bpy.props import BoolProperty, EnumProperty, FloatVectorProperty, IntProperty

from ..shaders.settings import NORMAL_MODE_NUMBERS, NORMAL_MODES, DisplaySettings
from ._redraw import tag_view3d_redraw

#: the one set of display defaults (shaders/settings.py)
_DEFAULT = DisplaySettings()
#: name and tooltip of each normal mode (the item numbers are what a .blend stores)
_NORMAL_ITEMS = {
    "SMOOTH": ("Smooth Gradient", "Gradient of the field C averaged at the tet corners and edge midpoints and "
               "interpolated quadratically: continuous across tet faces (no seams) and close to the exact gradient"),
    "GRADIENT": ("Exact Gradient", "Exact gradient of the field C: exact inside each tet, but C is only continuous "
                 "across tet faces, so the shading may show faint seams there"),
    "BLENDED": ("Blended Quadrics", "Gradient of the barycentrically blended vertex quadric, as in the original "
                "method: continuous across tet faces, but further from the surface's normal where the vertex "
                "quadrics disagree"),
}


def _color(name: str, description: str, default):
    return FloatVectorProperty(name=name, description=description, subtype="COLOR_GAMMA", size=4, min=0.0, max=1.0,
                               default=default, update=tag_view3d_redraw)


def _steps(name: str, description: str, default: int, low: int, high: int):
    return IntProperty(name=name, description=description, default=default, min=low, max=high,
                       update=tag_view3d_redraw)


class TETRAQUAD_PG_display(bpy.types.PropertyGroup):
    color: _color("Color", "Surface colour of the TetraQuad zero set", _DEFAULT.color)
    shading: EnumProperty(name="Shading", description="How the ray-cast surface is shaded", items=(
        ("PHONG", "Phong", "Phong shading with the surface normal"),
        ("NORMAL", "Normal", "Show the surface normal as colour"),
        ("FIELD", "Field", "Colour by the field along the ray (debugging)"),
    ), default=_DEFAULT.shading, update=tag_view3d_redraw)
    normal_mode: EnumProperty(name="Normal", description="Which normal the shading uses", items=tuple(
        (mode, *_NORMAL_ITEMS[mode], NORMAL_MODE_NUMBERS[mode]) for mode in NORMAL_MODES
    ), default=_DEFAULT.normal_mode, update=tag_view3d_redraw)
    show_wireframe: BoolProperty(name="Wireframe", description="Draw the tetrahedra edges over the surface",
                                 default=_DEFAULT.show_wireframe, update=tag_view3d_redraw)
    wire_color: _color("Wire Color", "Colour of the tetrahedra edges", _DEFAULT.wire_color)
    newton_iterations: _steps("Newton Steps", "Newton iterations refining the root of the chord cubic",
                              _DEFAULT.newton_iterations, 0, 16)
    bisection_iterations: _steps("Bisection Steps", "Bisection steps bracketing the first sign change along the ray",
                                 _DEFAULT.bisection_iterations, 1, 32)


CLASSES = (TETRAQUAD_PG_display,)
