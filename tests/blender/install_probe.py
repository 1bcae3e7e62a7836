"""Run by test_install.py in a separate interpreter whose sys.path holds bpy and numpy
but NOT the development site-packages, so the bundled wheels must come from the zip.

    python -S install_probe.py ZIP  ->  prints one JSON line with what it found
"""

import importlib
import json
import sys

zip_path = sys.argv[1]
import bpy  # noqa: E402

result = {}
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
name = "bl_ext.user_default.tetraquads"
module = sys.modules.get(name)
result["module_file"] = getattr(module, "__file__", None)
result["addon_enabled"] = name in bpy.context.preferences.addons.keys()
ops = {}
for op in ("import_file", "export_npz", "export_mesh", "build", "rebuild", "convert_to_mesh", "render_screenshot"):
    try:
        getattr(bpy.ops.tetraquad, op).get_rna_type()
        ops[op] = True
    except (AttributeError, KeyError):
        ops[op] = False
result["operators"] = ops
wheels = {}
for mod in ("trimesh", "scipy.sparse", "scipy.spatial"):
    try:
        m = importlib.import_module(mod)
        wheels[mod] = m.__file__
    except Exception as exc:  # report, the test decides
        wheels[mod] = f"ERROR {type(exc).__name__}: {exc}"
result["wheels"] = wheels
# The installed core must work with its bundled wheels.
tq_mod = importlib.import_module(name + ".core.tetraquad")
quadric = importlib.import_module(name + ".core.quadric")
tq = tq_mod.constant_tetraquad(quadric.sphere((0, 0, 0), 0.5), n=3)
result["locate"] = int((tq.locate([[0.0, 0.0, 0.0]]) >= 0).sum())
# ... and the installed operators build with the bundled scipy
bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=1.0)
source = bpy.context.active_object
source.tetraquad_build.samples = 5000
source.tetraquad_build.resolution = 0.06
result["build"] = sorted(bpy.ops.tetraquad.build())
built = bpy.data.objects.get(source.name + "_TetraQuad")
result["built_tets"] = len(built.data.polygons) if built else 0
bpy.ops.preferences.addon_disable(module=name)
result["after_disable"] = name in bpy.context.preferences.addons.keys()
print("PROBE " + json.dumps(result))
# End as batch.py ends a process that imported bpy (some bpy wheels fail in their
# static destructors at exit).
import importlib.util  # noqa: E402
from pathlib import Path  # noqa: E402

_spec = importlib.util.spec_from_file_location("batch", Path(__file__).resolve().parents[2] / "batch.py")
_batch = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_batch)
_batch.exit_program(0)
