"""How one TetraQuad is drawn: the display settings, their names and defaults.

:class:`DisplaySettings` is the one list of the settings and of their defaults: the
object's ``tetraquad_display`` properties (properties/display.py) are declared from it,
the sidebar shows them in its order (ui/panel.py), and the draw reads an object's
values back through :meth:`DisplaySettings.from_object`.  Nothing here needs ``gpu``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

#: ``shading``: Phong with a headlight, the normal as colour, |∇C| as a heat map.
SHADINGS = ("PHONG", "NORMAL", "FIELD")
#: ``normal_mode`` (core/normals.py): ∇C recovered continuously across tet faces, the
#: exact ∇C (which jumps across them), or the thesis's blended-quadric normal
#: 2·Q(p)[0:3,:]·p̂.  The sidebar's order; the default first.
NORMAL_MODES = ("SMOOTH", "GRADIENT", "BLENDED")
#: The core.normals mode of each ``normal_mode``.
CORE_NORMAL_MODES = {"SMOOTH": "smooth", "GRADIENT": "exact", "BLENDED": "blended"}
#: The number a .blend stores for each ``normal_mode`` (an enum is saved as its number:
#: files saved before SMOOTH existed hold 0 or 1 and keep their mode).
NORMAL_MODE_NUMBERS = {"GRADIENT": 0, "BLENDED": 1, "SMOOTH": 2}


@dataclass
class DisplaySettings:
    """How one TetraQuad is drawn (``Object.tetraquad_display`` has the same fields)."""

    color: tuple[float, float, float, float] = (0.8, 0.76, 0.7, 1.0)
    shading: str = "PHONG"
    normal_mode: str = "SMOOTH"
    show_wireframe: bool = False
    wire_color: tuple[float, float, float, float] = (0.1, 0.1, 0.1, 0.6)
    newton_iterations: int = 4
    bisection_iterations: int = 8

    @classmethod
    def from_object(cls, obj: Any) -> "DisplaySettings":
        """Read ``obj.tetraquad_display``; defaults for whatever is missing."""
        props = getattr(obj, "tetraquad_display", None)
        s = cls()
        if props is None:
            return s
        for name in DISPLAY_FIELDS:
            value = getattr(props, name, None)
            if value is None:
                continue
            if name in ("color", "wire_color"):
                value = tuple(float(x) for x in value)
            setattr(s, name, value)
        return s


#: The settings' names, in the order the sidebar shows them.
DISPLAY_FIELDS = tuple(f.name for f in fields(DisplaySettings))
