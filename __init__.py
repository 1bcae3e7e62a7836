"""TetraQuads for Blender: tetrahedral meshes with a quadric per vertex, fitted to
meshes and point clouds and drawn in the viewport by GPU ray casting.

The numerical core (``core``) never imports ``bpy``; everything Blender-specific is
registered from ``addon`` on demand, so importing this package stays cheap.
"""


def register() -> None:
    from . import addon

    addon.register()


def unregister() -> None:
    from . import addon

    addon.unregister()
