"""Drives a real Blender window (run as ``blender --python window_driver.py -- ARGS``).

Everything a user does happens here through the window: the installed TetraQuads
extension (``bl_ext.user_default.tetraquads``) imports a TetraQuad with its import
operator, the 3D view draws it, the sidebar is switched to the TetraQuad tab with the
mouse (xdotool), the panel's Build button is found and clicked with the mouse, the modal build runs to the end and its result draws.  The driver
records what a check needs and quits Blender with exit status 0:

- ``OUT/shot-*.png``: window screenshots (``screen.screenshot``), with the 3D view
  region's rectangle, view and projection matrices and the object's matrix in
  ``OUT/driver.json``, so the CPU reference can be ray cast for the same pixels
  afterwards (tests/gui/coverage.py);
- build times from the click to the result object, without and with the viewport
  redrawn at 30 Hz during the build, and the viewport's redraw intervals meanwhile.

    blender --python window_driver.py -- --out DIR --npz DEMO.npz [--builds N] [--timeout S]

It runs inside Blender's event loop through ``bpy.app.timers``: each step is a generator
that yields the seconds to wait before it goes on.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path

import bpy

EXTENSION = "bl_ext.user_default.tetraquads"
#: Redraws requested per second while measuring the viewport during a build.
REDRAW_HZ = 30.0


def arguments() -> argparse.Namespace:
    argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else []
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--npz", required=True, type=Path)
    ap.add_argument("--builds", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=240.0, help="seconds one build may take")
    ap.add_argument("--batch", type=Path, help="JSON: cmd (with {out}) and env of the batch.py build to time")
    return ap.parse_args(argv)


ARGS = arguments()
ARGS.out.mkdir(parents=True, exist_ok=True)
RESULT: dict = {
    "blender": bpy.app.version_string,
    "python": sys.version.split()[0],
    "steps": [],
    "shots": {},
    "builds": [],
    "batch_builds": [],
    "errors": [],
}
DRAWS: list[float] = []  # perf_counter of every draw of the 3D view's main region


def note(message: str) -> None:
    RESULT["steps"].append(f"{time.strftime('%H:%M:%S')} {message}")
    print(f"[window_driver] {message}", flush=True)


def save_result() -> None:
    (ARGS.out / "driver.json").write_text(json.dumps(RESULT, indent=1))


# ---------------------------------------------------------------------------------------
# window access


def window():
    return bpy.context.window_manager.windows[0]


def view3d():
    """(area, main region, sidebar region) of the largest 3D view."""
    areas = [a for a in window().screen.areas if a.type == "VIEW_3D"]
    area = max(areas, key=lambda a: a.width * a.height)
    regions = {r.type: r for r in area.regions}
    return area, regions["WINDOW"], regions["UI"]


def override():
    area, region, _ui = view3d()
    return bpy.context.temp_override(window=window(), area=area, region=region)


def rect(region) -> dict:
    return {"x": region.x, "y": region.y, "width": region.width, "height": region.height}


_geometry = None


def x11_window() -> tuple[int, int]:
    """(x, y) of the Blender window's top-left corner on the X screen."""
    global _geometry
    if _geometry is None:
        win = window()
        ids = subprocess.run(["xdotool", "search", "--onlyvisible", "--name", "Blender"],
                             capture_output=True, text=True).stdout.split()
        best = None
        for wid in ids:
            geo = dict(
                line.split("=", 1)
                for line in subprocess.run(["xdotool", "getwindowgeometry", "--shell", wid],
                                           capture_output=True, text=True).stdout.split()
                if "=" in line
            )
            size = (int(geo.get("WIDTH", 0)), int(geo.get("HEIGHT", 0)))
            if size == (win.width, win.height) or best is None:
                best = (int(geo.get("X", 0)), int(geo.get("Y", 0)))
        _geometry = best or (0, 0)
        RESULT["x11_window"] = list(_geometry)
    return _geometry


def screen_point(region, rx: float, ry: float) -> tuple[int, int]:
    """X screen coordinates of the point (rx, ry) of ``region`` (Blender: origin at the
    window's bottom left; X: origin at the top left)."""
    ox, oy = x11_window()
    return ox + int(region.x + rx), oy + int(window().height - (region.y + ry))


def xdotool(*args: str) -> None:
    subprocess.run(["xdotool", *args], check=True)


def tag_redraw() -> None:
    for area in window().screen.areas:
        area.tag_redraw()


