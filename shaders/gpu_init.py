"""Make Blender's ``gpu`` module usable in background mode.

In ``blender -b`` and with the ``bpy`` wheel every ``gpu`` call raises until Blender has
created its GPU context.  Rendering one tiny Workbench frame from a temporary scene (with
its own camera) creates it; afterwards offscreen buffers, shaders, textures and batches
work (EGL + Mesa llvmpipe without a display).  The temporary scene is removed.
"""

from __future__ import annotations

import bpy

_ready = False


def ensure_gpu() -> None:
    """Initialise the GPU backend if needed; raise RuntimeError with one line if not possible."""
    global _ready
    if _ready or not bpy.app.background:
        _ready = True
        return
    import gpu

    if hasattr(gpu, "init"):  # Blender 5.2+
        try:
            gpu.init()
        except Exception:
            pass
    try:
        gpu.platform.backend_type_get()
        _ready = True
        return
    except SystemError:
        pass

    scene = bpy.data.scenes.new("tetraquad_gpu_init")
    cam_data = bpy.data.cameras.new("tetraquad_gpu_init")
    cam = bpy.data.objects.new("tetraquad_gpu_init", cam_data)
    try:
        scene.collection.objects.link(cam)
        scene.camera = cam
        scene.render.engine = "BLENDER_WORKBENCH"
        scene.render.resolution_x = scene.render.resolution_y = 8
        scene.render.resolution_percentage = 100
        bpy.ops.render.render(scene=scene.name)
        gpu.platform.backend_type_get()
    except Exception as exc:
        raise RuntimeError(f"could not initialise the GPU in background mode: {exc}") from None
    finally:
        bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(cam_data)
        bpy.data.scenes.remove(scene)
        for img in list(bpy.data.images):
            if img.name == "Render Result" and img.users == 0:
                bpy.data.images.remove(img)
    _ready = True
