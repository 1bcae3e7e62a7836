"""``bpy.ops.tetraquad.build`` and ``bpy.ops.tetraquad.rebuild``: TetraQuads from a mesh
or point-cloud object (the reconstruction of core.build, driven from Blender).

The input is the source object's *evaluated* mesh (modifiers applied) in object space;
the new TetraQuad object gets the source's world matrix, so it sits where the source
is.  A point cloud (a mesh without faces) uses its vertices and the POINT
``FLOAT_VECTOR`` attribute ``tq_normal`` when present.  The parameters are the object's
``tetraquad_build`` settings.

In the UI the heavy stages (numpy and scipy hold the GIL between their calls, so a
thread would stall Blender) run in a child Python process (``python -m tetraquads.core.job`` with the parent's
``sys.path``) that runs the package's bpy-free build job and exchanges ``.npz`` files in
a temporary folder.  A modal timer polls it and mirrors its progress into
``WindowManager.tetraquad_progress`` / ``tetraquad_progress_text``; Esc kills it and
leaves the scene as it was.  In background mode (``bpy.app.background``) the build runs
synchronously in ``execute()``.  Both operators register an undo step.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import bpy
import numpy as np
from numpy.typing import NDArray

from .. import storage
from ..core.errors import TetraQuadError
from ..core.process import with_build_environment
from .reports import report_failure

#: top-level package name of the add-on (``tetraquads`` or ``bl_ext.<repo>.tetraquads``)
ADDON_PACKAGE = __package__.rpartition(".")[0]
#: the package folder as imported (not resolved: an installed extension's folder is
#: named by its id, ``tetraquads``, whatever a link behind it is called)
PACKAGE_ROOT = Path(__file__).parents[1]
#: the module the child process runs (``python -m``): the bpy-free build job
CHILD_MODULE = "tetraquads.core.job"
NORMAL_ATTRIBUTE = "tq_normal"
TIMER_SECONDS = 0.1


# ---------------------------------------------------------------------------------------
# source geometry and parameters


@dataclass
class SourceGeometry:
    """What the core needs from a source object, in its object space."""

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64] | None  # None: a point cloud
    normals: NDArray[np.float64] | None  # point clouds only (``tq_normal``)

    @property
    def is_point_cloud(self) -> bool:
        return self.faces is None


def source_problem(obj: bpy.types.Object | None) -> str | None:
    """Why ``obj`` cannot be built from (None when it can); cheap, for ``poll``."""
    if obj is None:
        return "No active object: select a mesh or point cloud to build from"
    if obj.type not in {"MESH", "POINTCLOUD"}:
        return f"'{obj.name}' is a {obj.type.lower().replace('_', ' ')}, not a mesh or point cloud"
    if storage.is_tetraquad(obj):
        return f"'{obj.name}' is already a TetraQuad (use Rebuild)"
    return None


def read_source(context: bpy.types.Context, obj: bpy.types.Object) -> SourceGeometry:
    """The evaluated geometry of ``obj`` (modifiers applied), object space."""
    depsgraph = context.evaluated_depsgraph_get()
    ob_eval = obj.evaluated_get(depsgraph)
    if obj.type == "POINTCLOUD":
        data = ob_eval.data
        n = len(data.points)
        if n == 0:
            raise TetraQuadError(f"'{obj.name}' has no points")
        co = np.empty(3 * n, dtype=np.float32)
        data.attributes["position"].data.foreach_get("vector", co)
        return SourceGeometry(co.reshape(n, 3).astype(np.float64), None, _point_normals(data.attributes, n))
    mesh = ob_eval.to_mesh()
    try:
        n = len(mesh.vertices)
        if n == 0:
            raise TetraQuadError(f"'{obj.name}' has no vertices")
        co = np.empty(3 * n, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        vertices = co.reshape(n, 3).astype(np.float64)
        if len(mesh.polygons) == 0:
            return SourceGeometry(vertices, None, _point_normals(mesh.attributes, n))
        mesh.calc_loop_triangles()
        tri = np.empty(3 * len(mesh.loop_triangles), dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", tri)
        return SourceGeometry(vertices, tri.reshape(-1, 3).astype(np.int64), None)
    finally:
        ob_eval.to_mesh_clear()


def _point_normals(attributes: Any, n: int) -> NDArray[np.float64] | None:
    attr = attributes.get(NORMAL_ATTRIBUTE)
    if attr is None or attr.domain != "POINT" or attr.data_type != "FLOAT_VECTOR":
        return None
    nrm = np.empty(3 * n, dtype=np.float32)
    attr.data.foreach_get("vector", nrm)
    return nrm.reshape(n, 3).astype(np.float64)


def build_settings(obj: bpy.types.Object) -> dict[str, Any]:
    """The object's build settings, with the method in the core's lower case: the
    ``build_settings`` stored in the result's metadata and the source of its parameters."""
    settings = getattr(obj, "tetraquad_build", None)
    if settings is None:
        return {}
    values = settings.as_dict()
    values["method"] = values["method"].lower()
    return values


