"""File > Import / Export: meshes, point clouds and ``.npz`` TetraQuads.

* ``tetraquad.import_file``: ``.npz`` → a TetraQuad object (``storage``); a mesh file →
  a mesh object; a point cloud (PLY without faces, XYZ, PTS) → a mesh object with
  vertices only and unit normals in the POINT ``FLOAT_VECTOR`` attribute ``tq_normal``
  (estimated by PCA over k neighbours, consistently oriented, when the file has none).
* ``tetraquad.export_npz``: the active TetraQuad, exactly (object space).
* ``tetraquad.export_mesh``: the zero set C = 0 of the active TetraQuad as PLY or OBJ.

Files are read completely before anything is added to the scene, and written to a
temporary name then renamed, so a failure leaves the scene and the disk as they were.
"""

from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty, CollectionProperty, EnumProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper, poll_file_object_drop

from .. import storage
from ..core.errors import TetraQuadError

NORMAL_ATTRIBUTE = "tq_normal"
IMPORT_EXTENSIONS = (".npz", ".ply", ".obj", ".off", ".stl", ".glb", ".xyz", ".pts")
MESH_EXPORT_EXTENSIONS = (".ply", ".obj")


def _one_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


# ---------------------------------------------------------------------------------------
# mesh datablocks from arrays (foreach_set, no Python loops)


def mesh_from_triangles(name: str, vertices: np.ndarray, faces: np.ndarray | None) -> bpy.types.Mesh:
    """A mesh with the given vertices and triangles (or vertices only when ``faces`` is None)."""
    mesh = bpy.data.meshes.new(name)
    try:
        v = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
        mesh.vertices.add(len(v))
        mesh.vertices.foreach_set("co", v.ravel())
        if faces is not None and len(faces):
            f = np.ascontiguousarray(faces, dtype=np.int32)
            k = f.shape[1]
            mesh.loops.add(f.size)
            mesh.polygons.add(len(f))
            mesh.loops.foreach_set("vertex_index", f.ravel())
            mesh.polygons.foreach_set("loop_start", np.arange(0, f.size, k, dtype=np.int32))
        mesh.update(calc_edges=True)
    except Exception:
        bpy.data.meshes.remove(mesh)
        raise
    return mesh


def set_point_normals(mesh: bpy.types.Mesh, normals: np.ndarray) -> None:
    """Store unit normals as the POINT FLOAT_VECTOR attribute ``tq_normal``."""
    old = mesh.attributes.get(NORMAL_ATTRIBUTE)
    if old is not None:
        mesh.attributes.remove(old)
    attr = mesh.attributes.new(NORMAL_ATTRIBUTE, "FLOAT_VECTOR", "POINT")
    attr.data.foreach_set("vector", np.ascontiguousarray(normals, dtype=np.float32).ravel())


def _link_and_select(context, obj: bpy.types.Object, link: bool = True) -> None:
    """Link ``obj`` to the active collection and make it the only selected, active object."""
    if link:
        context.collection.objects.link(obj)
    for other in context.view_layer.objects:
        if other.select_get():
            other.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj


# ---------------------------------------------------------------------------------------
# import


