"""register()/unregister(): idempotent, cheap, no gpu calls, nothing left behind."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import bpy

import tetraquads
from tetraquads import addon

PREFIX = "tetraquads"


def _our_classes() -> list[str]:
    return sorted(
        name for name in dir(bpy.types)
        if getattr(getattr(bpy.types, name), "__module__", "").startswith(PREFIX)
    )


def _our_handlers() -> list[str]:
    found = []
    for name in dir(bpy.app.handlers):
        lst = getattr(bpy.app.handlers, name)
        if isinstance(lst, list):
            found += [f"{name}:{f.__name__}" for f in lst if getattr(f, "__module__", "").startswith(PREFIX)]
    return found


def _our_menu_entries() -> list[str]:
    found = []
    for menu in ("TOPBAR_MT_file_import", "TOPBAR_MT_file_export", "VIEW3D_MT_object"):
        cls = getattr(bpy.types, menu, None)
        funcs = getattr(getattr(cls, "draw", None), "_draw_funcs", []) if cls else []
        found += [f"{menu}:{f.__name__}" for f in funcs if getattr(f, "__module__", "").startswith(PREFIX)]
    return found


def _our_properties() -> list[str]:
    found = []
    for owner in (bpy.types.Object, bpy.types.Scene, bpy.types.WindowManager):
        found += [f"{owner.__name__}.{p}" for p in dir(owner) if p.startswith("tetraquad")]
    return found


def _left_behind() -> dict[str, list[str]]:
    from tetraquads.shaders import viewport

    state = []
    if viewport._handle is not None:
        state.append("viewport draw handle")
    return {
        "classes": _our_classes(),
        "handlers": _our_handlers(),
        "menus": _our_menu_entries(),
        "properties": _our_properties(),
        "draw": state,
    }


def test_register_unregister_register_leaves_nothing_behind():
    assert addon.is_registered()
    registered = _our_classes()
    assert len(registered) >= 5  # operators, panels, property groups
    assert hasattr(bpy.types.Object, "tetraquad_display")
    try:
        tetraquads.unregister()
        tetraquads.unregister()  # idempotent
        assert not addon.is_registered()
        assert _left_behind() == {k: [] for k in ("classes", "handlers", "menus", "properties", "draw")}
    finally:
        tetraquads.register()
        tetraquads.register()  # idempotent
    assert addon.is_registered()
    assert _our_classes() == registered
    assert hasattr(bpy.types.Object, "tetraquad_display")


def test_register_is_cheap_and_makes_no_gpu_call():
    """In a fresh background interpreter (no GPU initialised, where any gpu call raises),
    registering must work and must not import the heavy dependencies."""
    code = textwrap.dedent(
        """
        import sys
        import bpy
        import tetraquads as pkg
        pkg.register()
        heavy = sorted(m for m in ("scipy", "trimesh") if m in sys.modules)
        print("HEAVY", ",".join(heavy) or "-")
        pkg.unregister()
        pkg.register()
        print("OK")
        from tetraquads import batch
        batch.exit_program(0)
        """
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    lines = result.stdout.splitlines()
    assert "HEAVY -" in lines, lines
    assert "OK" in lines