def build_params(settings: dict[str, Any]):
    """``core.build.BuildParams`` from the settings (flat names)."""
    from ..core.params import BuildParams

    return BuildParams.from_dict(settings)


# ---------------------------------------------------------------------------------------
# results


def result_metadata(result: Any, source_name: str, settings: dict[str, Any]) -> dict[str, Any]:
    """Metadata stored on the TetraQuad object: the core's, plus the source object, the
    build settings, the residual (a number: rms |C| ÷ diagonal, its details beside it)
    and the build seconds (core.build.BuildSummary)."""
    summary = result.summary
    meta = dict(result.tetraquad.metadata or {})
    meta[storage.SOURCE_KEY] = source_name
    meta["build_settings"] = settings
    meta["residual_details"] = dict(result.residual)
    meta["residual"] = summary.residual
    meta["build_seconds"] = summary.seconds
    return meta


def create_result_object(
    context: bpy.types.Context, source: bpy.types.Object | None, tq: Any, meta: dict[str, Any], name: str,
    samples: Any = None,
) -> bpy.types.Object:
    """New TetraQuad object next to ``source`` (its first collection, its world matrix),
    with the source's build settings and the fit's ``samples`` (for cropping its zero
    set); it becomes the active, selected object."""
    collection = source.users_collection[0] if source is not None and source.users_collection else context.scene.collection
    obj = storage.create_tetraquad_object(collection, tq, name, matrix_world=source.matrix_world if source else None)
    storage.set_metadata(obj, meta)
    storage.set_samples(obj, samples)
    if source is not None and hasattr(obj, "tetraquad_build") and hasattr(source, "tetraquad_build"):
        for key, value in source.tetraquad_build.as_dict().items():
            setattr(obj.tetraquad_build, key, value)
    for other in context.view_layer.objects:
        if other.select_get():
            other.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj
    return obj


def replace_tetraquad(obj: bpy.types.Object, tq: Any, meta: dict[str, Any], samples: Any = None) -> None:
    """Store ``tq`` (and the fit's ``samples``) in ``obj``'s mesh in place (object, name,
    matrix and settings kept)."""
    storage.tetraquad_to_mesh(tq, mesh=obj.data)
    storage.set_metadata(obj, meta)
    storage.set_samples(obj, samples)
    obj.data.update()


# ---------------------------------------------------------------------------------------
# progress


def set_progress(context: bpy.types.Context, fraction: float, text: str) -> None:
    """Show the build's progress in the sidebar and the status bar.  Only a change is
    shown, and only the regions showing it are redrawn: a viewport redrawn on every
    timer tick (a full frame on a software rasteriser) took the CPU the build needs."""
    fraction = float(min(max(fraction, 0.0), 1.0))
    wm = context.window_manager
    if hasattr(wm, "tetraquad_progress"):
        if abs(wm.tetraquad_progress - fraction) < 1e-6 and wm.tetraquad_progress_text == text:
            return
        wm.tetraquad_progress = fraction
        wm.tetraquad_progress_text = text
    workspace = getattr(context, "workspace", None)
    if workspace is not None and not bpy.app.background:
        workspace.status_text_set(f"TetraQuads: {text} ({fraction * 100:.0f} %) - Esc to cancel")
    _redraw_progress(context)


def clear_progress(context: bpy.types.Context) -> None:
    wm = context.window_manager
    if hasattr(wm, "tetraquad_progress"):
        wm.tetraquad_progress = -1.0
        wm.tetraquad_progress_text = ""
    workspace = getattr(context, "workspace", None)
    if workspace is not None and not bpy.app.background:
        workspace.status_text_set(None)
    _redraw_progress(context)


def _redraw_progress(context: bpy.types.Context) -> None:
    """Tag the sidebars of the 3D views (where the panel's progress bar is)."""
    screen = getattr(context, "screen", None)
    if screen is None:
        return
    for area in screen.areas:
        if area.type == "VIEW_3D":
            for region in area.regions:
                if region.type == "UI":
                    region.tag_redraw()


def build_running(context: bpy.types.Context) -> bool:
    return getattr(context.window_manager, "tetraquad_progress", -1.0) >= 0.0


# ---------------------------------------------------------------------------------------
# the child process