def wait_draws(n: int, limit: float = 120.0):
    """Wait until the 3D view's main region has drawn ``n`` more times."""
    start, t0 = len(DRAWS), time.perf_counter()
    while len(DRAWS) < start + n:
        if time.perf_counter() - t0 > limit:
            raise RuntimeError(f"the 3D view drew {len(DRAWS) - start} of {n} times in {limit:.0f} s")
        tag_redraw()
        yield 0.1


def _record_draw() -> None:
    region = bpy.context.region
    if region is not None and region.type == "WINDOW":
        DRAWS.append(time.perf_counter())


# ---------------------------------------------------------------------------------------
# finding the Build button


def build_started(result_name: str) -> bool:
    return bpy.context.window_manager.tetraquad_progress >= 0.0 or bpy.data.objects.get(result_name) is not None


def find_build_button(region, result_name: str):
    """Click down the middle of the sidebar, from below the TetraQuad panel's header,
    until a click starts a build (Blender offers no API for a button's place; keys do
    not reach Blender under Xvfb without a window manager, mouse clicks do).  Clicks on
    the panel's background do nothing, and the Build button is the panel's first row.
    Returns the (x, y) of the button in the region; the build it started is running."""
    x = region.width * 0.5
    for ry in range(region.height - 30, region.height - 110, -4):
        sx, sy = screen_point(region, x, ry)
        xdotool("mousemove", str(sx), str(sy))
        yield 0.1
        xdotool("click", "1")
        for _ in range(10):
            yield 0.1
            if build_started(result_name):
                return (x, ry)
    raise RuntimeError("no click in the sidebar's first rows started a build")


def wait_build(result_name: str, t0: float, forced_redraws: bool):
    """Wait until the build is over and its result object exists."""
    while True:
        if time.perf_counter() - t0 > ARGS.timeout:
            raise RuntimeError(f"the build did not finish in {ARGS.timeout:.0f} s")
        done = bpy.data.objects.get(result_name)
        if done is not None and bpy.context.window_manager.tetraquad_progress < 0.0:
            return done
        if forced_redraws:
            tag_redraw()
            yield 1.0 / REDRAW_HZ
        else:
            yield 0.1


# ---------------------------------------------------------------------------------------
# steps


def prepare_view():
    """Default scene without the cube; overlays, gizmos and side regions hidden; flat
    black background, Standard view transform, so the screenshot holds only the
    TetraQuads' pixels."""
    with override():
        for name in ("Cube",):
            obj = bpy.data.objects.get(name)
            if obj is not None:
                bpy.data.objects.remove(obj)
    area, region, _ui = view3d()
    space = area.spaces.active
    space.overlay.show_overlays = False
    space.show_gizmo = False
    space.shading.type = "SOLID"
    space.shading.background_type = "VIEWPORT"
    space.shading.background_color = (0.0, 0.0, 0.0)
    bpy.context.scene.view_settings.view_transform = "Standard"
    for attr in ("show_region_toolbar", "show_region_ui", "show_region_header", "show_region_tool_header"):
        if hasattr(space, attr):
            setattr(space, attr, False)
    r3d = space.region_3d
    r3d.view_perspective = "PERSP"
    yield from wait_draws(2)


def frame_view(obj) -> None:
    """Look at ``obj`` from a fixed direction, distance from its bounds."""
    from mathutils import Euler, Vector

    area, _region, _ui = view3d()
    r3d = area.spaces.active.region_3d
    corners = [obj.matrix_world @ Vector(c) for c in obj.bound_box]
    centre = sum(corners, Vector()) / 8.0
    radius = max((c - centre).length for c in corners)
    r3d.view_location = centre
    r3d.view_rotation = Euler((1.1, 0.0, 0.7)).to_quaternion()
    r3d.view_distance = radius * 2.6


def shot(name: str, obj_name: str, npz: str | None):
    """Screenshot the window; record the 3D view region, its matrices, the object."""
    yield from wait_draws(3)
    area, region, ui = view3d()
    r3d = area.spaces.active.region_3d
    path = ARGS.out / f"shot-{name}.png"
    # The X server's picture of the window (Blender's own screen.screenshot reads back
    # black on some versions under Xvfb).
    xdotool("mousemove", "0", "0")
    yield 0.3
    subprocess.run(["import", "-window", "root", str(path)], check=True)
    obj = bpy.data.objects.get(obj_name)
    RESULT["shots"][name] = {
        "png": path.name,
        "window": [window().width, window().height],
        "region": rect(region),
        "sidebar": rect(ui) if ui.width > 1 else None,
        "view_matrix": [list(r) for r in r3d.view_matrix],
        "projection_matrix": [list(r) for r in r3d.window_matrix],
        "object": obj_name,
        "model_matrix": [list(r) for r in obj.matrix_world] if obj else None,
        "npz": npz,
    }
    note(f"screenshot {path.name}")


