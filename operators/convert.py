"""``tetraquad.convert_to_mesh``: a new mesh object holding the zero set C = 0 of the
active TetraQuad (``core.extract.extract_zero_set``), with the same transform and in the
same collections.  The TetraQuad object itself is left as it is.

A Blender mesh holds float32 positions, so the new mesh holds the surface relative to
the TetraQuad's origin (core.tetraquad; 0 for most) and the new object's transform
carries the origin: the shape keeps float32's precision relative to its own size at
any distance, while the placement is as exact as Blender's float32 object matrix (an
origin 10¹¹ away rounds to steps of 8192)."""

from __future__ import annotations

import bpy
from mathutils import Matrix

from ..core.errors import TetraQuadError
from .import_export import CROP, SUBDIVISIONS, _active_tetraquad_poll, _one_line, mesh_from_triangles, zero_set_of


class TETRAQUAD_OT_convert_to_mesh(bpy.types.Operator):
    """Create a mesh object from the zero set of the active TetraQuad"""

    bl_idname = "tetraquad.convert_to_mesh"
    bl_label = "Convert to Mesh"
    bl_options = {"REGISTER", "UNDO"}

    subdivisions: SUBDIVISIONS
    crop: CROP

    @classmethod
    def poll(cls, context):
        return _active_tetraquad_poll(cls, context)

    def execute(self, context):
        src = context.active_object
        try:
            verts, faces, origin = zero_set_of(src, self.subdivisions, self.crop)
        except TetraQuadError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except Exception as exc:
            self.report({"ERROR"}, f"'{src.name}': zero-set extraction failed ({_one_line(exc)})")
            return {"CANCELLED"}
        name = f"{src.name}_surface"
        mesh = mesh_from_triangles(name, verts, faces)
        mesh.shade_smooth()
        obj = bpy.data.objects.new(name, mesh)
        obj.matrix_world = src.matrix_world @ Matrix.Translation(tuple(float(x) for x in origin))
        collections = list(src.users_collection) or [context.collection]
        for coll in collections:
            coll.objects.link(obj)
        for other in context.view_layer.objects:
            if other.select_get():
                other.select_set(False)
        if obj.name in context.view_layer.objects:
            obj.select_set(True)
            context.view_layer.objects.active = obj
        self.report({"INFO"}, f"Created {obj.name}: {len(verts)} vertices, {len(faces)} triangles")
        return {"FINISHED"}


CLASSES = (TETRAQUAD_OT_convert_to_mesh,)