class BuildJob:
    """One build in a child process: input written, process started, output read back."""

    def __init__(self, geometry: SourceGeometry, settings: dict[str, Any]) -> None:
        from ..core import job

        self._job = job
        self.folder = Path(tempfile.mkdtemp(prefix="build_", dir=_jobs_folder()))
        self.input = self.folder / "input.npz"
        self.output = self.folder / "output.npz"
        self.log = self.folder / "progress.log"
        self.errors = self.folder / "stderr.log"
        job.write_job(self.input, geometry.vertices, geometry.faces, geometry.normals, build_params(settings))
        env = with_build_environment(dict(os.environ))
        env["PYTHONPATH"] = os.pathsep.join(_child_path())
        env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 2) - 1)))
        with open(self.log, "wb") as out, open(self.errors, "wb") as err:
            self.process = subprocess.Popen(
                [sys.executable, "-m", CHILD_MODULE, str(self.input), str(self.output)],
                stdout=out,
                stderr=err,
                stdin=subprocess.DEVNULL,
                env=env,
                cwd=str(self.folder),
            )

    def progress(self) -> tuple[float, str] | None:
        """The child's last progress line, as (fraction, stage)."""
        try:
            with open(self.log, "rb") as fh:
                fh.seek(max(0, os.path.getsize(self.log) - 4096))
                lines = fh.read().decode("utf-8", "replace").splitlines()
        except OSError:
            return None
        for line in reversed(lines):
            parsed = self._job.parse_progress_line(line)
            if parsed is not None:
                return parsed
        return None

    def poll(self) -> int | None:
        return self.process.poll()

    def result(self):
        """The BuildResult of a finished child; TetraQuadError with its one-line message
        when it failed."""
        code = self.process.poll()
        if code == 0 and self.output.is_file():
            return self._job.read_job_result(self.output)
        raise TetraQuadError(self._failure_message(code))

    def _failure_message(self, code: int | None) -> str:
        try:
            text = self.errors.read_text("utf-8", "replace").strip().splitlines()
        except OSError:
            text = []
        lines = [ln.strip() for ln in text if ln.strip() and not ln.startswith("EGL")]
        message = lines[-1] if lines else f"the build process exited with status {code}"
        for prefix in ("error: ", "Error: "):
            if message.startswith(prefix):
                message = message[len(prefix):]
        return message

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass

    def cleanup(self) -> None:
        self.kill()
        shutil.rmtree(self.folder, ignore_errors=True)


def _child_path() -> list[str]:
    """``sys.path`` of the child: this process's, after the folder that holds this
    package as ``tetraquads`` (an installed extension's repository folder), so the
    child imports the same package by name; in a development checkout the package is
    importable by name already (``scripts/setup.sh``)."""
    path = [p for p in sys.path if p and os.path.isdir(p)]
    if PACKAGE_ROOT.name == CHILD_MODULE.partition(".")[0]:
        path.insert(0, str(PACKAGE_ROOT.parent))
    return path


def _jobs_folder() -> str | None:
    """Where job folders go: the extension's user folder when installed, else the
    system temporary folder."""
    if ADDON_PACKAGE.startswith("bl_ext."):
        try:
            return bpy.utils.extension_path_user(ADDON_PACKAGE, path="jobs", create=True)
        except (ValueError, RuntimeError, OSError):
            return None
    return None


# ---------------------------------------------------------------------------------------
# operators


