"""``bpy.ops.tetraquad.render_screenshot``: an offscreen picture of the scene's TetraQuads.

The TetraQuads are ray cast offscreen by the same draw function as the viewport
(``shaders.offscreen.render_objects``) from the scene camera — view =
camera.matrix_world⁻¹, projection = ``camera.calc_matrix_camera`` — or from an automatic
framing of their bounds (``shaders.offscreen.frame_objects``) when there is none.  The
background is transparent.

With *composite scene* the rest of the scene is rendered by Workbench from the same
camera (colour) and rasterised offscreen into a depth buffer with the same matrices
(``shaders.offscreen.scene_depth``); a TetraQuad pixel is kept where its window depth
is in front of the scene's, and composited "over" the Workbench image.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Iterable

import bpy
import numpy as np
from bpy.props import BoolProperty, IntProperty, StringProperty
from numpy.typing import NDArray

from .. import storage
from ..core.errors import TetraQuadError
from ..properties.screenshot import BLEND_RELATIVE_PATH
from ..shaders.offscreen import composite_over, frame_objects, read_png, render_objects, scene_depth, write_png
from .reports import report_failure


def tetraquad_objects(context: bpy.types.Context, visible_only: bool = True) -> list[bpy.types.Object]:
    """The scene's TetraQuad objects (those visible in the view layer by default)."""
    objects = [o for o in context.scene.objects if storage.is_tetraquad(o)]
    if visible_only:
        objects = [o for o in objects if o.visible_get(view_layer=context.view_layer)]
    return objects