def import_tetraquad():
    before = set(bpy.data.objects.keys())
    with override():
        result = bpy.ops.tetraquad.import_file(filepath=str(ARGS.npz))
    new = [o for o in bpy.data.objects if o.name not in before]
    if result != {"FINISHED"} or len(new) != 1:
        raise RuntimeError(f"import_file gave {result} and {len(new)} objects")
    obj = new[0]
    obj.tetraquad_display.shading = "NORMAL"
    note(f"imported {obj.name}: {len(obj.data.polygons)} tets")
    frame_view(obj)
    yield from shot("import", obj.name, str(ARGS.npz))
    return obj


def wait_sidebar(limit: float = 30.0):
    """Wait until the shown sidebar has its size (a hidden one is 1 x 1)."""
    t0 = time.perf_counter()
    while view3d()[2].width <= 1 or view3d()[2].height <= 1:
        if time.perf_counter() - t0 > limit:
            raise RuntimeError("the sidebar did not open")
        tag_redraw()
        yield 0.1
    yield from wait_draws(2)


def open_sidebar_tab(category: str):
    """Show the sidebar and click down its tab strip (at its right edge) until the
    ``category`` tab is active (``Region.active_panel_category`` is read-only)."""
    area, _region, _ui = view3d()
    space = area.spaces.active
    space.show_region_ui = True
    space.show_region_header = True
    yield from wait_sidebar()
    _area, _region, ui = view3d()
    note(f"sidebar {rect(ui)}, tab {ui.active_panel_category!r}")
    # From 30 px below the region's top (the very top holds the region's own toggle).
    for ry in range(ui.height - 30, max(30, ui.height - 900), -12):
        if ui.active_panel_category == category or ui.width <= 1:
            break
        sx, sy = screen_point(ui, ui.width - 8, ry)
        xdotool("mousemove", str(sx), str(sy))
        yield 0.05
        xdotool("click", "1")
        yield 0.2
    note(f"clicked down to {sx},{sy}: tab {ui.active_panel_category!r}")
    if ui.active_panel_category != category:
        raise RuntimeError(f"sidebar tab stays at {ui.active_panel_category!r}")
    note(f"sidebar shows the {category} tab")
    yield from wait_draws(2)


def build_once(source, forced_redraws: bool, button):
    """Click Build on ``source``; wait for the result and its first draw."""
    _area, _region, ui = view3d()
    result_name = source.name + "_TetraQuad"
    old = bpy.data.objects.get(result_name)
    if old is not None:
        bpy.data.objects.remove(old)
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    source.select_set(True)
    bpy.context.view_layer.objects.active = source
    yield from wait_draws(2)
    sx, sy = screen_point(ui, *button)
    xdotool("mousemove", str(sx), str(sy))
    yield 0.3
    first_draw = len(DRAWS)
    t0 = time.perf_counter()
    xdotool("click", "1")
    done = yield from wait_build(result_name, t0, forced_redraws)
    t_done = time.perf_counter()
    draws = [t for t in DRAWS[first_draw:] if t <= t_done]
    yield from wait_draws(1)
    import importlib

    meta = importlib.import_module(EXTENSION + ".storage").get_metadata(done)
    record = {
        "forced_redraws": forced_redraws,
        "seconds": t_done - t0,
        "seconds_to_drawn": DRAWS[-1] - t0,
        "tets": len(done.data.polygons),
        "build_seconds": meta.get("build_seconds", meta.get("seconds")),
        "redraws": len(draws),
        "redraw_intervals": [b - a for a, b in zip(draws, draws[1:])],
    }
    RESULT["builds"].append(record)
    note(f"build {'with' if forced_redraws else 'without'} forced redraws: {record['seconds']:.2f} s, "
         f"{record['tets']} tets, {record['redraws']} redraws")
    return done