class _BuildBase:
    """Shared synchronous / modal machinery of build and rebuild."""

    bl_options = {"REGISTER", "UNDO"}
    _job: BuildJob | None = None
    _timer: Any = None

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll(cls, cls._problem(context))

    def _checked(self, context: bpy.types.Context) -> bpy.types.Object:
        """The active object, once it is known that the operator can run on it."""
        problem = self._problem(context)
        if problem:
            raise TetraQuadError(problem)
        return context.active_object

    # -- what differs between build and rebuild ---------------------------------------
    @staticmethod
    def _problem(context: bpy.types.Context) -> str | None:
        """Why the operator cannot run now (None when it can)."""
        raise NotImplementedError

    def _source_and_settings(self, context):  # -> (source object, settings dict)
        raise NotImplementedError

    def _store(self, context, source, result, settings) -> str:
        raise NotImplementedError

    # -- synchronous path ---------------------------------------------------------------
    def execute(self, context: bpy.types.Context) -> set[str]:
        from ..core import build as core_build

        try:
            source, settings = self._source_and_settings(context)
            geometry = read_source(context, source)
            params = build_params(settings)

            def progress(stage: str, fraction: float = 0.0) -> None:
                set_progress(context, fraction, str(stage))

            set_progress(context, 0.0, "starting")
            if geometry.is_point_cloud:
                result = core_build.build_from_points(geometry.vertices, geometry.normals, params, progress=progress)
            else:
                result = core_build.build_from_mesh(geometry.vertices, geometry.faces, params, progress=progress)
            message = self._store(context, source, result, settings)
        except Exception as exc:
            return report_failure(self, "Build", exc)
        finally:
            clear_progress(context)
        self._report_result(message, result)
        return {"FINISHED"}

    def _report_result(self, message: str, result: Any) -> None:
        for warning in result.warnings:
            self.report({"WARNING"}, " ".join(str(warning).split()))
        self.report({"INFO"}, message)

    # -- modal path ---------------------------------------------------------------------
    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            source, settings = self._source_and_settings(context)
            geometry = read_source(context, source)
            self._source_name = source.name
            self._settings = settings
            self._job = BuildJob(geometry, settings)
        except TetraQuadError as exc:
            self.report({"ERROR"}, " ".join(str(exc).split()))
            return {"CANCELLED"}
        set_progress(context, 0.0, "starting")
        wm = context.window_manager
        self._timer = wm.event_timer_add(TIMER_SECONDS, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            self._finish(context)
            self.report({"WARNING"}, "Build cancelled")
            return {"CANCELLED"}
        if event.type != "TIMER" or job is None:
            return {"PASS_THROUGH"}
        if job.poll() is None:
            seen = job.progress()
            if seen is not None:
                set_progress(context, *seen)
            return {"PASS_THROUGH"}
        try:
            result = job.result()
            source = bpy.data.objects.get(self._source_name)
            message = self._store(context, source, result, self._settings)
        except TetraQuadError as exc:
            self._finish(context)
            self.report({"ERROR"}, " ".join(str(exc).split()))
            return {"CANCELLED"}
        self._finish(context)
        self._report_result(message, result)
        return {"FINISHED"}

    def cancel(self, context: bpy.types.Context) -> None:
        self._finish(context)

    def _finish(self, context: bpy.types.Context) -> None:
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if self._job is not None:
            self._job.cleanup()
            self._job = None
        clear_progress(context)


BUILD_RUNNING = "A TetraQuad build is already running"


def _poll(cls, problem: str | None) -> bool:
    """``poll`` of an operator: False with ``problem`` as the greyed-out button's tooltip."""
    if problem:
        cls.poll_message_set(problem)
        return False
    return True


class TETRAQUAD_OT_build(_BuildBase, bpy.types.Operator):
    """Fit TetraQuads to the active mesh or point cloud (modifiers applied); Esc cancels"""

    bl_idname = "tetraquad.build"
    bl_label = "Build TetraQuads"

    @staticmethod
    def _problem(context: bpy.types.Context) -> str | None:
        return BUILD_RUNNING if build_running(context) else source_problem(context.active_object)

    def _source_and_settings(self, context):
        source = self._checked(context)
        return source, build_settings(source)

    def _store(self, context, source, result, settings) -> str:
        name = f"{self._source_name_of(source)}_TetraQuad"
        meta = result_metadata(result, self._source_name_of(source), settings)
        obj = create_result_object(context, source, result.tetraquad, meta, name, getattr(result, "samples", None))
        return f"Built '{obj.name}': {result.summary}"

    def _source_name_of(self, source) -> str:
        return source.name if source is not None else getattr(self, "_source_name", "TetraQuad")


class TETRAQUAD_OT_rebuild(_BuildBase, bpy.types.Operator):
    """Rebuild the active TetraQuad from its source object with its current build settings"""

    bl_idname = "tetraquad.rebuild"
    bl_label = "Rebuild TetraQuads"

    @staticmethod
    def _problem(context: bpy.types.Context) -> str | None:
        if build_running(context):
            return BUILD_RUNNING
        obj = context.active_object
        if obj is None or not storage.is_tetraquad(obj):
            return "The active object is not a TetraQuad"
        name = storage.source_object_name(obj)
        if name is None:
            return f"'{obj.name}' does not record the object it was built from"
        source = bpy.data.objects.get(name)
        if source is None:
            return f"The source object '{name}' of '{obj.name}' no longer exists"
        return source_problem(source)

    def _source_and_settings(self, context):
        target = self._checked(context)
        self._target_name = target.name
        return bpy.data.objects[storage.source_object_name(target)], build_settings(target)

    def _store(self, context, source, result, settings) -> str:
        target = bpy.data.objects.get(self._target_name)
        if target is None or not storage.is_tetraquad(target):
            raise TetraQuadError(f"the TetraQuad '{self._target_name}' was removed during the build")
        source_name = source.name if source is not None else storage.source_object_name(target)
        meta = result_metadata(result, source_name, settings)
        replace_tetraquad(target, result.tetraquad, meta, getattr(result, "samples", None))
        return f"Rebuilt '{target.name}': {result.summary}"


CLASSES = (TETRAQUAD_OT_build, TETRAQUAD_OT_rebuild)