def camera_matrices(
    context: bpy.types.Context, camera: bpy.types.Object, width: int, height: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(view, projection) of a Blender camera object for a width×height image."""
    render = context.scene.render
    depsgraph = context.evaluated_depsgraph_get()
    if not _invertible(np.array(camera.matrix_world, dtype=np.float64)):
        raise TetraQuadError(f"the camera '{camera.name}' has zero scale (its transform cannot be inverted)")
    view = np.array(camera.matrix_world.inverted(), dtype=np.float64)
    projection = np.array(
        camera.calc_matrix_camera(
            depsgraph, x=width, y=height, scale_x=render.pixel_aspect_x, scale_y=render.pixel_aspect_y
        ),
        dtype=np.float64,
    )
    return view, projection


# ---------------------------------------------------------------------------------------
# the rest of the scene (composite)


def workbench_image(
    context: bpy.types.Context, camera: bpy.types.Object, hide: Iterable[bpy.types.Object], width: int, height: int
) -> NDArray[np.float32]:
    """The scene rendered by Workbench from ``camera`` without the objects ``hide``
    (transparent film), as display-referred (H, W, 4) floats, row 0 = top.  Every
    render setting touched is restored."""
    scene = context.scene
    render = scene.render
    hidden = [(o, o.hide_render) for o in hide]
    saved = {
        "engine": render.engine,
        "resolution_x": render.resolution_x,
        "resolution_y": render.resolution_y,
        "resolution_percentage": render.resolution_percentage,
        "film_transparent": render.film_transparent,
        "use_border": render.use_border,
    }
    image_settings = render.image_settings
    saved_image = {"file_format": image_settings.file_format, "color_mode": image_settings.color_mode}
    saved_camera = scene.camera
    tmpdir = tempfile.mkdtemp(prefix="tetraquad_composite_")
    path = os.path.join(tmpdir, "scene.png")
    try:
        for obj, _ in hidden:
            obj.hide_render = True
        render.engine = "BLENDER_WORKBENCH"
        render.resolution_x, render.resolution_y = width, height
        render.resolution_percentage = 100
        render.film_transparent = True
        render.use_border = False
        image_settings.file_format = "PNG"
        image_settings.color_mode = "RGBA"
        scene.camera = camera
        bpy.ops.render.render(write_still=False, scene=scene.name)
        result = next((img for img in bpy.data.images if img.type == "RENDER_RESULT"), None)
        if result is None:
            raise TetraQuadError("the Workbench render of the scene produced no image")
        result.save_render(path, scene=scene)
        return read_png(path)
    finally:
        scene.camera = saved_camera
        for key, value in saved.items():
            setattr(render, key, value)
        for key, value in saved_image.items():
            setattr(image_settings, key, value)
        for obj, flag in hidden:
            obj.hide_render = flag
        for name in os.listdir(tmpdir):
            os.unlink(os.path.join(tmpdir, name))
        os.rmdir(tmpdir)


def _temporary_camera(context: bpy.types.Context, view: NDArray, projection: NDArray) -> bpy.types.Object:
    """A perspective camera object equivalent to (view, projection) of frame_objects."""
    from mathutils import Matrix

    P = np.asarray(projection, dtype=np.float64)
    near = P[2, 3] / (P[2, 2] - 1.0)
    far = P[2, 3] / (P[2, 2] + 1.0)
    data = bpy.data.cameras.new("tetraquad_screenshot_camera")
    data.sensor_fit = "VERTICAL"
    data.angle_y = 2.0 * np.arctan(1.0 / P[1, 1])
    data.clip_start, data.clip_end = float(near), float(far)
    cam = bpy.data.objects.new("tetraquad_screenshot_camera", data)
    context.scene.collection.objects.link(cam)
    cam.matrix_world = Matrix(np.linalg.inv(np.asarray(view, dtype=np.float64)).tolist())
    context.view_layer.update()
    return cam


def _remove_camera(cam: bpy.types.Object) -> None:
    data = cam.data
    bpy.data.objects.remove(cam)
    if data is not None and data.users == 0:
        bpy.data.cameras.remove(data)


# ---------------------------------------------------------------------------------------
# the operator


def _check_output_path(filepath: str) -> Path:
    if not filepath:
        raise TetraQuadError("no output file path set for the screenshot")
    if filepath.endswith(("/", "\\", os.sep)):
        raise TetraQuadError(f"cannot write screenshot: {filepath} is a folder, not a file name")
    if filepath.startswith("//") and not bpy.data.filepath:
        # '//' means "next to the .blend"; an unsaved file has none: use the temp folder
        path = Path(tempfile.gettempdir()) / filepath[2:]
    else:
        path = Path(bpy.path.abspath(filepath)).expanduser()
    if path.is_dir():
        raise TetraQuadError(f"cannot write screenshot: {path} is a folder")
    if path.exists() and not path.is_file():
        raise TetraQuadError(f"cannot write screenshot: {path} is not a regular file")
    if path.suffix.lower() != ".png":
        path = path.with_name(path.name + ".png")
    if path.is_dir():
        raise TetraQuadError(f"cannot write screenshot: {path} is a folder")
    if path.exists() and not path.is_file():
        raise TetraQuadError(f"cannot write screenshot: {path} is not a regular file")
    if not path.parent.is_dir():
        raise TetraQuadError(f"cannot write screenshot {path}: folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise TetraQuadError(f"cannot write screenshot {path}: permission denied")
    return path


def _invertible(matrix: NDArray) -> bool:
    """Whether a 4×4 matrix has a finite inverse (an object or camera of zero scale has none)."""
    from ..core.camera import inverse

    m = np.asarray(matrix, dtype=np.float64)
    if not np.isfinite(m).all():
        return False
    try:
        return bool(np.isfinite(inverse(m)).all())
    except np.linalg.LinAlgError:
        return False


class TETRAQUAD_OT_render_screenshot(bpy.types.Operator):
    """Render the visible TetraQuads offscreen to a PNG with a transparent background"""

    bl_idname = "tetraquad.render_screenshot"
    bl_label = "Render Screenshot"
    bl_options = {"REGISTER"}

    filepath: StringProperty(name="File", description="PNG file to write (default: the scene's screenshot settings)", subtype="FILE_PATH",
                             options=BLEND_RELATIVE_PATH)
    width: IntProperty(name="Width", description="Image width in pixels", default=1280, min=16, max=16384)
    height: IntProperty(name="Height", description="Image height in pixels", default=720, min=16, max=16384)
    use_scene_camera: BoolProperty(name="Scene Camera", description="Render from the scene camera when there is one (otherwise frame the TetraQuads)", default=True)
    composite_scene: BoolProperty(name="Composite Scene", description="Composite the TetraQuads by depth over a Workbench render of the rest of the scene", default=False)

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if context.scene is None:
            cls.poll_message_set("No scene")
            return False
        if not tetraquad_objects(context, visible_only=False):
            cls.poll_message_set("The scene has no TetraQuad objects (build one first)")
            return False
        return True

    def _settings(self, context: bpy.types.Context) -> dict:
        """Operator properties, with the ones not set explicitly taken from the scene's
        screenshot settings (``Scene.tetraquad_screenshot``)."""
        scene_settings = getattr(context.scene, "tetraquad_screenshot", None)
        values = {}
        for key in ("filepath", "width", "height", "use_scene_camera", "composite_scene"):
            if not self.properties.is_property_set(key) and scene_settings is not None:
                values[key] = getattr(scene_settings, key)
            else:
                values[key] = getattr(self, key)
        return values

    def execute(self, context: bpy.types.Context) -> set[str]:
        try:
            path, width, height = self._render(context)
        except RuntimeError as exc:  # the GPU could not start: its one-line message
            self.report({"ERROR"}, " ".join(str(exc).split()))
            return {"CANCELLED"}
        except Exception as exc:
            return report_failure(self, "Screenshot", exc)
        self.report({"INFO"}, f"Saved {width}x{height} screenshot to {path}")
        return {"FINISHED"}

    def _render(self, context: bpy.types.Context) -> tuple[Path, int, int]:
        from ..core.outputs import atomic_output
        from ..shaders.gpu_init import ensure_gpu

        s = self._settings(context)
        width, height = int(s["width"]), int(s["height"])
        objects = tetraquad_objects(context)
        if not objects:
            raise TetraQuadError("no visible TetraQuad objects to render")
        # an object scaled to zero shows nothing (and has no inverse to draw it with)
        objects = [o for o in objects if _invertible(np.array(o.matrix_world, dtype=np.float64))]
        if not objects:
            raise TetraQuadError("every visible TetraQuad object has zero scale: nothing to render")
        path = _check_output_path(s["filepath"])
        ensure_gpu()
        camera = context.scene.camera if s["use_scene_camera"] else None
        temporary = None
        try:
            if camera is None and s["composite_scene"]:
                # Workbench needs a camera object: one equivalent to the automatic framing
                temporary = camera = _temporary_camera(context, *frame_objects(objects, width / height))
            if camera is not None:
                view, projection = camera_matrices(context, camera, width, height)
            else:
                view, projection = frame_objects(objects, width / height)
            rgba, depth = render_objects(objects, view, projection, width, height)
            if s["composite_scene"]:
                scene_rgba = workbench_image(context, camera, objects, width, height)
                rgba = composite_over(rgba, depth, scene_rgba, scene_depth(context, objects, view, projection, width, height))
        finally:
            if temporary is not None:
                _remove_camera(temporary)
        atomic_output(path, lambda tmp: write_png(tmp, rgba), "screenshot", (".png",))
        return path, width, height


CLASSES = (TETRAQUAD_OT_render_screenshot,)