class TETRAQUAD_OT_import_file(bpy.types.Operator, ImportHelper):
    """Import a TetraQuad (.npz), a mesh (PLY, OBJ, OFF, STL, GLB) or a point cloud (PLY, XYZ, PTS)"""

    bl_idname = "tetraquad.import_file"
    bl_label = "Import TetraQuad / Mesh / Point Cloud"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filter_glob: StringProperty(default="*" + ";*".join(IMPORT_EXTENSIONS), options={"HIDDEN"})
    normal_neighbours: IntProperty(
        name="Normal Neighbours",
        description="Neighbours used to estimate the normals of a point cloud that has none",
        default=16,
        min=3,
        max=256,
    )
    up_axis: EnumProperty(
        name="Up Axis",
        description="Which axis of the file points up; the object's transform turns it to Blender's Z-up, "
        "the data stays in the file's coordinates",
        items=(
            ("Z", "Z Up", "Blender's convention: use the file as it is"),
            ("Y", "Y Up", "Most OBJ and glTF files: rotate the object +90° about X so it stands up"),
        ),
        default="Z",
    )

    files: CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"})
    directory: StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})

    def invoke(self, context, event):
        # dropped on the viewport (FileHandler): confirm; from the menu: file browser
        return self.invoke_popup(context)

    def _paths(self) -> list[Path]:
        names = [f.name for f in self.files if f.name]
        if self.directory and names:
            return [Path(bpy.path.abspath(self.directory)) / n for n in names]
        return [Path(bpy.path.abspath(self.filepath))]

    def execute(self, context):
        if context.collection is None:
            self.report({"ERROR"}, "No active collection to import into")
            return {"CANCELLED"}
        created: list[bpy.types.Object] = []
        warnings: list[str] = []
        for path in self._paths():
            try:
                ext = path.suffix.lower()
                if ext not in IMPORT_EXTENSIONS:
                    raise TetraQuadError(f"{path.name}: unsupported file type '{ext}' (supported: {' '.join(IMPORT_EXTENSIONS)})")
                if ext == ".npz":
                    obj, warning = self._import_npz(context, path), None
                else:
                    obj, warning = self._import_geometry(context, path)
            except Exception as exc:
                # all or nothing: remove what this call already added
                for obj in created:
                    mesh = obj.data
                    bpy.data.objects.remove(obj)
                    if mesh is not None and mesh.users == 0:
                        bpy.data.meshes.remove(mesh)
                msg = str(exc) if isinstance(exc, TetraQuadError) else f"{path.name}: import failed ({_one_line(exc)})"
                self.report({"ERROR"}, msg)
                return {"CANCELLED"}
            created.append(obj)
            if warning:
                warnings.append(warning)
        if self.up_axis == "Y":
            from mathutils import Matrix

            y_up_to_z_up = Matrix.Rotation(np.pi / 2, 4, "X")
            for obj in created:
                obj.matrix_world = y_up_to_z_up @ obj.matrix_world
        for obj in created:
            obj.select_set(True)
        if warnings:
            self.report({"WARNING"}, "; ".join(warnings))
        else:
            self.report({"INFO"}, f"Imported {', '.join(o.name for o in created)}")
        return {"FINISHED"}

    def _import_npz(self, context, path: Path) -> bpy.types.Object:
        from ..core.io import load_npz

        contents = load_npz(path)
        obj = storage.create_tetraquad_object(context.collection, contents.tetraquad, path.stem)
        storage.set_samples(obj, contents.samples)
        from ..properties import apply_build_defaults

        apply_build_defaults(obj.tetraquad_build, context)
        _link_and_select(context, obj, link=False)
        return obj

    def _import_geometry(self, context, path: Path):
        from ..core.io import float32_frame, load_geometry

        geom = load_geometry(path)
        warning = None
        # far from the origin for its size, float32 would collapse the mesh: it is kept
        # relative to its box centre, which the object's location carries
        offset = float32_frame(geom.vertices)
        if offset.any():
            geom.vertices = geom.vertices - offset
            warning = (f"{path.name} lies {float(np.abs(offset).max()):.3g} from the origin, too far for Blender's float32 "
                       "for its size: its mesh is relative to its centre, the object's location carries the offset")
        normals = geom.normals
        if geom.is_point_cloud and normals is None:
            from ..core.sampling import estimate_normals

            k = min(self.normal_neighbours, max(len(geom.vertices) - 1, 1))
            if len(geom.vertices) < 3:
                raise TetraQuadError(f"{path.name}: a point cloud needs at least 3 points to estimate normals, got {len(geom.vertices)}")
            normals = np.asarray(estimate_normals(geom.vertices, k=k), dtype=np.float64)
            warning = "; ".join(filter(None, [warning, f"{path.name} has no normals: estimated them from {k} neighbours per point"]))
        mesh = mesh_from_triangles(path.stem, geom.vertices, None if geom.is_point_cloud else geom.faces)
        try:
            if geom.is_point_cloud:
                set_point_normals(mesh, normals)
            obj = bpy.data.objects.new(path.stem, mesh)
            obj.location = tuple(float(x) for x in offset)
        except Exception:
            bpy.data.meshes.remove(mesh)
            raise
        from ..properties import apply_build_defaults

        apply_build_defaults(obj.tetraquad_build, context)
        _link_and_select(context, obj)
        return obj, warning


