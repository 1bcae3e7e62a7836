"""Viewport redraw on property changes."""

from __future__ import annotations

import bpy


def tag_view3d_redraw(self=None, context=None) -> None:
    """``update=`` callback: tag every VIEW_3D area of every window for redraw."""
    wm = getattr(bpy.context, "window_manager", None)
    if wm is None:
        return
    for window in wm.windows:
        screen = window.screen
        if screen is None:
            continue
        for area in screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()
