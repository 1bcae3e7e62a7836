"""``Scene.tetraquad_screenshot``: settings of the offscreen TetraQuad screenshot."""


import bpy
from bpy.props import BoolProperty, IntProperty, StringProperty

#: Options of a file path that may start with '//' (next to the .blend): Blender 4.5+
#: warns about such a path unless the property declares it (older versions lack the
#: option and accept any path).
BLEND_RELATIVE_PATH = (
    {"PATH_SUPPORTS_BLEND_RELATIVE"} if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties else set()
)


class TETRAQUAD_PG_screenshot(bpy.types.PropertyGroup):
    filepath: StringProperty(
        name="File",
        description="PNG file the screenshot is written to ('//' = next to the .blend)",
        subtype="FILE_PATH",
        default="//tetraquad.png",
        options=BLEND_RELATIVE_PATH,
    )
    width: IntProperty(name="Width", description="Image width in pixels", default=1280, min=16, max=16384)
    height: IntProperty(name="Height", description="Image height in pixels", default=720, min=16, max=16384)
    use_scene_camera: BoolProperty(
        name="Scene Camera",
        description="Render from the scene camera (otherwise frame the TetraQuads automatically)",
        default=True,
    )
    composite_scene: BoolProperty(
        name="Composite Scene",
        description="Render the rest of the scene too and composite the TetraQuads over it",
        default=False,
    )


CLASSES = (TETRAQUAD_PG_screenshot,)