# ---------------------------------------------------------------------------------------
# export


def _active_tetraquad_poll(cls, context) -> bool:
    obj = context.active_object
    if obj is None:
        cls.poll_message_set("No active object")
        return False
    if not storage.is_tetraquad(obj):
        cls.poll_message_set(f"'{obj.name}' is not a TetraQuad object (build or import one first)")
        return False
    return True


def _export_path(filepath: str, extension: str | None = None) -> Path:
    """The file an export writes: ``filepath`` made absolute, ``extension`` appended
    when it lacks it; a path naming a folder is refused (it would become a sibling file)."""
    if not filepath:
        raise TetraQuadError("no output file path given")
    if filepath.endswith(("/", "\\", os.sep)):
        raise TetraQuadError(f"cannot write {filepath}: it is a folder, not a file name")
    path = Path(bpy.path.abspath(filepath))
    if path.is_dir():
        raise TetraQuadError(f"cannot write {path}: it is a folder")
    if path.exists() and not path.is_file():  # a device such as /dev/full: no sibling file either
        raise TetraQuadError(f"cannot write {path}: it is not a regular file")
    if extension is not None and path.suffix.lower() != extension:
        path = path.with_name(path.name + extension)
    return path


class TETRAQUAD_OT_export_npz(bpy.types.Operator, ExportHelper):
    """Export the active TetraQuad as a .npz file (exact, object space)"""

    bl_idname = "tetraquad.export_npz"
    bl_label = "Export TetraQuad (.npz)"
    bl_options = {"REGISTER"}

    filename_ext = ".npz"
    filter_glob: StringProperty(default="*.npz", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return _active_tetraquad_poll(cls, context)

    def execute(self, context):
        from ..core.io import save_npz

        obj = context.active_object
        try:
            path = _export_path(self.filepath, ".npz")
            tq = storage.object_to_tetraquad(obj)
            save_npz(path, tq)
        except TetraQuadError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except MemoryError:
            self.report({"ERROR"}, f"'{obj.name}': out of memory while exporting")
            return {"CANCELLED"}
        self.report({"INFO"}, f"Exported {obj.name}: {tq.n_tets} tets, {tq.n_vertices} vertices to {path.name}")
        return {"FINISHED"}


def zero_set_of(obj: bpy.types.Object, subdivisions: int, crop: bool = False):
    """(vertices, faces, origin) of the zero set C = 0 of a TetraQuad object: float64
    vertices relative to the TetraQuad's origin (3,), object space = origin + vertex
    (core.extract's adaptive extraction, in its local frame); with ``crop`` only the
    parts near the samples its fit used (core.extract.crop_zero_set)."""
    from ..core.extract import crop_zero_set, extract_zero_set

    stored = storage.object_to_tetraquad(obj)
    origin, tq = stored.origin, stored.at_origin()
    samples = storage.get_samples(obj) if crop else None
    if crop and samples is None:
        raise TetraQuadError(f"'{obj.name}' keeps no fit samples to crop against (build it again, or import an .npz that has samples)")
    if samples is not None:
        samples = samples - origin
    verts, faces = extract_zero_set(tq, subdivisions=subdivisions)
    verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise TetraQuadError(f"'{obj.name}': the zero set C = 0 is empty (the surface does not cross any tetrahedron)")
    if crop:
        verts, faces = crop_zero_set(tq, verts, faces, samples)
        if len(faces) == 0:
            raise TetraQuadError(f"'{obj.name}': cropping removed the whole zero set (no part of it lies near the samples)")
    return verts, faces, origin


def _extract_default() -> int:
    from ..core.extract import DEFAULT_SUBDIVISIONS

    return DEFAULT_SUBDIVISIONS


SUBDIVISIONS = IntProperty(
    name="Subdivisions",
    description="Marching-tetrahedra level of each tetrahedron; the triangles are then refined where the surface curves",
    default=_extract_default(),
    min=1,
    max=6,
)

CROP = BoolProperty(
    name="Crop",
    description="Drop the parts of the surface the fit's samples do not support: far from every sample or beyond their edge (open scans keep their holes; the TetraQuad is unchanged)",
    default=False,
)


class TETRAQUAD_OT_export_mesh(bpy.types.Operator, ExportHelper):
    """Export the zero set of the active TetraQuad as a triangle mesh (PLY or OBJ)"""

    bl_idname = "tetraquad.export_mesh"
    bl_label = "Export TetraQuad Surface (.ply/.obj)"
    bl_options = {"REGISTER"}

    filename_ext = ".ply"
    check_extension = None  # keep .obj when the user typed it
    filter_glob: StringProperty(default="*.ply;*.obj", options={"HIDDEN"})
    subdivisions: SUBDIVISIONS
    crop: CROP
    use_world_space: BoolProperty(
        name="World Space",
        description="Apply the object's transform (otherwise write object-space coordinates, like the .npz); "
        "positions are written in float64",
        default=False,
    )

    @classmethod
    def poll(cls, context):
        return _active_tetraquad_poll(cls, context)

    def execute(self, context):
        from ..core.io import write_mesh
        from ..core.outputs import atomic_output

        try:
            path = _export_path(self.filepath)
        except TetraQuadError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        ext = path.suffix.lower()
        if ext not in MESH_EXPORT_EXTENSIONS:
            self.report({"ERROR"}, f"{path.name}: mesh export writes {' or '.join(MESH_EXPORT_EXTENSIONS)}, not '{ext or 'no extension'}'")
            return {"CANCELLED"}
        obj = context.active_object
        try:
            verts, faces, origin = zero_set_of(obj, self.subdivisions, self.crop)
            m = np.array(obj.matrix_world, dtype=np.float64) if self.use_world_space else np.eye(4)
            # the origin joins the transform's translation first: one rounding per position
            verts = verts @ m[:3, :3].T + (m[:3, :3] @ origin + m[:3, 3])
            atomic_output(path, lambda tmp: write_mesh(tmp, verts, faces, ext), "mesh", MESH_EXPORT_EXTENSIONS)
        except TetraQuadError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except Exception as exc:
            self.report({"ERROR"}, f"{path.name}: export failed ({_one_line(exc)})")
            return {"CANCELLED"}
        self.report({"INFO"}, f"Exported the zero set of {obj.name}: {len(faces)} triangles to {path.name}")
        return {"FINISHED"}


class TETRAQUAD_FH_import(bpy.types.FileHandler):
    """Drag and drop of TetraQuads and text point clouds onto the viewport (meshes keep
    Blender's own handlers)."""

    bl_idname = "TETRAQUAD_FH_import"
    bl_label = "TetraQuad"
    bl_import_operator = "tetraquad.import_file"
    bl_file_extensions = ".npz;.xyz;.pts"

    @classmethod
    def poll_drop(cls, context):
        return poll_file_object_drop(context)


def menu_import(self, context):
    self.layout.operator(TETRAQUAD_OT_import_file.bl_idname, text="TetraQuad / Point Cloud (.npz .ply .obj .xyz ...)")


def menu_export(self, context):
    self.layout.operator(TETRAQUAD_OT_export_npz.bl_idname, text="TetraQuad (.npz)")
    self.layout.operator(TETRAQUAD_OT_export_mesh.bl_idname, text="TetraQuad Surface (.ply .obj)")


CLASSES = (TETRAQUAD_OT_import_file, TETRAQUAD_OT_export_npz, TETRAQUAD_OT_export_mesh, TETRAQUAD_FH_import)