def batch_build(k: int) -> None:
    """The same build from the command line (``blender -b -P batch.py -- build``), timed
    while this window waits (it draws nothing meanwhile)."""
    spec = json.loads(ARGS.batch.read_text())
    out = ARGS.out / f"batch-{k}.npz"
    cmd = [c.replace("{out}", str(out)) for c in spec["cmd"]]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=spec["env"], capture_output=True, text=True, timeout=ARGS.timeout)
    seconds = time.perf_counter() - t0
    (ARGS.out / f"batch-build-{k}.log").write_text(proc.stdout + proc.stderr)
    line = [ln for ln in proc.stdout.splitlines() if " built " in ln]
    RESULT["batch_builds"].append({"exit": proc.returncode, "seconds": seconds, "line": line[-1] if line else ""})
    note(f"batch build: exit {proc.returncode}, {seconds:.2f} s")


def steps():
    note(f"Blender {bpy.app.version_string}, Python {RESULT['python']}")
    yield from wait_draws(2, limit=300.0)  # first paint compiles the shaders (llvmpipe)
    RESULT["addon_enabled"] = EXTENSION in bpy.context.preferences.addons.keys()
    module = sys.modules.get(EXTENSION)
    RESULT["addon_file"] = getattr(module, "__file__", None)
    if not RESULT["addon_enabled"]:
        raise RuntimeError(f"{EXTENSION} is not enabled")
    yield from prepare_view()
    imported = yield from import_tetraquad()
    # the sidebar, as a user first sees it: the imported TetraQuad selected
    imported.tetraquad_display.shading = "PHONG"
    yield from open_sidebar_tab("TetraQuad")
    with override():
        bpy.ops.view3d.view_all(center=False)
    yield from shot("panel", imported.name, None)
    # a mesh to build from
    bpy.data.objects.remove(imported)
    with override():
        bpy.ops.mesh.primitive_uv_sphere_add(radius=1.0, location=(0.0, 0.0, 0.0))
    sphere = bpy.context.active_object
    frame_view(sphere)
    yield from wait_draws(2)
    _area, _region, ui = view3d()
    result_name = sphere.name + "_TetraQuad"
    t0 = time.perf_counter()
    button = yield from find_build_button(ui, result_name)
    RESULT["build_button"] = list(button)
    note(f"Build button at {button} in the sidebar; a first (unmeasured) build runs")
    yield from wait_build(result_name, t0, False)
    # the viewport's own pace, redrawn at REDRAW_HZ with no build running
    first, t0 = len(DRAWS), time.perf_counter()
    while time.perf_counter() - t0 < 6.0:
        tag_redraw()
        yield 1.0 / REDRAW_HZ
    idle = DRAWS[first:]
    RESULT["idle_redraw_intervals"] = [b - a for a, b in zip(idle, idle[1:])]
    note(f"idle viewport: {len(idle)} redraws in 6 s")
    result = None
    for k in range(ARGS.builds):
        if ARGS.batch:
            batch_build(k)
            yield 0.5
        for forced in (False, True):
            result = yield from build_once(sphere, forced, button)
    # the built surface, against the CPU reference
    export = ARGS.out / "built.npz"
    bpy.context.view_layer.objects.active = result
    for o in bpy.context.view_layer.objects:
        o.select_set(o is result)
    with override():
        bpy.ops.tetraquad.export_npz(filepath=str(export))
    sphere.hide_set(True)
    result.tetraquad_display.shading = "NORMAL"
    space = view3d()[0].spaces.active
    space.show_region_ui = False
    space.show_region_header = False
    frame_view(result)
    yield from shot("build", result.name, str(export))
    # the panel with the built TetraQuad, for the README
    result.tetraquad_display.shading = "PHONG"
    space.show_region_ui = True
    space.show_region_header = True
    yield from wait_sidebar()
    yield from shot("panel-build", result.name, None)


def run_steps():
    generator = steps()

    def tick():
        try:
            delay = next(generator)
            return max(0.01, float(delay))
        except StopIteration:
            RESULT["ok"] = True
        except Exception as exc:
            RESULT["ok"] = False
            RESULT["errors"].append(f"{type(exc).__name__}: {exc}")
            traceback.print_exc()
            subprocess.run(["import", "-window", "root", str(ARGS.out / "shot-error.png")])
        save_result()
        note("quitting")
        bpy.app.timers.register(quit_blender, first_interval=0.5)
        return None

    bpy.app.timers.register(tick, first_interval=1.0)


def quit_blender():
    with override():
        bpy.ops.wm.quit_blender()
    return None


bpy.types.SpaceView3D.draw_handler_add(_record_draw, (), "WINDOW", "POST_PIXEL")
run_steps()
